"""The whole locality analysis: dataset C(d), model Ĉ(d) of the untrained FCN and MLP and
the trained NFD model, and their exp(-d/ξ) fits."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from ..models import MLPDynamics, NFDModel
from ..models.checkpoint import model_stride
from .curves import (
    CorrelationCurve,
    PairAccumulator,
    dataset_inputs,
    distance_bin_edges,
    model_correlation,
    transition_changes,
    uniform_inputs,
)
from .fit import ExpFit, fit_correlation_length


def analyse(
    dataset,
    samples: int | None = None,
    bins: int = 32,
    seed: int = 0,
    seeds: int = 3,
    model_samples: int = 256,
    mlp_samples: int = 1024,
    wrt: str = "r_t1",
    checkpoint: str | Path | None = None,
    max_distance: float | None = None,
    progress: bool = True,
) -> tuple[list[CorrelationCurve], list[ExpFit]]:
    """Dataset ``C(d)`` and ``Ĉ(d)`` of the untrained FCN, the untrained MLP and (with
    ``checkpoint``) the trained NFD model, with their ``exp(-d/ξ)`` fits.

    ``samples`` transitions are drawn at random (``seed``) from ``dataset`` (None: all of them);
    each model curve averages ``seeds`` random initialisations (seeds ``seed .. seed+seeds-1``)
    with ``model_samples`` Jacobian rows each (``mlp_samples`` for the cheap MLP, whose C(0)
    needs more rows for the same noise).
    """
    grid = dataset.grid
    edges = distance_bin_edges(grid, bins, max_distance)
    rng = np.random.default_rng(seed)
    n = len(dataset)
    if samples is not None and not (int(samples) == samples and samples >= 1):
        raise ValueError(f"samples must be a positive integer or None (all), got {samples}")
    if n == 0:
        raise ValueError("the dataset has no transitions")
    take = n if samples is None else min(int(samples), n)
    indices = np.sort(rng.choice(n, size=take, replace=False))

    acc = PairAccumulator(grid.shape)
    batch = 512
    with tqdm(total=take, desc="C(d) dataset", unit="tr", disable=not progress) as bar:
        for a_dot, s_dot in transition_changes(dataset, indices, batch):
            acc.add(a_dot, s_dot)
            bar.update(len(a_dot))
    curves = [acc.curve(grid, edges, "dataset")]

    seed_list = list(range(seed, seed + int(seeds)))
    uniform = uniform_inputs(grid.shape)

    def fcn(k: int) -> nn.Module:
        torch.manual_seed(k)
        return NFDModel(grid=grid)

    def mlp(k: int) -> nn.Module:
        torch.manual_seed(k)
        return MLPDynamics(grid.shape)

    jobs = [("FCN (untrained)", fcn, uniform, model_samples, seed_list)]
    jobs.append(("MLP (untrained)", mlp, uniform, mlp_samples, seed_list))
    if checkpoint is not None:
        trained = NFDModel.load(checkpoint, grid)
        jobs.append(
            (
                "NFD (trained)",
                lambda k: trained,
                dataset_inputs(dataset, indices, model_stride(trained)),
                model_samples,
                seed_list,
            )
        )
    with tqdm(
        total=sum(len(j[4]) for j in jobs), desc="Ĉ(d) models", unit="seed", disable=not progress
    ) as bar:
        for name, make, inputs, rows, model_seeds in jobs:
            curves.append(
                model_correlation(
                    make, inputs, grid, edges, model_seeds, rows, name, bar.update, wrt
                )
            )
    fits = [fit_correlation_length(c.distance, c.value) for c in curves]
    return curves, fits
