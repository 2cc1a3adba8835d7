"""Pair accumulation for the correlation function: sparse ȧ × sparse ṡ → displacement map.

For every transition ``t`` and every pair of a non-zero action-change entry ``p`` and a
non-zero state-change entry ``q`` of that transition, add ``a[p] * s[q]`` to
``out[c, qi - pi + H - 1, qj - pj + W - 1]`` — the cross-correlation of the two fields
summed over transitions, indexed by the displacement ``q - p``. Only non-zero entries are
touched, so the work is Σ_t nnz(ȧ_t)·nnz(ṡ_t) instead of the FFT's dense O(HW log HW).

Determinism: the outer loop runs in parallel over chunks of transitions, each chunk writes
only its own slice ``out[c]`` in a fixed serial order, and the caller sums the slices in
order, so the result does not depend on the thread count or scheduling (no racing atomics).
"""

import taichi as ti


@ti.kernel
def accumulate_pair_products(
    chunk_start: ti.types.ndarray(dtype=ti.i32, ndim=1),  # [C+1] transition ranges per chunk
    a_offset: ti.types.ndarray(dtype=ti.i32, ndim=1),  # [N+1] CSR offsets into a_*
    a_ij: ti.types.ndarray(dtype=ti.i32, ndim=2),  # [Ea, 2] pixel (i, j) of each ȧ entry
    a_value: ti.types.ndarray(dtype=ti.f64, ndim=1),  # [Ea]
    s_offset: ti.types.ndarray(dtype=ti.i32, ndim=1),  # [N+1] CSR offsets into s_*
    s_ij: ti.types.ndarray(dtype=ti.i32, ndim=2),  # [Es, 2]
    s_value: ti.types.ndarray(dtype=ti.f64, ndim=1),  # [Es]
    out: ti.types.ndarray(dtype=ti.f64, ndim=3),  # [C, 2H-1, 2W-1], zeroed by the caller
):
    h = (out.shape[1] + 1) // 2
    w = (out.shape[2] + 1) // 2
    for c in range(chunk_start.shape[0] - 1):
        for t in range(chunk_start[c], chunk_start[c + 1]):
            for e in range(a_offset[t], a_offset[t + 1]):
                pi = a_ij[e, 0]
                pj = a_ij[e, 1]
                va = a_value[e]
                for q in range(s_offset[t], s_offset[t + 1]):
                    out[c, s_ij[q, 0] - pi + h - 1, s_ij[q, 1] - pj + w - 1] += va * s_value[q]
