"""Sparse soft rasterization of the flat pusher: forward occupancy and its pose gradient.

The formula (documented in ``nfd_taichi.rasterize``): for a pixel centre ``p`` and pose
``(x, y, yaw)``, ``u = (p - c)·t``, ``v = (p - c)·n`` with ``n = (cos, sin)``,
``t = (-sin, cos)``; ``r = σ((hl+u)/τ) σ((hl-u)/τ) σ((ht+v)/τ) σ((ht-v)/τ)`` where
``|u| ≤ hl + m`` and ``|v| ≤ ht + m``, else exactly 0.

Each pose only visits a ``box × box`` window of pixels centred on it (``box`` covers the
disc of radius ``reach = hypot(hl + m, ht + m)``, see ``footprint_box``), and in each window
row only the columns of the footprint's scanline (plus a pixel each side). Arithmetic is in
f64 whatever the storage dtype ``fp`` (ti.f32 or ti.f64, the dtype of the arrays). The
images are passed flat (``[B·H·W]``) with their sides as arguments: Taichi's CPU code
indexes a 1-d array several times faster than a 3-d one.
"""

import math

import taichi as ti


def footprint_box(reach: float, res: float) -> int:
    """Side in pixels of the window that holds every pixel centre within ``reach`` of a pose."""
    # integers in an interval of length 2·reach/res: at most floor(2·reach/res) + 1 of them
    return int(math.floor(2.0 * reach / res)) + 2


@ti.func
def _edge_pair(w, e_half, tau):
    """``(σ((h+w)/τ), σ((h-w)/τ))`` from one exp: ``e^{-(h±w)/τ} = e_half·e^{∓w/τ}``."""
    q = ti.exp(w / tau)
    return 1.0 / (1.0 + e_half / q), 1.0 / (1.0 + e_half * q)


@ti.func
def _window_origin(p, lo, res, reach, n, box):
    """First pixel index of the window along one axis, and whether the window meets the image."""
    f = ti.ceil((p - lo - reach) / res - 0.5)
    hit = f < ti.cast(n, ti.f64) and f > -ti.cast(box, ti.f64) - 1.0
    start = 0
    if hit:  # cast only when in range: a far-away pose must not overflow the int
        start = ti.cast(f, ti.i32)
    return start, hit


@ti.func
def _clip_span(lo, hi, beta, alpha, half):
    """Intersect ``[lo, hi]`` with ``{d : |beta·d + alpha| ≤ half}`` (empty -> lo > hi)."""
    if ti.abs(beta) > 1e-9:
        e1 = (-half - alpha) / beta
        e2 = (half - alpha) / beta
        lo = ti.max(lo, ti.min(e1, e2))
        hi = ti.min(hi, ti.max(e1, e2))
    elif ti.abs(alpha) > half + 1e-9:  # |beta·d| < 1e-10 over the window: the test is |alpha|
        lo = 1.0
        hi = -1.0
    return lo, hi


@ti.func
def _row_columns(dx, cs, sn, half_u, half_v, py, y_min, res, reach, j0, box, W):
    """Columns ``[start, stop)`` of one window row (offset ``dx`` from the pose) that can lie
    in the footprint ``|u| ≤ half_u, |v| ≤ half_v``: the exact span widened by a pixel each
    side (the per-pixel test stays exact), clipped to the window and the image."""
    # every window pixel has |dy| ≤ reach + res, so start from that span (keeps casts finite)
    lo, hi = _clip_span(-reach - res, reach + res, cs, -sn * dx, half_u)  # u = cs·dy - sn·dx
    lo, hi = _clip_span(lo, hi, sn, cs * dx, half_v)  # v = sn·dy + cs·dx
    start = ti.max(j0, 0)
    stop = ti.min(j0 + box, W)
    if lo > hi:
        stop = start
    else:
        f_lo = ti.ceil((lo + py - y_min) / res - 1.5)
        f_hi = ti.floor((hi + py - y_min) / res + 0.5) + 1.0
        start = ti.max(start, ti.cast(ti.max(f_lo, ti.cast(j0, ti.f64)), ti.i32))
        stop = ti.min(stop, ti.cast(ti.min(f_hi, ti.cast(j0 + box, ti.f64)), ti.i32))
    return start, stop


