"""Locality analysis: pair accumulation (Taichi == FFT == double loop), binning, ξ fit, models."""

import json
import math

import numpy as np
import pytest
import torch

from nfd_taichi import Grid
from nfd_taichi.analysis.curves import (
    CorrelationCurve,
    PairAccumulator,
    binned_curve,
    dataset_correlation,
    distance_bin_edges,
    jacobian_displacement_maps,
    model_correlation,
    uniform_inputs,
)
from nfd_taichi.analysis.fit import fit_correlation_length
from nfd_taichi.analysis.pairs import (
    cross_correlation_fft,
    cross_correlation_sparse,
    displacement_distances,
    displacement_pair_counts,
)
from nfd_taichi.analysis.report import curve_records, plot_curves
from nfd_taichi.atomic_io import atomic_write_json
from nfd_taichi.models import MLPDynamics


def brute_force_xcorr(a: np.ndarray, s: np.ndarray) -> np.ndarray:
    """out[δ] = Σ_n Σ_p Σ_q [q - p = δ] a[n, p] s[n, q], by four nested loops."""
    n, h, w = a.shape
    out = np.zeros((2 * h - 1, 2 * w - 1))
    for t in range(n):
        for pi in range(h):
            for pj in range(w):
                for qi in range(h):
                    for qj in range(w):
                        out[qi - pi + h - 1, qj - pj + w - 1] += a[t, pi, pj] * s[t, qi, qj]
    return out


def sparse_random(rng, shape, density):
    return rng.normal(size=shape) * (rng.random(shape) < density)


@pytest.mark.parametrize("shape", [(3, 7, 6), (4, 5, 5), (1, 1, 4)])
def test_taichi_equals_fft_equals_double_loop(shape):
    rng = np.random.default_rng(sum(shape))
    a = sparse_random(rng, shape, 0.3)
    s = sparse_random(rng, shape, 0.6)
    ref = brute_force_xcorr(a, s)
    np.testing.assert_allclose(cross_correlation_fft(a, s), ref, atol=1e-12)
    np.testing.assert_allclose(cross_correlation_sparse(a, s), ref, atol=1e-12)


def test_sparse_kernel_handles_empty_transitions_and_is_deterministic():
    rng = np.random.default_rng(1)
    a = sparse_random(rng, (200, 16, 16), 0.05)
    s = sparse_random(rng, (200, 16, 16), 0.1)
    a[::3] = 0.0  # transitions with no pusher change
    s[1::4] = 0.0
    first = cross_correlation_sparse(a, s)
    np.testing.assert_allclose(first, cross_correlation_fft(a, s), atol=1e-10)
    assert np.array_equal(first, cross_correlation_sparse(a, s))  # bit-identical rerun
    assert not cross_correlation_sparse(np.zeros((2, 4, 4)), s[:2, :4, :4]).any()


def test_xcorr_rejects_bad_input():
    with pytest.raises(ValueError, match="one shape"):
        cross_correlation_sparse(np.zeros((2, 4, 4)), np.zeros((2, 4, 5)))
    with pytest.raises(ValueError, match="finite"):
        cross_correlation_fft(np.full((1, 3, 3), np.nan), np.zeros((1, 3, 3)))


def test_pair_counts_and_distances_match_enumeration():
    h, w = 4, 3
    counts = np.zeros((2 * h - 1, 2 * w - 1))
    for pi in range(h):
        for pj in range(w):
            for qi in range(h):
                for qj in range(w):
                    counts[qi - pi + h - 1, qj - pj + w - 1] += 1
    np.testing.assert_array_equal(displacement_pair_counts((h, w)), counts)
    d = displacement_distances((h, w), 0.5)
    assert d[h - 1, w - 1] == 0.0 and d[0, 0] == pytest.approx(0.5 * math.hypot(3, 2))


