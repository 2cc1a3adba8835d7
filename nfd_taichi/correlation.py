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
- **Model** ``Ĉ(d)``: the mean over pairs at distance ``d`` of ``|∂ŝ_{t+1,i} / ∂ȧ_j|``. We
  perturb ȧ holding ``r(x_t)`` fixed, so ``∂/∂ȧ = ∂/∂r(x_{t+1})`` (``wrt="r_t"`` takes the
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
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .atomic_io import atomic_write, atomic_write_json
from .grid import Grid

# Upper bound of the displacement-map chunks the Taichi kernel writes in parallel; the result
# is summed over chunks in order, so it is the same for any thread count.
_MAX_CHUNKS = 64
# A fitted ξ beyond this multiple of the largest binned distance means the curve falls by less
# than 1 - exp(-1/5) ≈ 18% over the whole range — flat within the sampling noise of C(0) for
# the model curves: reported as unbounded (ξ = inf; the fitted value is kept in ``xi_fitted``).
UNBOUNDED_FACTOR = 5.0


# --------------------------------------------------------------------------------------------
# geometry of displacements and bins
# --------------------------------------------------------------------------------------------
def displacement_pair_counts(shape: tuple[int, int]) -> np.ndarray:
    """Number of pixel pairs ``(p, p + δ)`` inside an ``H × W`` image, ``[2H-1, 2W-1]`` float64."""
    h, w = _check_shape(shape)
    ci = h - np.abs(np.arange(-(h - 1), h))
    cj = w - np.abs(np.arange(-(w - 1), w))
    return np.outer(ci, cj).astype(np.float64)


def displacement_distances(shape: tuple[int, int], resolution: float) -> np.ndarray:
    """Euclidean length in metres of every displacement ``δ``, ``[2H-1, 2W-1]``."""
    h, w = _check_shape(shape)
    if not resolution > 0:
        raise ValueError(f"resolution must be positive, got {resolution}")
    di = np.arange(-(h - 1), h)[:, None]
    dj = np.arange(-(w - 1), w)[None, :]
    return np.hypot(di, dj) * float(resolution)


def distance_bin_edges(grid: Grid, bins: int, max_distance: float | None = None) -> np.ndarray:
    """``bins + 1`` equal-width edges from 0 to ``max_distance`` metres (default half the side).

    With the defaults (32 bins, 0.2 m) a bin is one pixel wide and the first bin holds only
    ``d = 0``, so "normalised to C(0)" is exact.
    """
    if int(bins) != bins or bins < 2:
        raise ValueError(f"bins must be an integer >= 2, got {bins}")
    d_max = grid.size / 2 if max_distance is None else float(max_distance)
    if not (d_max > 0 and math.isfinite(d_max)):
        raise ValueError(f"max_distance must be positive and finite, got {max_distance}")
    return np.linspace(0.0, d_max, int(bins) + 1)


def _check_shape(shape) -> tuple[int, int]:
    if len(shape) != 2 or any(int(n) != n or n < 1 for n in shape):
        raise ValueError(f"shape must be two positive integers (H, W), got {shape}")
    return int(shape[0]), int(shape[1])


@dataclass
class CorrelationCurve:
    """A correlation function binned by distance (metres); ``value`` is normalised to bin 0."""

    name: str
    distance: np.ndarray  # [B] pair-weighted mean distance of each bin, metres
    value: np.ndarray  # [B] C(d) / C(0)
    pairs: np.ndarray  # [B] pairs (or sampled pairs) behind each bin
    edges: np.ndarray  # [B+1] metres
    workspace: float  # workspace side in metres, for distances as a fraction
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
    return CorrelationCurve(name, distance, value / value[0], counts, edges, grid.size)


# --------------------------------------------------------------------------------------------
# cross-correlation of batches of fields summed over the batch
# --------------------------------------------------------------------------------------------
def _check_pair(a: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(a, dtype=np.float64)
    s = np.asarray(s, dtype=np.float64)
    if a.ndim == 2 and s.ndim == 2:
        a, s = a[None], s[None]
    if a.ndim != 3 or a.shape != s.shape:
        raise ValueError(f"a and s must both be [N, H, W] of one shape, got {a.shape}, {s.shape}")
    if not (np.isfinite(a).all() and np.isfinite(s).all()):
        raise ValueError("a and s must be finite (found NaN or inf)")
    return a, s


def cross_correlation_fft(a: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Reference: ``out[δ] = Σ_n Σ_p a[n, p]·s[n, p + δ]`` via zero-padded FFTs, ``[2H-1, 2W-1]``."""
    a, s = _check_pair(a, s)
    h, w = a.shape[-2:]
    size = (2 * h, 2 * w)  # ≥ 2H-1: no wrap-around between ±(H-1)
    spectrum = (np.conj(np.fft.rfft2(a, s=size)) * np.fft.rfft2(s, s=size)).sum(0)
    full = np.fft.irfft2(spectrum, s=size)
    return full[np.ix_(np.arange(-(h - 1), h) % size[0], np.arange(-(w - 1), w) % size[1])]


def _sparse_rows(fields: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """CSR view of the non-zero entries of ``[N, H, W]``: offsets [N+1], (i, j) [E, 2], values [E]."""
    n, i, j = np.nonzero(fields)
    if n.size >= 2**31:
        raise ValueError(f"{n.size} non-zero entries: more than the kernel's int32 offsets hold")
    offsets = np.zeros(fields.shape[0] + 1, dtype=np.int32)
    offsets[1:] = np.cumsum(np.bincount(n, minlength=fields.shape[0]))
    ij = np.ascontiguousarray(np.stack([i, j], 1).astype(np.int32))
    return offsets, ij, np.ascontiguousarray(fields[n, i, j])


def cross_correlation_sparse(a: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Same as :func:`cross_correlation_fft` by the sparse Taichi pair kernel (exact zeros skipped)."""
    from .kernels.correlation import accumulate_pair_products
    from .ti_runtime import ensure_taichi

    a, s = _check_pair(a, s)
    ensure_taichi()
    n, h, w = a.shape
    a_off, a_ij, a_val = _sparse_rows(a)
    s_off, s_ij, s_val = _sparse_rows(s)
    # chunks of consecutive transitions with about equal pair work, for load balance
    work = np.cumsum(np.diff(a_off).astype(np.float64) * np.diff(s_off))
    chunks = max(1, min(_MAX_CHUNKS, n))
    if work[-1] > 0:
        cuts = np.searchsorted(work, work[-1] * np.arange(1, chunks) / chunks, side="right")
    else:
        cuts = np.linspace(0, n, chunks + 1)[1:-1].astype(np.int64)
    chunk_start = np.unique(np.concatenate([[0], cuts, [n]])).astype(np.int32)
    out = np.zeros((len(chunk_start) - 1, 2 * h - 1, 2 * w - 1), dtype=np.float64)
    if len(a_val) and len(s_val):
        accumulate_pair_products(chunk_start, a_off, a_ij, a_val, s_off, s_ij, s_val, out)
    return out.sum(0)


def unit_norm_magnitudes(changes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``|x| / ‖x‖₂`` per field of ``[N, H, W]`` and the mask ``[N]`` of fields that are not all zero."""
    changes = np.abs(np.asarray(changes, dtype=np.float64))
    norms = np.sqrt((changes**2).sum(axis=(-2, -1)))
    keep = norms > 0
    out = np.zeros_like(changes)
    out[keep] = changes[keep] / norms[keep, None, None]
    return out, keep


# --------------------------------------------------------------------------------------------
# dataset C(d)
# --------------------------------------------------------------------------------------------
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
    from .rasterize import render_pusher

    grid = dataset.grid
    pusher = dataset.meta.get("pusher", {})
    length = float(pusher.get("length", 0.05))
    thickness = float(pusher.get("thickness", 0.01))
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


# --------------------------------------------------------------------------------------------
# model Ĉ(d)
# --------------------------------------------------------------------------------------------
class MLPDynamics(nn.Module):
    """Fully connected baseline with NFD's interface: ``[s, r_t, r_t1]`` flattened → ``s_{t+1}``.

    Only for the locality analysis: an untrained MLP couples every input pixel to every output
    pixel alike, the contrast to the FCN's local receptive field.
    """

    def __init__(self, shape: tuple[int, int], hidden: int = 256, layers: int = 2) -> None:
        super().__init__()
        h, w = _check_shape(shape)
        if int(hidden) != hidden or hidden < 1 or int(layers) != layers or layers < 1:
            raise ValueError(f"hidden and layers must be positive integers, got {hidden}, {layers}")
        self.shape = (h, w)
        dims = [3 * h * w] + [int(hidden)] * int(layers)
        body: list[nn.Module] = []
        for d_in, d_out in zip(dims[:-1], dims[1:], strict=True):
            body += [nn.Linear(d_in, d_out), nn.ReLU()]
        self.net = nn.Sequential(*body, nn.Linear(dims[-1], h * w))

    def forward(self, s: torch.Tensor, r_t: torch.Tensor, r_t1: torch.Tensor) -> torch.Tensor:
        if (
            s.dim() != 3
            or tuple(s.shape[-2:]) != self.shape
            or r_t.shape != s.shape
            or r_t1.shape != s.shape
        ):
            raise ValueError(
                f"forward expects s, r_t, r_t1 all [B, {self.shape[0]}, {self.shape[1]}], got "
                f"{tuple(s.shape)}, {tuple(r_t.shape)}, {tuple(r_t1.shape)}"
            )
        x = torch.cat([s.flatten(1), r_t.flatten(1), r_t1.flatten(1)], 1)
        return torch.sigmoid(self.net(x)).view_as(s)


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


def dataset_inputs(dataset, indices: np.ndarray) -> InputSampler:
    """Inputs ``(s_t, r(x_t), r(x_{t+1}))`` drawn at random from the given dataset rows (for the
    trained model, whose Jacobian only means something on the data it was trained on)."""
    from .rasterize import render_pusher

    indices = np.asarray(indices, dtype=np.int64)
    if len(indices) == 0:
        raise ValueError("dataset_inputs needs at least one row")
    pusher = dataset.meta.get("pusher", {})
    length = float(pusher.get("length", 0.05))
    thickness = float(pusher.get("thickness", 0.01))

    def sample(n: int, gen: torch.Generator):
        rows = indices[torch.randint(0, len(indices), (n,), generator=gen).numpy()]
        poses = torch.from_numpy(np.stack([dataset.x_t[rows], dataset.x_t1[rows]], 1))
        r = render_pusher(poses.float(), dataset.grid, length, thickness)
        return torch.from_numpy(np.asarray(dataset.s_t[rows], dtype=np.float32)), r[:, 0], r[:, 1]

    return sample


# --------------------------------------------------------------------------------------------
# exp(-d/ξ) fit
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ExpFit:
    """Least-squares ``exp(-d/ξ)`` fit to a normalised curve (ξ in metres)."""

    xi: float  # math.inf when unbounded
    xi_fitted: float  # the optimiser's value, even when beyond the range
    rmse: float
    one_over_e: float  # first distance where the curve falls to 1/e (linear interp.); inf if never
    unbounded: bool

    def to_dict(self) -> dict:
        def num(x: float):
            return x if math.isfinite(x) else None

        return {
            "xi_m": num(self.xi),
            "xi_fitted_m": num(self.xi_fitted),
            "rmse": self.rmse,
            "one_over_e_m": num(self.one_over_e),
            "unbounded": self.unbounded,
        }


def fit_correlation_length(distance: np.ndarray, value: np.ndarray) -> ExpFit:
    """Fit ``value ≈ exp(-distance/ξ)`` (value already normalised to 1 at d = 0).

    ξ is reported as ``inf`` (unbounded) when the fit exceeds ``UNBOUNDED_FACTOR`` × the
    largest distance: the curve is then flat on the range measured.
    """
    from scipy.optimize import curve_fit

    d = np.asarray(distance, dtype=np.float64)
    y = np.asarray(value, dtype=np.float64)
    if d.shape != y.shape or d.ndim != 1:
        raise ValueError(f"distance and value must be 1-D of one length, got {d.shape}, {y.shape}")
    ok = np.isfinite(d) & np.isfinite(y)
    if ok.sum() < 2:
        raise ValueError("need at least two finite points to fit a correlation length")
    d, y = d[ok], y[ok]
    d_max = float(d.max())
    if not d_max > 0:
        raise ValueError("distances must span a positive range")
    limit = 1e3 * d_max
    below = np.nonzero(y < 1 / math.e)[0]
    if len(below):
        k = below[0]
        d0, d1, y0, y1 = d[k - 1], d[k], y[k - 1], y[k]
        one_over_e = float(d0 + (y0 - 1 / math.e) * (d1 - d0) / (y0 - y1)) if k > 0 else float(d[0])
    else:
        one_over_e = math.inf
    guess = min(one_over_e, d_max) if math.isfinite(one_over_e) and one_over_e > 0 else d_max
    (xi,), _ = curve_fit(
        lambda x, xi: np.exp(-x / xi), d, y, p0=[guess], bounds=([1e-9 * d_max], [limit])
    )
    rmse = float(np.sqrt(np.mean((np.exp(-d / xi) - y) ** 2)))
    unbounded = bool(xi > UNBOUNDED_FACTOR * d_max)
    return ExpFit(math.inf if unbounded else float(xi), float(xi), rmse, one_over_e, unbounded)


# --------------------------------------------------------------------------------------------
# outputs
# --------------------------------------------------------------------------------------------


def write_json(
    path: str | Path, curves: list[CorrelationCurve], fits: list[ExpFit], extra: dict
) -> None:
    """The binned curves and their fits as JSON, written atomically."""
    doc = {
        **extra,
        "curves": [{**c.to_dict(), "fit": f.to_dict()} for c, f in zip(curves, fits, strict=True)],
    }

    atomic_write_json(path, doc)


_STYLE = {"dataset": "k", "FCN (untrained)": "tab:red", "MLP (untrained)": "tab:blue"}


def plot_curves(path: str | Path, curves: list[CorrelationCurve], fits: list[ExpFit]) -> None:
    """A figure like the paper's Fig. 3: curves, exp(-d/ξ) fits (dotted) and the 1/e line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.0, 3.6), dpi=150)
    for k, (c, f) in enumerate(zip(curves, fits, strict=True)):
        color = _STYLE.get(c.name, f"C{k + 2}")
        xi = "∞" if f.unbounded else f"{f.xi:.4f} m"
        ax.plot(c.distance, c.value, "-o", ms=2.5, color=color, label=f"{c.name}  ξ={xi}")
        if c.spread is not None:
            ax.fill_between(
                c.distance, c.value - c.spread, c.value + c.spread, color=color, alpha=0.15, lw=0
            )
        ax.plot(c.distance, np.exp(-c.distance / f.xi_fitted), ":", color=color, lw=1)
    ax.axhline(1 / math.e, ls="--", color="0.5", lw=1, label="1/e")
    ax.set_xlabel("distance d (m)")
    ax.set_ylabel("C(d) / C(0)")
    ax.set_xlim(0, curves[0].edges[-1])
    ax.set_ylim(min(-0.05, float(np.nanmin([np.nanmin(c.value) for c in curves])) - 0.05), 1.15)
    top = ax.secondary_xaxis(
        "top", functions=(lambda d: d / curves[0].workspace, lambda f: f * curves[0].workspace)
    )
    top.set_xlabel("d / workspace side")
    ax.legend(fontsize=7, frameon=False, loc="center right")
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"), ".png")
    plt.close(fig)


def format_table(curves: list[CorrelationCurve], fits: list[ExpFit]) -> str:
    """Plain-text (markdown) table of ξ per curve."""
    rows = [
        "| curve | ξ (m) | ξ / workspace | d at 1/e (m) | fit RMSE |",
        "|---|---|---|---|---|",
    ]
    for c, f in zip(curves, fits, strict=True):
        xi = f"∞ (fit {f.xi_fitted:.3g})" if f.unbounded else f"{f.xi:.4f}"
        frac = "∞" if f.unbounded else f"{f.xi / c.workspace:.3f}"
        e = "never" if not math.isfinite(f.one_over_e) else f"{f.one_over_e:.4f}"
        rows.append(f"| {c.name} | {xi} | {frac} | {e} | {f.rmse:.3f} |")
    return "\n".join(rows)


# --------------------------------------------------------------------------------------------
# the whole analysis (scripts/correlation.py)
# --------------------------------------------------------------------------------------------
def small_dataset(
    path: str | Path, transitions: int = 300, seed: int = 0, progress: bool = True
) -> str:
    """A small random-push dataset at ``path`` made with pybullet unless it is already there
    (a killed run resumes), so the analysis works on a fresh install."""
    from .datagen import generate_dataset

    path = str(path)
    if not os.path.exists(path):
        generate_dataset(
            path,
            transitions,
            seed=seed,
            resume=os.path.exists(path + ".partial"),
            progress=progress,
        )
    return path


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
    from tqdm import tqdm

    from .model import NFDModel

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
                dataset_inputs(dataset, indices),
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
