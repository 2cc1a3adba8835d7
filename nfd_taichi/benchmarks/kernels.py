"""Benchmark of the Taichi field kernels against their references, measured in the same run.

- pusher rasterizer, forward + backward, B poses at the grid size: sparse Taichi
  ``render_pusher`` vs the dense torch ``render_pusher_dense`` (upstream gradient fixed, so
  only the rasterizer is timed);
- exact distance field of M masks: Taichi ``distance_field`` vs
  ``scipy.ndimage.distance_transform_edt`` called on each mask;
- geodesic distance round an obstacle: Taichi ``geodesic_distance_field`` vs scipy's
  Dijkstra on the same prebuilt graph (``geodesic_distance_dijkstra`` less its graph build).

Kernels are compiled by a warm-up call first; each figure is the median of several repeats,
interleaved with its reference's.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from nfd_taichi.fields.distance import (
    distance_field,
    geodesic_distance_dijkstra,
    geodesic_distance_field,
    geodesic_graph,
)
from nfd_taichi.fields.rasterize import render_pusher, render_pusher_dense
from nfd_taichi.grid import Grid
from nfd_taichi.ti_runtime import ensure_taichi


def median_seconds(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    """Median wall time of each ``fn()`` over ``repeats`` rounds, after one untimed warm-up
    call each. Rounds interleave the functions, so a change in the machine's load (it is
    shared) biases none of them."""
    for fn in fns.values():
        fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: statistics.median(ts) for name, ts in times.items()}


def benchmark_poses(n: int, grid: Grid, seed: int = 0) -> torch.Tensor:
    """``n`` float32 poses spread over the workspace with random yaw."""
    gen = torch.Generator().manual_seed(seed)
    u = torch.rand(n, 3, generator=gen)
    lo = torch.tensor([grid.x_min, grid.y_min, -math.pi])
    span = torch.tensor([grid.size_x, grid.size_y, 2 * math.pi])
    return lo + u * span


def benchmark_masks(n: int, grid: Grid, seed: int = 0) -> np.ndarray:
    """``n`` goal-like masks: one random box each, plus a few scattered pixels."""
    rng = np.random.default_rng(seed)
    masks = rng.random((n, *grid.shape)) < 2e-3
    for k in range(n):
        i, j = rng.integers(0, np.array(grid.shape) - 8)
        hi, hj = rng.integers(1, 20, size=2)
        masks[k, i : i + hi, j : j + hj] = True
    return masks


def rasterizer_fwd_bwd(render, poses: torch.Tensor, grid: Grid, upstream: torch.Tensor) -> None:
    leaf = poses.detach().clone().requires_grad_()
    render(leaf, grid).backward(upstream)


def run(quick: bool = False) -> dict:
    ensure_taichi()
    grid = Grid()
    n_poses, n_masks, repeats = (256, 32, 3) if quick else (2560, 256, 7)
    results: dict = {
        "grid": list(grid.shape),
        "repeats": repeats,
        "threads": torch.get_num_threads(),
    }

    poses = benchmark_poses(n_poses, grid)
    upstream = torch.randn(n_poses, *grid.shape, generator=torch.Generator().manual_seed(1))
    max_diff = float((render_pusher(poses, grid) - render_pusher_dense(poses, grid)).abs().max())
    t = median_seconds(
        {
            "taichi": lambda: rasterizer_fwd_bwd(render_pusher, poses, grid, upstream),
            "dense": lambda: rasterizer_fwd_bwd(render_pusher_dense, poses, grid, upstream),
        },
        repeats,
    )
    t_taichi, t_dense = t["taichi"], t["dense"]
    results["rasterizer"] = {
        "poses": n_poses,
        "taichi_s": t_taichi,
        "dense_torch_s": t_dense,
        "speedup": t_dense / t_taichi,
        "max_abs_diff": max_diff,
    }
    print(
        f"render_pusher fwd+bwd, B={n_poses} at {grid.shape[0]}x{grid.shape[1]} (float32): "
        f"taichi {t_taichi * 1e3:.1f} ms, dense torch {t_dense * 1e3:.1f} ms, "
        f"ratio {t_dense / t_taichi:.1f}x (max |diff| {max_diff:.1e})",
        flush=True,
    )

    from scipy.ndimage import distance_transform_edt

    masks = benchmark_masks(n_masks, grid)
    masks_t = torch.from_numpy(masks)

    def scipy_edt() -> np.ndarray:
        return np.stack([distance_transform_edt(~m, sampling=grid.resolution) for m in masks])

    max_diff = float(
        np.abs(distance_field(masks_t, grid, torch.float64).numpy() - scipy_edt()).max()
    )
    t = median_seconds(
        {"taichi": lambda: distance_field(masks_t, grid), "scipy": scipy_edt}, 3 * repeats
    )
    t_taichi, t_scipy = t["taichi"], t["scipy"]
    results["distance_field"] = {
        "masks": n_masks,
        "taichi_s": t_taichi,
        "scipy_s": t_scipy,
        "speedup": t_scipy / t_taichi,
        "max_abs_diff_m": max_diff,
    }
    print(
        f"distance_field, {n_masks} masks at {grid.shape[0]}x{grid.shape[1]}: taichi {t_taichi * 1e3:.1f} ms, "
        f"scipy {t_scipy * 1e3:.1f} ms, ratio {t_scipy / t_taichi:.1f}x "
        f"(max |diff| {max_diff:.1e} m)",
        flush=True,
    )

    results["geodesic"] = geodesic_benchmark(grid, repeats)
    return results


def geodesic_benchmark(grid: Grid, repeats: int) -> dict:
    """One planning distance round an obstacle (a 12 cm goal, a 2 cm cylinder between it and
    the far corner): Taichi relaxation sweeps vs scipy Dijkstra on the same graph, built once
    outside the timing."""
    from scipy.sparse.csgraph import dijkstra

    goal = grid.box_mask((grid.center[0] + 0.08, grid.center[1] - 0.08), (0.06, 0.06))
    obstacle = grid.disk_mask((grid.center[0], grid.center[1]), 0.02)
    region, blocked = goal.numpy(), obstacle.numpy()
    graph = geodesic_graph(region, blocked)
    sources = np.flatnonzero(region)
    ref = geodesic_distance_dijkstra(region, blocked)
    got = geodesic_distance_field(goal, obstacle, grid).numpy() / grid.resolution
    reached = np.isfinite(ref)
    max_diff = float(np.abs(got[reached] - ref[reached]).max())
    t = median_seconds(
        {
            "taichi": lambda: geodesic_distance_field(goal, obstacle, grid),
            "scipy": lambda: dijkstra(graph, indices=sources, min_only=True),
        },
        3 * repeats,
    )
    print(
        f"geodesic_distance_field at {grid.shape[0]}x{grid.shape[1]}: taichi {t['taichi'] * 1e3:.1f} ms, "
        f"scipy dijkstra (graph prebuilt) {t['scipy'] * 1e3:.1f} ms, ratio "
        f"{t['scipy'] / t['taichi']:.2f}x (max |diff| {max_diff:.1e} px)",
        flush=True,
    )
    return {
        "taichi_s": t["taichi"],
        "scipy_dijkstra_s": t["scipy"],
        "speedup": t["scipy"] / t["taichi"],
        "max_abs_diff_px": max_diff,
    }