def test_binned_curve_is_the_mean_over_pairs_in_each_bin():
    grid = Grid(size=0.06, n=6)  # 1 cm pixels
    rng = np.random.default_rng(2)
    sums = rng.random((11, 11))
    counts = displacement_pair_counts((6, 6))
    edges = np.array([0.0, 0.005, 0.015, 0.03])
    curve = binned_curve(sums, counts, grid, edges)
    d = displacement_distances((6, 6), grid.resolution)
    expect = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        m = (d >= lo) & (d < hi)
        expect.append(sums[m].sum() / counts[m].sum())
    np.testing.assert_allclose(curve.value, np.array(expect) / expect[0])
    assert curve.distance[0] == 0.0 and 0.01 <= curve.distance[1] < 0.015
    with pytest.raises(ValueError, match="first distance bin"):
        binned_curve(np.zeros((11, 11)), counts, grid, edges)


def exp_response_transitions(grid: Grid, xi0: float, n: int, seed: int):
    """One pusher-change pixel per transition, uniformly placed; the field responds with
    ±exp(-|q - p|/ξ0) (truncated at the border) — a stationary field of known C(d)."""
    h = grid.n
    rng = np.random.default_rng(seed)
    kernel = np.exp(-displacement_distances(grid.shape, grid.resolution) / xi0)
    a = np.zeros((n, h, h))
    s = np.zeros((n, h, h))
    for t in range(n):
        i, j = rng.integers(0, h, 2)
        a[t, i, j] = rng.choice([-1.0, 1.0]) * rng.uniform(0.2, 1.0)
        s[t] = (
            rng.choice([-1.0, 1.0]) * kernel[h - 1 - i : 2 * h - 1 - i, h - 1 - j : 2 * h - 1 - j]
        )
    return a, s


@pytest.mark.parametrize("xi0", [0.012, 0.025])
def test_fit_recovers_the_correlation_length_of_a_synthetic_field(xi0):
    grid = Grid(size=0.2, n=32)
    a, s = exp_response_transitions(grid, xi0, 300, seed=3)
    edges = distance_bin_edges(grid, 16)
    curve = dataset_correlation([(a[:150], s[:150]), (a[150:], s[150:])], grid, edges, "taichi")
    fft_curve = dataset_correlation([(a, s)], grid, edges, "fft")
    np.testing.assert_allclose(curve.value, fft_curve.value, rtol=1e-10)
    np.testing.assert_allclose(curve.value, np.exp(-curve.distance / xi0), atol=0.03)
    fit = fit_correlation_length(curve.distance, curve.value)
    assert fit.xi == pytest.approx(xi0, rel=0.05)
    assert not fit.unbounded and fit.rmse < 0.02
    assert fit.one_over_e == pytest.approx(xi0, rel=0.1)


def test_accumulator_skips_transitions_without_change():
    grid = Grid(size=0.2, n=32)
    a, s = exp_response_transitions(grid, 0.02, 20, seed=4)
    s[:5] = 0.0
    acc = PairAccumulator(grid.shape)
    acc.add(a, s)
    assert (acc.used, acc.skipped) == (15, 5)
    empty = PairAccumulator(grid.shape)
    empty.add(np.zeros((3, 32, 32)), s[5:8])
    with pytest.raises(ValueError, match="no transition"):
        empty.curve(grid, distance_bin_edges(grid, 8))
    with pytest.raises(ValueError, match="method"):
        PairAccumulator(grid.shape, method="direct")


def test_fit_of_a_flat_curve_is_unbounded_and_bad_input_raises():
    d = np.linspace(0, 0.2, 20)
    fit = fit_correlation_length(d, np.ones_like(d))
    assert fit.unbounded and fit.xi == math.inf and fit.one_over_e == math.inf
    with pytest.raises(ValueError, match="two finite"):
        fit_correlation_length(np.array([0.0, 0.1]), np.array([1.0, np.nan]))
    with pytest.raises(ValueError, match="bins"):
        distance_bin_edges(Grid(), 1)


