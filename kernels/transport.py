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
fixed order (the same bytes on any thread count); the backward gathers per source pixel,
one thread per image row. Each pixel reads its shifts (and its moving share) from a maps
array in a ``k × k`` block layout ``[B, H/k, W/k, k, k, n]`` (``_map_base``; ``k = 1``,
``n = 2``: shifts in pixel order), a shift being ``span·u − offset`` of its map value ``u``:
the transport head's squashed maps are read in place, and plain shifts with ``span = 1``,
``offset = 0``. Arrays are passed flat with their sides as arguments: Taichi's CPU code
indexes a 1-d array several times faster than a 3-d one, whose strides it reloads on every
access.
Arithmetic is in the storage dtype ``fp`` (f32 planning, f64 for the gradient checks):
positions are pixel indices plus shifts, exact enough in f32 on any field this size.
"""

import taichi as ti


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
def _open(blocked: ti.template(), q0, ti_, tj_, H, W, fp: ti.template()):
    """The fraction of offered mass the pixel ``(ti_, tj_)`` of the blocked map starting at
    ``q0`` takes: 0 off the image."""
    o = ti.cast(0.0, fp)
    if 0 <= ti_ < H and 0 <= tj_ < W:
        o = ti.cast(1.0, fp) - blocked[q0 + ti_ * W + tj_]
    return o


def forward_spread(fields: int, threads: int) -> int:
    """Empty iterations a field in ``transport_maps_forward``'s loop so that ``fields`` fields
    fill two 512-iteration blocks a thread."""
    return max(1, -(-1024 * threads // max(fields, 1)))


@ti.func
def _map_base(b, i, j, H, W, k: ti.template(), n: ti.template()):
    """Where pixel ``(i, j)`` of field ``b`` reads its ``n`` maps in the stem-block layout
    ``[B, H/k, W/k, k, k, n]``: sub-pixel ``(i % k, j % k)`` of block ``(i // k, j // k)``."""
    return (((b * (H // k) + i // k) * (W // k) + j // k) * k * k + (i % k) * k + j % k) * n


@ti.func
def _target(maps: ti.template(), u0, i, j, span, offset, fp: ti.template()):
    """Where pixel ``(i, j)``, its maps at ``u0``, sends its mass: the bilinear stencil's
    first corner and the fractions, the shift ``span·u − offset`` along each axis."""
    pi = ti.cast(i, fp) + (maps[u0] * span - offset)
    pj = ti.cast(j, fp) + (maps[u0 + 1] * span - offset)
    fi0 = ti.floor(pi)
    fj0 = ti.floor(pj)
    return ti.cast(fi0, ti.i32), ti.cast(fj0, ti.i32), pi - fi0, pj - fj0


@ti.kernel
def transport_maps_forward(
    s: ti.types.ndarray(ndim=1),
    maps: ti.types.ndarray(ndim=1),
    blocked: ti.types.ndarray(ndim=1),
    out: ti.types.ndarray(ndim=1),
    B: ti.i32,
    H: ti.i32,
    W: ti.i32,
    span: ti.f64,
    offset: ti.f64,
    spread: ti.i32,
    k: ti.template(),
    n: ti.template(),
    fp: ti.template(),
):
    """``out[b]`` (pre-zeroed) ``=`` field ``b`` of ``s`` with each pixel's mass moved by its
    shift ``span·u_a − offset`` along axis ``a``, and with ``n = 3`` only the share ``u_2`` of
    it moving (the rest stays in place); ``blocked`` holds one map a field or one for all
    (``H·W`` long).

    One thread a field, serial over its pixels: a fixed order of the sums. Field ``b`` is
    iteration ``b·spread`` of the parallel loop (the others are empty): Taichi's CPU
    backend hands a loop to its threads in blocks of 512 iterations, so a loop over a few
    hundred fields would run on one thread (``forward_spread``)."""
    hw = H * W
    per_field = blocked.shape[0] > hw
    a_ = ti.cast(span, fp)
    c_ = ti.cast(offset, fp)
    for it in range(B * spread):
        if it % spread == 0:
            b = it // spread
            q0 = b * hw if per_field else 0
            for i in range(H):
                for j in range(W):
                    p = b * hw + i * W + j
                    m = s[p]
                    if m != 0:
                        u0 = _map_base(b, i, j, H, W, k, n)
                        moving = m
                        if ti.static(n == 3):
                            moving = m * maps[u0 + 2]
                        stay = m - moving + moving * blocked[q0 + i * W + j]
                        move = moving - moving * blocked[q0 + i * W + j]
                        i0, j0, fi, fj = _target(maps, u0, i, j, a_, c_, fp)
                        for a, c in ti.static(ti.ndrange(2, 2)):
                            ti_, tj_, w, _, _ = _corner(i0, j0, a, c, fi, fj, fp)
                            o = _open(blocked, q0, ti_, tj_, H, W, fp)
                            if o > 0:
                                t = b * hw + ti_ * W + tj_
                                out[t] = out[t] + move * w * o  # this thread's field only
                            stay += move * w * (ti.cast(1.0, fp) - o)
                        out[p] = out[p] + stay


@ti.kernel
def transport_maps_backward(
    s: ti.types.ndarray(ndim=1),
    maps: ti.types.ndarray(ndim=1),
    blocked: ti.types.ndarray(ndim=1),
    grad_out: ti.types.ndarray(ndim=1),
    grad_s: ti.types.ndarray(ndim=1),
    grad_maps: ti.types.ndarray(ndim=1),
    B: ti.i32,
    H: ti.i32,
    W: ti.i32,
    span: ti.f64,
    offset: ti.f64,
    k: ti.template(),
    n: ti.template(),
    fp: ti.template(),
):
    """Gradients of ``⟨grad_out, out⟩`` of ``transport_maps_forward`` w.r.t. ``s`` and the
    maps (``blocked`` is a constant), written (not accumulated): one image row a thread, each source pixel gathering
    from its four corners and writing its own ``n`` map entries."""
    hw = H * W
    per_field = blocked.shape[0] > hw
    a_ = ti.cast(span, fp)
    c_ = ti.cast(offset, fp)
    one = ti.cast(1.0, fp)
    for row in range(B * H):
        b = row // H
        i = row - b * H
        q0 = b * hw if per_field else 0
        for j in range(W):
            p = b * hw + i * W + j
            u0 = _map_base(b, i, j, H, W, k, n)
            m = s[p]
            gate = one
            if ti.static(n == 3):
                gate = maps[u0 + 2]
            kb = blocked[q0 + i * W + j]
            g_src = grad_out[p]
            i0, j0, fi, fj = _target(maps, u0, i, j, a_, c_, fp)
            moved = ti.cast(0.0, fp)  # d out / d (moved mass), projected on grad_out
            gi = ti.cast(0.0, fp)
            gj = ti.cast(0.0, fp)
            for a, c in ti.static(ti.ndrange(2, 2)):
                ti_, tj_, w, dwi, dwj = _corner(i0, j0, a, c, fi, fj, fp)
                o = _open(blocked, q0, ti_, tj_, H, W, fp)
                g_t = g_src
                if o > 0:
                    g_t = o * grad_out[b * hw + ti_ * W + tj_] + (one - o) * g_src
                moved += w * g_t
                gi += dwi * g_t
                gj += dwj * g_t
            free = one - kb
            g_moving = kb * g_src + free * moved  # d out / d (the pixel's moving mass)
            grad_s[p] = g_src * (one - gate) + g_moving * gate
            mv = m * gate * free * a_
            grad_maps[u0] = mv * gi
            grad_maps[u0 + 1] = mv * gj
            if ti.static(n == 3):
                grad_maps[u0 + 2] = m * (g_moving - g_src)
