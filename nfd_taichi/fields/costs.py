"""Task costs on a density field ``s`` (paper §3.4 and appendix), differentiable w.r.t. ``s``.

Units: ``s`` is the covered fraction of each pixel, so ``Σ s`` is a mass in pixels (of area);
distances are in pixels (``distance_field / grid.resolution``). Hence ``α1⟨EDF, s⟩`` is
"mass × pixels to the goal", and ``α2 = 2`` makes a unit of mass inside the goal worth two
pixels of distance. Standard deviations of cell masses are population std (divide by the
number of cells, ``torch.std(..., correction=0)``, whose gradient at zero spread is 0).

Every cost takes ``s [..., H, W]`` and returns ``[...]``. The per-cell mass sums (Voronoi
cells for ``split_cost``, a coarse grid for ``spread_cost``) are the Taichi kernels of
``nfd_taichi.kernels.partition`` with their own backward (``cell_masses``).
"""

from __future__ import annotations

import math

import torch
from torch.autograd.function import once_differentiable

from ..grid import Grid
from ..ti_runtime import ensure_taichi
from .distance import as_region_masks, distance_field, geodesic_distance_field, voronoi_labels
from .rasterize import taichi_float


def _check_density(s: torch.Tensor, grid: Grid, name: str = "s") -> None:
    if not torch.is_tensor(s):
        raise ValueError(f"{name} must be a torch.Tensor [..., H, W], got {type(s).__name__}")
    if s.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"{name} must be float32 or float64, got {s.dtype}")
    grid.check_field(s, name)


def _check_weight(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    return value


class _CellMasses(torch.autograd.Function):
    """``[B, H, W]`` fields -> ``[B, C]`` per-cell sums via Taichi; backward = the adjoint kernel."""

    @staticmethod
    def forward(ctx, s: torch.Tensor, labels: torch.Tensor, n_cells: int) -> torch.Tensor:
        from nfd_taichi.kernels import partition

        flat = s.detach().contiguous()
        sums = torch.zeros((flat.shape[0], n_cells), dtype=torch.float64)
        if flat.shape[0] > 0:
            partition.cell_sums(flat, labels, sums)
        ctx.save_for_backward(labels)
        ctx.dtype = flat.dtype
        return sums.to(flat.dtype)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_sums: torch.Tensor):
        from nfd_taichi.kernels import partition

        (labels,) = ctx.saved_tensors
        g = grad_sums.detach().to(ctx.dtype).contiguous()
        grad = torch.empty((g.shape[0], *labels.shape), dtype=ctx.dtype)  # fresh every call
        if g.shape[0] > 0:
            partition.cell_sums_adjoint(g, labels, grad, taichi_float(ctx.dtype))
        return grad, None, None


def cell_masses(s: torch.Tensor, labels: torch.Tensor, n_cells: int) -> torch.Tensor:
    """Mass of ``s [..., H, W]`` in each cell of the partition ``labels [H, W]`` -> ``[..., n_cells]``.

    ``labels`` are integer cell indices in ``[0, n_cells)``; differentiable w.r.t. ``s``.
    """
    if not torch.is_tensor(s) or s.dtype not in (torch.float32, torch.float64):
        raise ValueError("s must be a float32 or float64 torch.Tensor [..., H, W]")
    if not torch.is_tensor(labels) or labels.dtype not in (torch.int32, torch.int64):
        raise ValueError("labels must be an integer torch.Tensor [H, W]")
    if s.dim() < 2 or labels.shape != s.shape[-2:]:
        raise ValueError(
            f"labels shape {tuple(labels.shape)} must equal the trailing shape of s {tuple(s.shape)}"
        )
    n_cells = int(n_cells)
    if n_cells < 1 or int(labels.min()) < 0 or int(labels.max()) >= n_cells:
        raise ValueError(f"labels must lie in [0, n_cells) with n_cells = {n_cells} >= 1")
    ensure_taichi()
    lab = labels.to(device=s.device, dtype=torch.int32).contiguous()
    batch = s.shape[:-2]
    out = _CellMasses.apply(s.reshape(-1, *s.shape[-2:]), lab, n_cells)
    return out.reshape(*batch, n_cells)


def goal_distance_pixels(
    goal_mask, grid: Grid, dtype: torch.dtype = torch.float32, distance: torch.Tensor | None = None
):
    """``(EDF in pixels, inside mask)`` of one goal ``[H, W]`` or several ``[N, H, W]``.

    The EDF of several goals is the minimum of their EDFs; inside is their union. An empty
    goal raises ``ValueError``. A given ``distance [H, W]`` (pixels) is returned in place of
    the EDF, which is then not computed.
    """
    goals = as_region_masks(goal_mask, grid, "goal_mask")
    if goals.dim() not in (2, 3) or (goals.dim() == 3 and goals.shape[0] < 1):
        raise ValueError(f"goal_mask must be [H, W] or [N, H, W], got shape {tuple(goals.shape)}")
    if goals.dim() == 2:
        goals = goals[None]
    if distance is not None:  # a precomputed distance (pixels), e.g. the geodesic one
        grid.check_field(distance, "distance")
        return distance.to(dtype), goals.any(0).to(dtype)
    edf = distance_field(goals, grid, torch.float64).amin(0) / grid.resolution
    return edf.to(dtype), goals.any(0).to(dtype)


