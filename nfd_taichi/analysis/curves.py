"""Locality analysis (paper Fig. 3, appendix "Spatial Correlation Analysis").

Two curves of distance ``d`` between a pusher pixel and a pile pixel, both normalised to their
value at ``d = 0`` and fitted with ``exp(-d/ξ)``:

- **Dataset** ``C(d)``: the mean over all pixel pairs ``(i, j)`` at distance ``d`` of
  ``|ȧ_i|·|ṡ_j|`` with ``ȧ = r(x_{t+1}) - r(x_t)`` and ``ṡ = s_{t+1} - s_t``, averaged over
  transitions. Normalisation (the appendix drops ``σ_ȧ σ_ṡ`` "as we assume they are
  normalized"): each transition's ``|ȧ|`` and ``|ṡ|`` are scaled to unit L2 norm, so every
  transition weighs the same; transitions where either change is all zero (the pusher missed
  the pile) carry no correlation and are skipped. Magnitudes, not signed values: a moving blade
  makes ȧ positive at its front and negative at its back and ṡ negative where it clears the
  pile and positive where the pile is heaped, so signed products cancel when binned by
  |distance|; magnitudes give the positive, decaying curve the paper plots.
- **Model** ``Ĉ(d)``: the mean over pairs at distance ``d`` of ``|∂ŝ_{t+1,i} / ∂ȧ_j|``. ȧ is
  perturbed holding ``r(x_t)`` fixed, so ``∂/∂ȧ = ∂/∂r(x_{t+1})`` (``wrt="r_t"`` takes the
  appendix's literal ``∂f/∂r(x_t)`` instead). One vector-Jacobian
  product per random output pixel ``i`` gives the whole row ``j``; rows are sampled at random.
  Absolute values again: at random weights the signed mean is zero for every model.

Pairs are accumulated by displacement ``q - p`` into a ``[2H-1, 2W-1]`` map (sparse Taichi
kernel ``kernels/correlation.py``, or the dense FFT reference here) and then averaged over
distance bins: ``value[k] = Σ_{δ in bin k} sum[δ] / Σ_{δ in bin k} count[δ]``, where
``count[δ] = (H - |δ_i|)(W - |δ_j|)`` pairs per transition for the dataset.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from ..fields.rasterize import render_pusher
from ..grid import Grid
from .pairs import (
    _check_pair,
    _check_shape,
    cross_correlation_fft,
    cross_correlation_sparse,
    displacement_distances,
    displacement_pair_counts,
    unit_norm_magnitudes,
)


def distance_bin_edges(grid: Grid, bins: int, max_distance: float | None = None) -> np.ndarray:
    """``bins + 1`` equal-width edges from 0 to ``max_distance`` metres (default half the
    workspace's shorter side).

    With the defaults (32 bins, 0.2 m) a bin is one pixel wide and the first bin holds only
    ``d = 0``, so "normalised to C(0)" is exact.
    """
    if int(bins) != bins or bins < 2:
        raise ValueError(f"bins must be an integer >= 2, got {bins}")
    d_max = min(grid.sides) / 2 if max_distance is None else float(max_distance)
    if not (d_max > 0 and math.isfinite(d_max)):
        raise ValueError(f"max_distance must be positive and finite, got {max_distance}")
    return np.linspace(0.0, d_max, int(bins) + 1)


@dataclass
class CorrelationCurve:
    """A correlation function binned by distance (metres); ``value`` is normalised to bin 0."""

    name: str
    distance: np.ndarray  # [B] pair-weighted mean distance of each bin, metres
    value: np.ndarray  # [B] C(d) / C(0)
    pairs: np.ndarray  # [B] pairs (or sampled pairs) behind each bin
    edges: np.ndarray  # [B+1] metres
    workspace: float  # the workspace's shorter side in metres, for distances as a fraction
    spread: np.ndarray | None = None  # [B] std over seeds of the normalised curve
    info: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        out = {
            "name": self.name,
            "distance_m": self.distance.tolist(),
            "distance_fraction": (self.distance / self.workspace).tolist(),
            "value": self.value.tolist(),
            "pairs": self.pairs.tolist(),
            "edges_m": self.edges.tolist(),
            "info": self.info,
        }
        if self.spread is not None:
            out["spread"] = self.spread.tolist()
        return out


def binned_curve(
    sum_map: np.ndarray,
    count_map: np.ndarray,
    grid: Grid,
    edges: np.ndarray,
    name: str = "C",
) -> CorrelationCurve:
    """Average a displacement map over distance bins and normalise it to the first bin.

    ``sum_map`` holds summed pair products and ``count_map`` the number of pairs behind them,
    both ``[2H-1, 2W-1]``. Bins without pairs get NaN. Raises ``ValueError`` when the first
    bin is zero (nothing correlated at ``d = 0``; there is no curve to normalise).
    """
    sum_map = np.asarray(sum_map, dtype=np.float64)
    count_map = np.asarray(count_map, dtype=np.float64)
    if sum_map.shape != count_map.shape or sum_map.ndim != 2:
        raise ValueError(
            f"sum_map and count_map must be one [2H-1, 2W-1] shape, got {sum_map.shape}, {count_map.shape}"
        )
    h, w = (sum_map.shape[0] + 1) // 2, (sum_map.shape[1] + 1) // 2
    dist = displacement_distances((h, w), grid.resolution)
    edges = np.asarray(edges, dtype=np.float64)
    nb = len(edges) - 1
    idx = np.digitize(dist, edges) - 1  # bin k holds edges[k] <= d < edges[k+1]
    ok = (idx >= 0) & (idx < nb)
    sums = np.bincount(idx[ok], sum_map[ok], minlength=nb)
    counts = np.bincount(idx[ok], count_map[ok], minlength=nb)
    dsum = np.bincount(idx[ok], (count_map * dist)[ok], minlength=nb)
    with np.errstate(invalid="ignore", divide="ignore"):
        value = np.where(counts > 0, sums / counts, np.nan)
        distance = np.where(counts > 0, dsum / counts, 0.5 * (edges[:-1] + edges[1:]))
    if not (np.isfinite(value[0]) and value[0] > 0):
        raise ValueError(
            f"{name}: the first distance bin has no positive correlation to normalise by"
        )
    return CorrelationCurve(name, distance, value / value[0], counts, edges, min(grid.sides))


class PairAccumulator:
    """Running ``Σ`` of normalised displacement maps over batches of transitions.

    ``method``: ``"taichi"`` (sparse kernel) or ``"fft"`` (dense numpy reference).
    """

    def __init__(self, shape: tuple[int, int], method: str = "taichi") -> None:
        if method not in ("taichi", "fft"):
            raise ValueError(f"method must be 'taichi' or 'fft', got {method!r}")
        h, w = _check_shape(shape)
        self.shape = (h, w)
        self.method = method
        self.sum_map = np.zeros((2 * h - 1, 2 * w - 1))
        self.used = 0  # transitions with both changes non-zero
        self.skipped = 0

    def add(self, a_dot: np.ndarray, s_dot: np.ndarray) -> None:
        """Add transitions given as raw changes ``ȧ``, ``ṡ`` ``[N, H, W]`` (normalised here)."""
        a, s = _check_pair(a_dot, s_dot)
        if a.shape[-2:] != tuple(self.shape):
            raise ValueError(f"fields must be {tuple(self.shape)}, got {a.shape[-2:]}")
        a, keep_a = unit_norm_magnitudes(a)
        s, keep_s = unit_norm_magnitudes(s)
        keep = keep_a & keep_s
        self.used += int(keep.sum())
        self.skipped += int((~keep).sum())
        if keep.any():
            xcorr = cross_correlation_sparse if self.method == "taichi" else cross_correlation_fft
            self.sum_map += xcorr(a[keep], s[keep])

    def curve(self, grid: Grid, edges: np.ndarray, name: str = "dataset") -> CorrelationCurve:
        if self.used == 0:
            raise ValueError(
                "no transition had both a pusher change and a field change; C(d) is undefined"
            )
        count_map = displacement_pair_counts(self.shape) * self.used
        curve = binned_curve(self.sum_map, count_map, grid, edges, name)
        curve.info.update(transitions_used=self.used, transitions_skipped=self.skipped)
        return curve


def dataset_correlation(
    batches: Iterable[tuple[np.ndarray, np.ndarray]],
    grid: Grid,
    edges: np.ndarray,
    method: str = "taichi",
    name: str = "dataset",
) -> CorrelationCurve:
    """``C(d)`` over batches of ``(ȧ, ṡ)`` ``[N, H, W]`` arrays (raw, un-normalised changes)."""
    acc = PairAccumulator(grid.shape, method)
    for a_dot, s_dot in batches:
        acc.add(a_dot, s_dot)
    return acc.curve(grid, edges, name)


def transition_changes(
    dataset,
    indices: np.ndarray,
    batch_size: int = 512,
) -> Iterable[tuple[np.ndarray, np.ndarray]]:
    """Yield ``(ȧ, ṡ)`` batches for the chosen transitions of a ``TransitionDataset``.

    ȧ is rendered from the stored poses with the dataset's pusher shape and the model's
    rasterizer (``render_pusher``), exactly as the model sees actions.
    """
    grid = dataset.grid
    length, thickness = dataset.pusher["length"], dataset.pusher["thickness"]
    indices = np.sort(np.asarray(indices, dtype=np.int64))  # h5py reads need increasing indices
    for start in range(0, len(indices), batch_size):
        idx = indices[start : start + batch_size]
        s_t = np.asarray(dataset.s_t[idx], dtype=np.float64)
        s_t1 = np.asarray(dataset.s_t1[idx], dtype=np.float64)
        poses = torch.from_numpy(
            np.stack([dataset.x_t[idx], dataset.x_t1[idx]], 1).astype(np.float64)
        )
        r = render_pusher(poses, grid, length, thickness).numpy()
        yield r[:, 1] - r[:, 0], s_t1 - s_t


InputSampler = Callable[[int, torch.Generator], tuple[torch.Tensor, torch.Tensor, torch.Tensor]]


def uniform_inputs(shape: tuple[int, int], dtype: torch.dtype = torch.float32) -> InputSampler:
    """Random inputs as the paper uses for untrained nets: s, r_t, r_t1 i.i.d. uniform in [0, 1]."""
    h, w = _check_shape(shape)

    def sample(n: int, gen: torch.Generator):
        x = torch.rand(3, n, h, w, generator=gen, dtype=dtype)
        return x[0], x[1], x[2]

    return sample


def jacobian_displacement_maps(
    model: nn.Module,
    inputs: InputSampler,
    samples: int,
    seed: int,
    batch_size: int = 128,
    wrt: str = "r_t1",
) -> tuple[np.ndarray, np.ndarray]:
    """Summed ``|∂ŝ_i/∂x_j|`` (``x`` = the ``wrt`` input) by displacement ``j - i``, and pair counts.

    ``samples`` rows of the Jacobian, each for a random input batch element and a uniformly
    random output pixel ``i``; one backward pass per batch (samples in a batch are
    independent: the models have no batch coupling and are run in eval mode).
    """
    if int(samples) != samples or samples < 1:
        raise ValueError(f"samples must be a positive integer, got {samples}")
    if wrt not in ("r_t1", "r_t"):
        raise ValueError(f"wrt must be 'r_t1' or 'r_t', got {wrt!r}")
    gen = torch.Generator().manual_seed(int(seed))
    model.eval()
    sum_map = count_map = None
    done = 0
    while done < samples:
        n = min(batch_size, samples - done)
        s, r_t, r_t1 = inputs(n, gen)
        h, w = s.shape[-2:]
        if sum_map is None:
            sum_map = np.zeros((2 * h - 1, 2 * w - 1))
            count_map = np.zeros_like(sum_map)
        pix = torch.randint(0, h * w, (n,), generator=gen)
        r_t, r_t1 = r_t.detach().clone(), r_t1.detach().clone()
        x = r_t1 if wrt == "r_t1" else r_t
        x.requires_grad_(True)
        out = model(s, r_t, r_t1).reshape(n, -1)
        picked = out[torch.arange(n), pix].sum()
        grad = None
        if picked.requires_grad:  # a model may ignore the input entirely: zero Jacobian
            (grad,) = torch.autograd.grad(picked, x, allow_unused=True)
        grad = torch.zeros_like(x) if grad is None else grad
        g = grad.detach().abs().double().numpy()
        for b, p in enumerate(pix.tolist()):
            i, j = divmod(p, w)
            sum_map[h - 1 - i : 2 * h - 1 - i, w - 1 - j : 2 * w - 1 - j] += g[b]
            count_map[h - 1 - i : 2 * h - 1 - i, w - 1 - j : 2 * w - 1 - j] += 1.0
        done += n
    return sum_map, count_map


def model_correlation(
    make_model: Callable[[int], nn.Module],
    inputs: InputSampler,
    grid: Grid,
    edges: np.ndarray,
    seeds: Iterable[int],
    samples: int,
    name: str = "model",
    progress: Callable[[], None] | None = None,
    wrt: str = "r_t1",
) -> CorrelationCurve:
    """``Ĉ(d)``: mean over seeds of each seed's normalised curve; ``spread`` = std over seeds.

    ``make_model(seed)`` returns the network for one seed (random weights for untrained nets);
    the same seed draws its inputs and sampled output pixels.
    """
    curves = []
    for seed in seeds:
        model = make_model(int(seed))
        sums, counts = jacobian_displacement_maps(model, inputs, samples, seed, wrt=wrt)
        curves.append(binned_curve(sums, counts, grid, edges, name))
        if progress is not None:
            progress()
    if not curves:
        raise ValueError("model_correlation needs at least one seed")
    values = np.stack([c.value for c in curves])
    mean = curves[0]
    mean.value = values.mean(0)
    mean.spread = values.std(0)
    mean.pairs = np.sum([c.pairs for c in curves], axis=0)
    mean.info.update(seeds=len(curves), samples_per_seed=int(samples), wrt=wrt)
    return mean


def dataset_inputs(dataset, indices: np.ndarray, stride: int = 1) -> InputSampler:
    """Inputs ``(s_t, r(x_t), r(x_{t+k}))`` drawn at random from the given dataset rows (for the
    trained model, whose Jacobian only means something on the data it was trained on), ``k``
    the model's ``stride``: the pose ``k`` recorded steps on in the same push."""
    from ..training.data import stride_pairs

    k = int(stride)
    arrays = (np.asarray(getattr(dataset, n)) for n in ("episode", "push", "step"))
    starts, ends = stride_pairs(*arrays, k)
    keep = np.isin(starts, np.asarray(indices, dtype=np.int64))
    by_row = np.argsort(starts[keep], kind="stable")  # draws index the rows in file order
    starts, ends = starts[keep][by_row], ends[keep][by_row]
    if len(starts) == 0:
        raise ValueError(f"dataset_inputs needs at least one row with {k} steps of its push")
    length, thickness = dataset.pusher["length"], dataset.pusher["thickness"]

    def sample(n: int, gen: torch.Generator):
        pick = torch.randint(0, len(starts), (n,), generator=gen).numpy()
        rows = starts[pick]
        poses = torch.from_numpy(np.stack([dataset.x_t[rows], dataset.x_t1[ends[pick]]], 1))
        r = render_pusher(poses.float(), dataset.grid, length, thickness)
        return torch.from_numpy(np.asarray(dataset.s_t[rows], dtype=np.float32)), r[:, 0], r[:, 1]

    return sample
