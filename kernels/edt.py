"""Exact Euclidean distance transform of binary masks (Felzenszwalb–Huttenlocher).

Separable: pass 1 gives, along each row, the squared distance to the nearest region pixel
in that row (two sweeps); pass 2 takes, down each column, the lower envelope of the
parabolas ``(i - q)² + f(q)`` over rows ``q`` with a finite pass-1 value. Squared
distances are integers (pixels²), held exactly. Every mask must hold a region pixel.
"""

import taichi as ti

# larger than any squared distance on a grid that fits in memory; marks "no region pixel"
FAR = 2**30


@ti.kernel
def distance_transform(
    mask: ti.types.ndarray(ndim=3),
    col_d2: ti.types.ndarray(ndim=3),
    env_v: ti.types.ndarray(ndim=2),
    env_z: ti.types.ndarray(ndim=2),
    out: ti.types.ndarray(ndim=3),
    empty: ti.types.ndarray(ndim=1),
    scale: ti.f64,
    root: ti.template(),
    fp: ti.template(),
):
    """``out[b, i, j]`` = ``scale·√d²`` (``root``) or ``d²``, with ``d²`` the min over region
    pixels ``(p, q)`` of ``(i-p)² + (j-q)²``, cast to ``fp``.

    ``mask`` u8 ``[B, H, W]`` (nonzero = region); scratch: ``col_d2`` i32 ``[B, W, H]``
    (pass-1 result, column-major so pass 2 reads it contiguously), the envelope's parabola
    rows ``env_v`` i32 ``[B, H]`` and breakpoints ``env_z`` f64 ``[B, H + 1]``.
    ``empty[b]`` (i32) is set to 1 when mask ``b`` has no region pixel (``out[b]`` unset).
    """
    B = mask.shape[0]
    H = mask.shape[1]
    W = mask.shape[2]
    # one thread per mask: its 64² working set stays in cache through both passes
    for b in range(B):
        empty[b] = 0
        for i in range(H):  # pass 1: along each row, from the left then the right
            last = -FAR
            for j in range(W):
                if mask[b, i, j] != 0:
                    last = j
                col_d2[b, j, i] = FAR
                if last >= 0:
                    col_d2[b, j, i] = (j - last) * (j - last)
            last = -FAR
            for jj in range(W):
                j = W - 1 - jj
                if mask[b, i, j] != 0:
                    last = j
                if last >= 0:
                    col_d2[b, j, i] = ti.min(col_d2[b, j, i], (last - j) * (last - j))
        for j in range(W):  # pass 2: lower envelope of parabolas down each column
            k = -1
            for q in range(H):
                fq = col_d2[b, j, q]
                if fq < FAR:
                    if k < 0:
                        k = 0
                        env_v[b, 0] = q
                        env_z[b, 0] = -ti.cast(FAR, ti.f64)
                        env_z[b, 1] = ti.cast(FAR, ti.f64)
                    else:
                        s = 0.0
                        searching = True
                        while searching:  # drop parabolas the new one hides; z[0] = -FAR stops it
                            p = env_v[b, k]
                            s = ti.cast((fq + q * q) - (col_d2[b, j, p] + p * p), ti.f64) / (
                                2.0 * (q - p)
                            )
                            searching = s <= env_z[b, k]
                            if searching:
                                k -= 1
                        k += 1
                        env_v[b, k] = q
                        env_z[b, k] = s
                        env_z[b, k + 1] = ti.cast(FAR, ti.f64)
            if k < 0:  # no region pixel in any row: the whole mask is empty
                empty[b] = 1
            k = 0
            for i in range(H * (1 - empty[b])):
                while env_z[b, k + 1] < i:
                    k += 1
                p = env_v[b, k]
                d2 = (i - p) * (i - p) + col_d2[b, j, p]
                if ti.static(root):
                    out[b, i, j] = ti.cast(ti.sqrt(ti.cast(d2, ti.f64)) * scale, fp)
                else:
                    out[b, i, j] = ti.cast(d2, fp)