def goal_geodesic_pixels(goal_mask, blocked, grid: Grid) -> torch.Tensor:
    """Distance in pixels ``[H, W]`` (float64) to the nearest of one ``[H, W]`` or several
    ``[N, H, W]`` goals along paths around the ``blocked`` pixels (``geodesic_distance_field``)."""
    goals = as_region_masks(goal_mask, grid, "goal_mask")
    goals = goals[None] if goals.dim() == 2 else goals
    fields = [geodesic_distance_field(g, blocked, grid) for g in goals]
    return torch.stack(fields).amin(0) / grid.resolution


def gather_cost(
    s: torch.Tensor,
    goal_mask,
    grid: Grid | None = None,
    alpha1: float = 1.0,
    alpha2: float = 2.0,
    distance: torch.Tensor | None = None,
) -> torch.Tensor:
    """``α1⟨EDF(G), s⟩ − α2⟨inside(G), s⟩`` per field, ``[...]`` (paper eq. 3, pixel units).

    ``distance [H, W]`` (pixels) replaces the EDF, e.g. the geodesic distance around
    obstacles of ``goal_geodesic_pixels``."""
    grid = grid or Grid()
    _check_density(s, grid)
    alpha1, alpha2 = _check_weight("alpha1", alpha1), _check_weight("alpha2", alpha2)
    edf, inside = goal_distance_pixels(goal_mask, grid, s.dtype, distance)
    return ((alpha1 * edf - alpha2 * inside) * s).sum((-2, -1))


def split_cost(
    s: torch.Tensor,
    goal_masks,
    grid: Grid | None = None,
    alpha1: float = 1.0,
    alpha2: float = 2.0,
    split_weight: float = 1.0,
    distance: torch.Tensor | None = None,
) -> torch.Tensor:
    """Gather cost to the ``N`` goals plus ``split_weight`` × the population std of the mass in
    each goal's Voronoi cell (appendix: an even split across goals). ``goal_masks [N, H, W]``;
    ``distance`` as for ``gather_cost``."""
    grid = grid or Grid()
    _check_density(s, grid)
    split_weight = _check_weight("split_weight", split_weight)
    goals = as_region_masks(goal_masks, grid, "goal_masks")
    if goals.dim() != 3:
        raise ValueError(f"goal_masks must be [N, H, W], got shape {tuple(goals.shape)}")
    labels = voronoi_labels(goals, grid)
    masses = cell_masses(s, labels, goals.shape[0])
    return gather_cost(s, goals, grid, alpha1, alpha2, distance) + split_weight * torch.std(
        masses, dim=-1, correction=0
    )


def coarse_cell_labels(grid: Grid, cells: tuple[int, int] = (4, 4)) -> torch.Tensor:
    """Cell index ``[H, W]`` of a ``cells[0] × cells[1]`` coarse grid (row-major cell order)."""
    try:
        ci, cj = (int(c) for c in cells)
    except (TypeError, ValueError):
        raise ValueError(f"cells must be two integers, got {cells!r}") from None
    H, W = grid.shape
    if not (1 <= ci <= H and 1 <= cj <= W):
        raise ValueError(f"cells must each lie in [1, {H}], got {cells!r}")
    rows = torch.arange(H) * ci // H
    cols = torch.arange(W) * cj // W
    return rows[:, None] * cj + cols[None, :]


def spread_cost(
    s: torch.Tensor, grid: Grid | None = None, cells: tuple[int, int] = (4, 4)
) -> torch.Tensor:
    """Population std of the mass over a coarse ``cells`` grid (appendix: even spreading)."""
    grid = grid or Grid()
    _check_density(s, grid)
    labels = coarse_cell_labels(grid, cells)
    return torch.std(cell_masses(s, labels, int(labels.max()) + 1), dim=-1, correction=0)


def obstacle_cost(field: torch.Tensor, obstacle_mask) -> torch.Tensor:
    """``⟨O, field⟩`` per field ``[...]``: the state term (field = s) or the action term
    (field = the rendered pusher). ``obstacle_mask [H, W]`` bool (or a float weight map)."""
    if not torch.is_tensor(field) or field.dtype not in (torch.float32, torch.float64):
        raise ValueError("field must be a float32 or float64 torch.Tensor [..., H, W]")
    if not torch.is_tensor(obstacle_mask):
        raise ValueError(
            f"obstacle_mask must be a torch.Tensor [H, W], got {type(obstacle_mask).__name__}"
        )
    if field.dim() < 2 or obstacle_mask.shape != field.shape[-2:]:
        raise ValueError(
            f"obstacle_mask shape {tuple(obstacle_mask.shape)} must equal the trailing shape "
            f"of the field {tuple(field.shape)}"
        )
    # a matrix-vector product: no field-sized temporary
    return field.flatten(-2) @ obstacle_mask.to(field.dtype).flatten()