class FixedConv(torch.nn.Module):
    """ŝ = conv(r_t1) with a fixed 3×3 kernel: |∂ŝ_i/∂r_j| = |k[j - i]| exactly."""

    def __init__(self, kernel: torch.Tensor) -> None:
        super().__init__()
        self.kernel = kernel

    def forward(self, s, r_t, r_t1):
        return (
            torch.nn.functional.conv2d(r_t1[:, None], self.kernel[None, None], padding=1)[:, 0] + s
        )


def test_sampled_jacobian_rows_equal_the_known_kernel():
    k = torch.tensor([[0.0, 2.0, 0.0], [-1.0, 5.0, 3.0], [0.0, 0.5, 0.0]])
    sums, counts = jacobian_displacement_maps(FixedConv(k), uniform_inputs((9, 9)), 200, seed=0)
    ratio = np.divide(sums, counts, out=np.zeros_like(sums), where=counts > 0)
    expect = np.zeros((17, 17))
    expect[7:10, 7:10] = np.abs(k.numpy())  # conv2d is a correlation: ∂ŝ_i/∂r_{i+δ} = k[δ]
    np.testing.assert_allclose(ratio, expect, atol=1e-6)
    assert counts.sum() == 200 * 81
    # the model ignores r_t: its Jacobian w.r.t. r_t is zero
    sums_t, _ = jacobian_displacement_maps(FixedConv(k), uniform_inputs((9, 9)), 8, 0, wrt="r_t")
    assert not sums_t.any()
    with pytest.raises(ValueError, match="wrt"):
        jacobian_displacement_maps(FixedConv(k), uniform_inputs((9, 9)), 8, 0, wrt="s")


def test_untrained_mlp_is_flat_and_untrained_fcn_decays():
    from nfd_taichi.models.nfd import ModelConfig, NFDModel

    grid = Grid(size=0.2, n=32)
    edges = distance_bin_edges(grid, 16)

    def fcn(seed):  # the classic U-Net, every level at its full resolution
        torch.manual_seed(seed)
        return NFDModel(grid=grid, config=ModelConfig((6, 12, 24), stem=1, skip="concat"))

    def mlp(seed):
        torch.manual_seed(seed)
        return MLPDynamics(grid.shape, hidden=128)

    inputs = uniform_inputs(grid.shape)
    c_fcn = model_correlation(fcn, inputs, grid, edges, seeds=[0, 1], samples=64, name="FCN")
    c_mlp = model_correlation(mlp, inputs, grid, edges, seeds=[0, 1], samples=512, name="MLP")
    fit_fcn = fit_correlation_length(c_fcn.distance, c_fcn.value)
    fit_mlp = fit_correlation_length(c_mlp.distance, c_mlp.value)
    far = c_fcn.distance > 0.05  # 8 pixels
    assert np.all(c_fcn.value[far] < 0.05), c_fcn.value
    assert np.all(np.diff(c_fcn.value[1:8]) < 0)  # monotone decay near the source
    assert 0.003 < fit_fcn.xi < 0.05
    assert np.all(np.abs(c_mlp.value[1:] - 1.0) < 0.15), c_mlp.value
    assert fit_mlp.unbounded
    # same seeds -> same curve
    again = model_correlation(mlp, inputs, grid, edges, seeds=[0, 1], samples=512, name="MLP")
    np.testing.assert_array_equal(again.value, c_mlp.value)


def test_outputs_are_written(tmp_path):
    grid = Grid(size=0.2, n=32)
    a, s = exp_response_transitions(grid, 0.02, 30, seed=5)
    curve = dataset_correlation([(a, s)], grid, distance_bin_edges(grid, 16))
    assert isinstance(curve, CorrelationCurve)
    fit = fit_correlation_length(curve.distance, curve.value)
    atomic_write_json(tmp_path / "c.json", {"curves": curve_records([curve], [fit])})
    doc = json.loads((tmp_path / "c.json").read_text())
    assert doc["curves"][0]["fit"]["xi_m"] == pytest.approx(fit.xi)
    assert len(doc["curves"][0]["value"]) == 16
    plot_curves(tmp_path / "c.png", [curve], [fit])
    assert (tmp_path / "c.png").read_bytes()[:4] == b"\x89PNG"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.json", "c.png"]


