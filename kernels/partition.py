"""Mass of a field in each cell of a fixed partition of the pixels, and its adjoint."""

import taichi as ti


@ti.kernel
def cell_sums(
    field: ti.types.ndarray(ndim=3),
    labels: ti.types.ndarray(ndim=2),
    sums: ti.types.ndarray(ndim=2),
):
    """``sums[b, c] = Σ_{labels[i,j] = c} field[b, i, j]``; ``sums`` f64 ``[B, C]``, pre-zeroed.

    One thread per field, pixels in row-major order: a fixed summation order, so the sums
    are deterministic. ``labels`` must lie in ``[0, C)``.
    """
    for b in range(field.shape[0]):
        for i, j in ti.ndrange(field.shape[1], field.shape[2]):
            sums[b, labels[i, j]] += ti.cast(field[b, i, j], ti.f64)


@ti.kernel
def cell_sums_adjoint(
    grad_sums: ti.types.ndarray(ndim=2),
    labels: ti.types.ndarray(ndim=2),
    grad_field: ti.types.ndarray(ndim=3),
    fp: ti.template(),
):
    """``grad_field[b, i, j] = grad_sums[b, labels[i, j]]`` (each pixel's cell gradient)."""
    for b, i, j in ti.ndrange(grad_field.shape[0], grad_field.shape[1], grad_field.shape[2]):
        grad_field[b, i, j] = ti.cast(grad_sums[b, labels[i, j]], fp)
