"""Geodesic (obstacle-avoiding) chamfer distance to a region on a pixel grid.

Shortest paths through free pixels on the 16-neighbourhood (steps (1,0), (1,1), (1,2) and
their symmetries, lengths 1, √2, √5), which stays within 3 % of the Euclidean distance in
open space. A step may not cut past a blocked pixel: the pixels it passes between must be
free too.
"""

import taichi as ti

# (di, dj) of the 16 neighbours: axis, diagonal and knight's steps; unrolled at compile time
STEPS = (
    [(1, 0), (-1, 0), (0, 1), (0, -1)]
    + [(a, b) for a in (1, -1) for b in (1, -1)]
    + [(a * p, b * q) for p, q in ((1, 2), (2, 1)) for a in (1, -1) for b in (1, -1)]
)


@ti.func
def _free(free: ti.template(), i: ti.i32, j: ti.i32) -> ti.i32:
    ok = 0
    if 0 <= i < free.shape[0] and 0 <= j < free.shape[1]:
        ok = ti.cast(free[i, j] != 0, ti.i32)
    return ok


@ti.kernel
def relax(
    dist: ti.types.ndarray(ndim=2), free: ti.types.ndarray(ndim=2), max_sweeps: ti.i32
) -> ti.i32:
    """Relax ``dist`` in place to the shortest-path distance: each free pixel takes
    ``min(dist, dist[n] + |step|)`` over its free 16-neighbours ``n``, in alternating forward
    and backward raster sweeps until a sweep changes nothing (or ``max_sweeps``); returns the
    sweeps run. ``dist`` f64 ``[H, W]`` (0 on the region, inf elsewhere), ``free`` u8.

    Serial (Gauss–Seidel) on purpose: a raster sweep carries a distance across the whole grid
    in one pass, so a few sweeps converge where parallel Jacobi sweeps need one per pixel of
    path, and a fixed visiting order keeps the result bit-identical from run to run."""
    H, W = dist.shape[0], dist.shape[1]
    sweeps = 0
    changed = 1
    while changed != 0 and sweeps < max_sweeps:  # inside a while, loops run serially
        changed = 0
        for k in range(H * W):
            p = k if sweeps % 2 == 0 else H * W - 1 - k
            i, j = p // W, p % W
            if free[i, j] != 0:
                best = dist[i, j]
                for di, dj in ti.static(STEPS):
                    ok = _free(free, i + di, j + dj)
                    # the pixels a step passes between must be free too: both axis neighbours
                    # of a diagonal step, the two pixels beside the long leg of a knight's step
                    if ti.static(abs(di) == 1 and abs(dj) == 1):
                        ok = ok * _free(free, i + di, j) * _free(free, i, j + dj)
                    if ti.static(abs(di) == 1 and abs(dj) == 2):
                        ok = ok * _free(free, i, j + dj // 2) * _free(free, i + di, j + dj // 2)
                    if ti.static(abs(di) == 2 and abs(dj) == 1):
                        ok = ok * _free(free, i + di // 2, j) * _free(free, i + di // 2, j + dj)
                    if ok != 0:
                        best = ti.min(
                            best, dist[i + di, j + dj] + ti.static((di * di + dj * dj) ** 0.5)
                        )
                if best < dist[i, j]:
                    dist[i, j] = best
                    changed = 1
        sweeps += 1
    return sweeps
