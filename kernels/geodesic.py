"""Geodesic (obstacle-avoiding) chamfer distance to a region on a pixel grid.

Shortest paths through free pixels on the 16-neighbourhood (steps (1,0), (1,1), (1,2) and
their symmetries, lengths 1, √2, √5), which stays within ~2 % of the Euclidean distance in
open space. A step may not cut past a blocked pixel: the pixels it passes between must be
free too. Relaxation is Jacobi (read ``src``, write ``dst``), so the result does not depend
on thread order; the caller sweeps until nothing changes.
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
    src: ti.types.ndarray(ndim=2),
    dst: ti.types.ndarray(ndim=2),
    free: ti.types.ndarray(ndim=2),
    changed: ti.types.ndarray(ndim=1),
):
    """One sweep: ``dst[p] = min(src[p], min_n src[n] + |p − n|)`` over free neighbours ``n``
    of free pixels ``p`` (blocked pixels keep ``src``). ``changed[0]`` counts the pixels
    that got shorter. ``src``/``dst`` f64 ``[H, W]``, ``free`` u8 ``[H, W]``."""
    changed[0] = 0
    for i, j in ti.ndrange(src.shape[0], src.shape[1]):
        best = src[i, j]
        if free[i, j] != 0:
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
                    best = ti.min(best, src[i + di, j + dj] + ti.static((di * di + dj * dj) ** 0.5))
        dst[i, j] = best
        if best < src[i, j]:
            ti.atomic_add(changed[0], 1)
