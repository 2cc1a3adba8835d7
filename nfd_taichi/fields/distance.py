"""Exact Euclidean distance fields and Voronoi labels of regions on the workspace grid.

``distance_field`` is the distance in metres from every pixel centre to the nearest pixel
centre of the region (0 inside it), exact (Felzenszwalb–Huttenlocher, a Taichi kernel in
``nfd_taichi.kernels.edt``); it equals
``scipy.ndimage.distance_transform_edt(~mask, sampling=grid.resolution)``.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..grid import Grid
from ..ti_runtime import ensure_taichi


def as_region_masks(masks, grid: Grid, name: str = "mask") -> torch.Tensor:
    """``masks`` as a bool tensor ``[..., H, W]`` on the grid; else ValueError."""
    if isinstance(masks, np.ndarray):
        masks = torch.from_numpy(masks)
    if not torch.is_tensor(masks):
        raise ValueError(f"{name} must be a bool tensor [..., H, W], got {type(masks).__name__}")
    if masks.dtype != torch.bool:
        raise ValueError(f"{name} must be boolean, got dtype {masks.dtype}")
    grid.check_field(masks, name)
    return masks


def _transform(
    masks: torch.Tensor, out: torch.Tensor, scale: float, root: bool, name: str = "mask"
) -> torch.Tensor:
    """Run the EDT kernel on bool ``masks [B, H, W]`` into ``out [B, H, W]`` (f32 or f64).

    An empty mask raises ``ValueError`` naming its flat batch index.
    """
    ensure_taichi()
    import taichi as ti

    from nfd_taichi.kernels import edt

    B, H, W = masks.shape
    if B > 0:
        empty = torch.empty(B, dtype=torch.int32)
        edt.distance_transform(
            masks.contiguous().view(torch.uint8),
            torch.empty((B, W, H), dtype=torch.int32),
            torch.empty((B, H), dtype=torch.int32),
            torch.empty((B, H + 1), dtype=torch.float64),
            out,
            empty,
            scale,
            root,
            ti.f64 if out.dtype == torch.float64 else ti.f32,
        )
        if bool(empty.any()):
            index = int(torch.nonzero(empty)[0, 0])
            raise ValueError(f"{name} is empty (no pixel set) at flat batch index {index}")
    return out


def squared_pixel_distance(masks: torch.Tensor, name: str = "mask") -> torch.Tensor:
    """Exact squared distance in pixels² (float64, integer-valued) of bool masks ``[B, H, W]``."""
    out = torch.empty(masks.shape, dtype=torch.float64)
    return _transform(masks, out, 1.0, False, name)


def distance_field(
    mask, grid: Grid | None = None, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """Distance in metres ``[..., H, W]`` from each pixel centre to the nearest region pixel.

    ``mask`` bool ``[..., H, W]`` (any batch shape); 0 inside the region. An empty mask has
    no distance field and raises ``ValueError``. ``dtype``: float32 (default) or float64.
    """
    if dtype not in (torch.float32, torch.float64):
        raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
    grid = grid or Grid()
    masks = as_region_masks(mask, grid)
    flat = masks.reshape(-1, *grid.shape).cpu()
    out = torch.empty(flat.shape, dtype=dtype)
    _transform(flat, out, grid.resolution, True)
    return out.reshape(masks.shape).to(masks.device)


def voronoi_labels(masks, grid: Grid | None = None) -> torch.Tensor:
    """Index of the nearest of ``N`` regions ``masks [N, H, W]`` for every pixel, int64 ``[H, W]``.

    "Nearest" is by the exact distance of ``distance_field``; ties go to the lower index
    (a pixel inside several regions gets the first of them).
    """
    grid = grid or Grid()
    masks = as_region_masks(masks, grid, "masks")
    if masks.dim() != 3 or masks.shape[0] < 1:
        raise ValueError(f"masks must be [N, H, W] with N >= 1, got shape {tuple(masks.shape)}")
    ensure_taichi()
    from nfd_taichi.kernels import voronoi

    d2 = squared_pixel_distance(masks.cpu(), "masks")
    labels = torch.empty(grid.shape, dtype=torch.int64)
    voronoi.nearest_label(d2, labels)
    return labels.to(masks.device)


def geodesic_distance_field(mask, blocked, grid: Grid | None = None) -> torch.Tensor:
    """Distance in metres ``[H, W]`` (float64) from each pixel to the region ``mask`` along
    paths that avoid the ``blocked`` pixels (obstacles), on the 16-neighbourhood chamfer metric
    of ``nfd_taichi.kernels.geodesic`` (within 3 % of the Euclidean distance in open space).

    Blocked pixels, and free ones no path reaches, get the largest distance reached (mass
    there is as far from the goal as any). ``mask``/``blocked`` bool ``[H, W]``; a region
    pixel that is also blocked stays a region pixel. An empty region raises ``ValueError``.
    """
    grid = grid or Grid()
    region = as_region_masks(mask, grid, "mask").cpu()
    wall = as_region_masks(blocked, grid, "blocked").cpu()
    if region.dim() != 2 or wall.dim() != 2:
        raise ValueError("geodesic_distance_field takes one [H, W] region and one [H, W] mask")
    if not bool(region.any()):
        raise ValueError("mask is empty (no pixel set): a distance field needs a region")
    ensure_taichi()
    from nfd_taichi.kernels import geodesic

    free = (~wall | region).to(torch.uint8).contiguous()
    a = torch.where(region, 0.0, math.inf).to(torch.float64).contiguous()
    sweeps = geodesic.relax(a, free, a.numel())  # a shortest path visits each pixel once
    if sweeps >= a.numel():  # pragma: no cover - cannot happen: every sweep fixes a pixel
        raise RuntimeError("geodesic relaxation did not converge")
    reached = torch.isfinite(a) & free.bool()
    a[~reached] = float(a[reached].max())
    return a * grid.resolution


def geodesic_distance_dijkstra(region: np.ndarray, blocked: np.ndarray) -> np.ndarray:
    """Reference for ``geodesic_distance_field``: ``geodesic_graph`` solved by
    ``scipy.sparse.csgraph.dijkstra``; in pixels, ``inf`` where no path reaches."""
    from scipy.sparse.csgraph import dijkstra

    graph = geodesic_graph(region, blocked)
    return dijkstra(graph, indices=np.flatnonzero(region), min_only=True).reshape(region.shape)


def geodesic_graph(region: np.ndarray, blocked: np.ndarray):
    """The 16-neighbour chamfer graph of ``nfd_taichi.kernels.geodesic`` as a scipy CSR
    matrix (edge weights in pixels, no step cutting past a blocked pixel), pixels flattened
    row-major. Bool ``[H, W]`` arrays; built in Python, so slow — a test/benchmark reference."""
    from scipy.sparse import coo_matrix

    from nfd_taichi.kernels.geodesic import STEPS

    h, w = region.shape
    free = ~blocked | region

    def ok(i: int, j: int) -> bool:
        return 0 <= i < h and 0 <= j < w and bool(free[i, j])

    rows, cols, vals = [], [], []
    for i, j in zip(*np.nonzero(free), strict=True):
        for di, dj in STEPS:
            passes = [(i + di, j + dj)]
            if abs(di) == 1 and abs(dj) == 1:
                passes += [(i + di, j), (i, j + dj)]
            elif abs(di) == 1 and abs(dj) == 2:
                passes += [(i, j + dj // 2), (i + di, j + dj // 2)]
            elif abs(di) == 2 and abs(dj) == 1:
                passes += [(i + di // 2, j), (i + di // 2, j + dj)]
            if all(ok(a, b) for a, b in passes):
                rows.append((i + di) * w + j + dj)  # distances flow out of the region
                cols.append(i * w + j)
                vals.append(float(np.hypot(di, dj)))
    return coo_matrix((vals, (rows, cols)), shape=(h * w, h * w)).tocsr()