def test_script_on_one_real_pybullet_episode(tmp_path):
    """End to end: a real (one-episode) dataset, all four curves, the table, PNG and JSON."""
    import importlib.util
    from pathlib import Path

    from nfd_taichi.data.generate import generate_dataset
    from nfd_taichi.models.nfd import NFDModel

    data = tmp_path / "one_episode.h5"
    generate_dataset(str(data), 10, seed=0, progress=False)  # stops after the first episode
    ckpt = tmp_path / "model.pt"
    torch.manual_seed(0)
    NFDModel().save(ckpt)
    path = Path(__file__).resolve().parents[1] / "scripts" / "correlation.py"
    spec = importlib.util.spec_from_file_location("correlation_script", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    out = tmp_path / "out"
    argv = ["--data", str(data), "--out", str(out), "--bins", "24", "--seeds", "1"]
    argv += ["--model-samples", "16", "--checkpoint", str(ckpt), "--no-progress"]
    assert script.main(argv) == 0
    doc = json.loads((out / "correlation.json").read_text())
    names = [c["name"] for c in doc["curves"]]
    assert names == ["dataset", "FCN (untrained)", "MLP (untrained)", "NFD (trained)"]
    c = doc["curves"][0]
    assert c["info"]["transitions_used"] > 0 and c["value"][0] == 1.0
    far = np.array(c["distance_m"]) > 0.1
    assert np.all(np.array(c["value"])[far] < 0.1), c["value"]  # pushes act locally
    assert 0.005 < c["fit"]["xi_m"] < 0.1
    assert (out / "correlation.png").stat().st_size > 10_000


def test_dataset_inputs_of_a_stride_two_model_end_two_recorded_steps_on(tmp_path):
    from nfd_taichi.analysis.curves import dataset_inputs
    from nfd_taichi.data.dataset import TransitionDataset
    from nfd_taichi.data.generate import generate_dataset
    from nfd_taichi.fields.rasterize import render_pusher

    path = tmp_path / "one_episode.h5"
    generate_dataset(str(path), 10, seed=0, progress=False)
    ds = TransitionDataset(path)
    rows = np.arange(len(ds))
    s, r_t, r_t1 = dataset_inputs(ds, rows, stride=2)(64, torch.Generator().manual_seed(0))
    # every drawn input is some row's field and pose with the pose two steps on, same push
    last = {
        (int(e), int(p), int(t)): i
        for i, (e, p, t) in enumerate(zip(ds.episode, ds.push, ds.step, strict=True))
    }
    ends = [
        last.get((int(e), int(p), int(t) + 1))
        for e, p, t in zip(ds.episode, ds.push, ds.step, strict=True)
    ]
    pairs = [(i, j) for i, j in enumerate(ends) if j is not None]
    assert pairs
    pose = torch.from_numpy(np.stack([[ds.x_t[i], ds.x_t1[j]] for i, j in pairs])).float()
    want = render_pusher(pose, ds.grid, ds.pusher["length"], ds.pusher["thickness"])
    for k in range(len(s)):
        match = [
            n for n, (i, _) in enumerate(pairs) if torch.equal(torch.from_numpy(ds.s_t[i]), s[k])
        ]
        assert any(
            torch.allclose(want[n, 1], r_t1[k]) and torch.allclose(want[n, 0], r_t[k])
            for n in match
        )
    with pytest.raises(ValueError, match="100 steps"):
        dataset_inputs(ds, rows, stride=100)