@ti.kernel
def pusher_forward(
    poses: ti.types.ndarray(ndim=2),
    out: ti.types.ndarray(ndim=1),
    H: ti.i32,
    W: ti.i32,
    x_min: ti.f64,
    y_min: ti.f64,
    res: ti.f64,
    hl: ti.f64,
    ht: ti.f64,
    tau: ti.f64,
    margin: ti.f64,
    reach: ti.f64,
    box: ti.i32,
    fp: ti.template(),
):
    """Write the occupancy of pose ``b`` into image ``b`` of ``out`` (pre-zeroed) inside its
    window."""
    # one thread per pose, serial over its window: the trig and window origin are computed
    # once a pose (a thread per pixel spent more time on those than on the sigmoids); each
    # window row visits only the columns its footprint scanline can reach
    for b in range(poses.shape[0]):
        px = ti.cast(poses[b, 0], ti.f64)
        py = ti.cast(poses[b, 1], ti.f64)
        yaw = ti.cast(poses[b, 2], ti.f64)
        cs = ti.cos(yaw)
        sn = ti.sin(yaw)
        el = ti.exp(-hl / tau)
        et = ti.exp(-ht / tau)
        i0, hit_i = _window_origin(px, x_min, res, reach, H, box)
        j0, hit_j = _window_origin(py, y_min, res, reach, W, box)
        if hit_i and hit_j:
            for i in range(ti.max(i0, 0), ti.min(i0 + box, H)):
                dx = x_min + (i + 0.5) * res - px
                start, stop = _row_columns(
                    dx, cs, sn, hl + margin, ht + margin, py, y_min, res, reach, j0, box, W
                )
                for j in range(start, stop):
                    dy = y_min + (j + 0.5) * res - py
                    u = -sn * dx + cs * dy
                    v = cs * dx + sn * dy
                    if ti.abs(u) <= hl + margin and ti.abs(v) <= ht + margin:
                        s1, s2 = _edge_pair(u, el, tau)
                        s3, s4 = _edge_pair(v, et, tau)
                        out[(b * H + i) * W + j] = ti.cast(s1 * s2 * s3 * s4, fp)


@ti.kernel
def pusher_backward(
    poses: ti.types.ndarray(ndim=2),
    grad_out: ti.types.ndarray(ndim=1),
    grad_poses: ti.types.ndarray(ndim=2),
    H: ti.i32,
    W: ti.i32,
    x_min: ti.f64,
    y_min: ti.f64,
    res: ti.f64,
    hl: ti.f64,
    ht: ti.f64,
    tau: ti.f64,
    margin: ti.f64,
    reach: ti.f64,
    box: ti.i32,
    fp: ti.template(),
):
    """``grad_poses[b] = Σ_p grad_out[b, p] ∂r_b(p)/∂(x, y, yaw)`` (overwritten, not added).

    One thread per pose with a serial loop over its window: no atomics, and a fixed
    summation order, so the result is deterministic.
    """
    for b in range(poses.shape[0]):
        px = ti.cast(poses[b, 0], ti.f64)
        py = ti.cast(poses[b, 1], ti.f64)
        yaw = ti.cast(poses[b, 2], ti.f64)
        cs = ti.cos(yaw)
        sn = ti.sin(yaw)
        el = ti.exp(-hl / tau)
        et = ti.exp(-ht / tau)
        i0, hit_i = _window_origin(px, x_min, res, reach, H, box)
        j0, hit_j = _window_origin(py, y_min, res, reach, W, box)
        gx = 0.0
        gy = 0.0
        gyaw = 0.0
        if hit_i and hit_j:
            for i in range(ti.max(i0, 0), ti.min(i0 + box, H)):
                dx = x_min + (i + 0.5) * res - px
                start, stop = _row_columns(
                    dx, cs, sn, hl + margin, ht + margin, py, y_min, res, reach, j0, box, W
                )
                for j in range(start, stop):
                    g = ti.cast(grad_out[(b * H + i) * W + j], ti.f64)
                    dy = y_min + (j + 0.5) * res - py
                    u = -sn * dx + cs * dy
                    v = cs * dx + sn * dy
                    if g != 0.0 and ti.abs(u) <= hl + margin and ti.abs(v) <= ht + margin:
                        s1, s2 = _edge_pair(u, el, tau)
                        s3, s4 = _edge_pair(v, et, tau)
                        r = s1 * s2 * s3 * s4
                        # dσ(z)/dz = σ(1-σ): d log r/du = ((1-s1) - (1-s2))/τ
                        ru = g * r * (s2 - s1) / tau
                        rv = g * r * (s4 - s3) / tau
                        # du/dx = sin, du/dy = -cos, dv/dx = -cos, dv/dy = -sin,
                        # du/dyaw = -v, dv/dyaw = u
                        gx += ru * sn - rv * cs
                        gy += -ru * cs - rv * sn
                        gyaw += -ru * v + rv * u
        grad_poses[b, 0] = ti.cast(gx, fp)
        grad_poses[b, 1] = ti.cast(gy, fp)
        grad_poses[b, 2] = ti.cast(gyaw, fp)
