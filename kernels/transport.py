"""Mass transport by displacement: every pixel's mass moved by its own shift and splatted
bilinearly onto the four pixels round its new position, forward and backward.

For a source pixel ``(i, j)`` of mass ``m`` and shift ``(di, dj)`` (pixels), the target
point is ``(i + di, j + dj)``; with ``i0 = floor(i + di)``, ``fi = i + di - i0`` (and the
same along ``j``) the corner ``(i0 + a, j0 + c)`` gets the bilinear weight
``w = (a ? fi : 1 - fi)·(c ? fj : 1 - fj)``. ``blocked [.., H, W]`` in [0, 1] marks pixels
that neither send nor receive mass: a source keeps the fraction ``blocked`` of its mass in
place, and a corner takes the fraction ``1 - blocked`` of what it is offered, the rest
staying at the source; a corner off the image takes nothing. Every unit of mass therefore
ends on some pixel: the total is conserved to float rounding, and no pixel goes below 0.

The forward runs one thread per field and serial over its pixels, so the sums are in a
fixed order (the same bytes on any thread count); the backward gathers per source pixel.
Arithmetic is in the storage dtype ``fp`` (f32 planning, f64 for the gradient checks):
positions are pixel indices plus shifts, exact enough in f32 on any field this size.
"""

import taichi as ti


@ti.func
def _target(shift: ti.template(), b, i, j, fp: ti.template()):
    """Where pixel ``(i, j)``'s mass lands: the stencil's first corner and the fractions."""
    pi = ti.cast(i, fp) + shift[b, 0, i, j]
    pj = ti.cast(j, fp) + shift[b, 1, i, j]
    fi0 = ti.floor(pi)
    fj0 = ti.floor(pj)
    return ti.cast(fi0, ti.i32), ti.cast(fj0, ti.i32), pi - fi0, pj - fj0


@ti.func
def _corner(i0, j0, a: ti.template(), c: ti.template(), fi, fj, fp: ti.template()):
    """Corner ``(a, c)`` of the bilinear stencil: its pixel, weight and weight derivatives."""
    one = ti.cast(1.0, fp)
    wi = fi if ti.static(a == 1) else one - fi
    wj = fj if ti.static(c == 1) else one - fj
    dwi = one if ti.static(a == 1) else -one
    dwj = one if ti.static(c == 1) else -one
    return i0 + a, j0 + c, wi * wj, dwi * wj, wi * dwj


@ti.func
def _open(blocked: ti.template(), bb, ti_, tj_, H, W, fp: ti.template()):
    """The fraction of offered mass the pixel ``(ti_, tj_)`` takes: 0 off the image."""
    o = ti.cast(0.0, fp)
    if 0 <= ti_ < H and 0 <= tj_ < W:
        o = ti.cast(1.0, fp) - blocked[bb, ti_, tj_]
    return o


@ti.kernel
def transport_forward(
    s: ti.types.ndarray(ndim=3),
    shift: ti.types.ndarray(ndim=4),
    blocked: ti.types.ndarray(ndim=3),
    out: ti.types.ndarray(ndim=3),
    fp: ti.template(),
):
    """``out[b]`` (pre-zeroed) ``=`` the mass of ``s[b]`` moved by ``shift[b] [2, H, W]``;
    ``blocked`` has one map a field or one for all (leading size 1)."""
    H = s.shape[1]
    W = s.shape[2]
    for b in range(s.shape[0]):  # parallel over fields only: a fixed order of the sums
        bb = b if blocked.shape[0] > 1 else 0
        for i in range(H):
            for j in range(W):
                m = s[b, i, j]
                if m != 0.0:
                    stay = m * blocked[bb, i, j]
                    move = m - stay
                    i0, j0, fi, fj = _target(shift, b, i, j, fp)
                    for a, c in ti.static(ti.ndrange(2, 2)):
                        ti_, tj_, w, _, _ = _corner(i0, j0, a, c, fi, fj, fp)
                        o = _open(blocked, bb, ti_, tj_, H, W, fp)
                        if o > 0.0:
                            out[b, ti_, tj_] += move * w * o
                        stay += move * w * (ti.cast(1.0, fp) - o)
                    out[b, i, j] += stay


@ti.kernel
def transport_backward(
    s: ti.types.ndarray(ndim=3),
    shift: ti.types.ndarray(ndim=4),
    blocked: ti.types.ndarray(ndim=3),
    grad_out: ti.types.ndarray(ndim=3),
    grad_s: ti.types.ndarray(ndim=3),
    grad_shift: ti.types.ndarray(ndim=4),
    fp: ti.template(),
):
    """Gradients of ``⟨grad_out, out⟩`` w.r.t. ``s`` and ``shift`` (``blocked`` is a
    constant), one source pixel a thread, written (not accumulated) into the outputs."""
    H = s.shape[1]
    W = s.shape[2]
    for b, i, j in ti.ndrange(s.shape[0], H, W):
        bb = b if blocked.shape[0] > 1 else 0
        m = s[b, i, j]
        k = blocked[bb, i, j]
        g_src = grad_out[b, i, j]
        i0, j0, fi, fj = _target(shift, b, i, j, fp)
        moved = ti.cast(0.0, fp)  # d out / d (moved mass), projected on grad_out
        gi = ti.cast(0.0, fp)
        gj = ti.cast(0.0, fp)
        for a, c in ti.static(ti.ndrange(2, 2)):
            ti_, tj_, w, dwi, dwj = _corner(i0, j0, a, c, fi, fj, fp)
            o = _open(blocked, bb, ti_, tj_, H, W, fp)
            g_t = g_src
            if o > 0.0:
                g_t = o * grad_out[b, ti_, tj_] + (ti.cast(1.0, fp) - o) * g_src
            moved += w * g_t
            gi += dwi * g_t
            gj += dwj * g_t
        free = ti.cast(1.0, fp) - k
        grad_s[b, i, j] = k * g_src + free * moved
        grad_shift[b, 0, i, j] = m * free * gi
        grad_shift[b, 1, i, j] = m * free * gj
