"""Nearest-region labels from per-region squared distance fields (ties -> lower index)."""

import taichi as ti


@ti.kernel
def nearest_label(d2: ti.types.ndarray(ndim=3), labels: ti.types.ndarray(ndim=2)):
    """``labels[i, j] = argmin_n d2[n, i, j]``, the first index among equal minima.

    ``d2`` f64 ``[N, H, W]`` (exact integer squared distances, so ties are exact).
    """
    for i, j in ti.ndrange(d2.shape[1], d2.shape[2]):
        best = 0
        best_d = d2[0, i, j]
        for n in range(1, d2.shape[0]):
            if d2[n, i, j] < best_d:  # strict: an equal distance keeps the lower index
                best = n
                best_d = d2[n, i, j]
        labels[i, j] = best
