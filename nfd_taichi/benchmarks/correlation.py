"""Benchmark: sparse Taichi pair accumulation vs the dense numpy FFT reference for C(d).

Inputs mimic the dataset's sparsity: ȧ = r(x_{t+1}) - r(x_t) rendered by ``render_pusher`` for
random 1 cm blade steps on the 64² grid (~180 non-zero pixels), and ṡ non-zero on 40% of a
12×12-pixel window ahead of the blade (~58 pixels; one real pybullet episode gave 60 non-zero
ṡ pixels and 192 non-zero ȧ pixels per transition on average). Both methods get the same normalised fields;
the sparse timing includes extracting the non-zero entries. Best of ``repeats`` runs each.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from ..analysis.pairs import cross_correlation_fft, cross_correlation_sparse, unit_norm_magnitudes
from ..fields.rasterize import render_pusher
from ..grid import Grid


def synthetic_changes(n: int, grid: Grid, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``(ȧ, ṡ)`` ``[n, H, W]`` with the sparsity of real pushes (see the module docstring)."""
    rng = np.random.default_rng(seed)
    x0 = np.stack(
        [
            rng.uniform(grid.x_min + 0.1, grid.x_max - 0.1, n),
            rng.uniform(grid.y_min + 0.1, grid.y_max - 0.1, n),
            rng.uniform(-np.pi, np.pi, n),
        ],
        1,
    )
    x1 = x0.copy()
    x1[:, 0] += 0.01 * np.cos(x0[:, 2])
    x1[:, 1] += 0.01 * np.sin(x0[:, 2])
    r = render_pusher(torch.from_numpy(np.stack([x0, x1], 1)), grid).numpy()
    ahead = x1[:, :2] + 0.02 * np.stack([np.cos(x0[:, 2]), np.sin(x0[:, 2])], 1)
    centre = np.clip(grid.world_to_pixel(ahead).astype(int), 6, np.array(grid.shape) - 6)
    s = np.zeros_like(r[:, 0])
    for t, (i, j) in enumerate(centre):
        window = rng.normal(size=(12, 12)) * (rng.random((12, 12)) < 0.4)
        s[t, i - 6 : i + 6, j - 6 : j + 6] = window
    return r[:, 1] - r[:, 0], s


def _best_time(fn, repeats: int) -> tuple[float, np.ndarray]:
    best, out = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def run(quick: bool = False) -> dict:
    grid = Grid()
    n = 500 if quick else 4000
    a, s = synthetic_changes(n, grid)
    a, _ = unit_norm_magnitudes(a)
    s, _ = unit_norm_magnitudes(s)
    cross_correlation_sparse(a[:2], s[:2])  # compile outside the timing
    repeats = 2 if quick else 3
    t_sparse, x_sparse = _best_time(lambda: cross_correlation_sparse(a, s), repeats)
    t_fft, x_fft = _best_time(lambda: cross_correlation_fft(a, s), repeats)
    result = {
        "transitions": n,
        "grid": grid.n,
        "nnz_a_mean": float((a != 0).sum((1, 2)).mean()),
        "nnz_s_mean": float((s != 0).sum((1, 2)).mean()),
        "taichi_sparse_s": t_sparse,
        "numpy_fft_s": t_fft,
        "fft_over_taichi": t_fft / t_sparse,
        "max_rel_diff": float(np.abs(x_sparse - x_fft).max() / np.abs(x_fft).max()),
    }
    for k, v in result.items():
        print(f"  {k:18s} {v:.4g}" if isinstance(v, float) else f"  {k:18s} {v}", flush=True)
    return result
