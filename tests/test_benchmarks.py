"""The planner benchmark's quick run: every figure present and consistent."""

import pytest

from nfd_taichi.benchmarks import planner


def test_planner_benchmark_quick_run():
    result = planner.run(quick=True)
    assert result["scenes"] == 2 and result["matmul_peak_gflops"] > 0
    ref, new = result["implementations"]["reference"], result["implementations"]["default"]
    assert ref["mflop_per_prediction"]["whole_field"] == pytest.approx(33.3, rel=0.01)
    assert "window" not in ref["mflop_per_prediction"]  # whole-field rollouts
    for entry in (ref, new):
        row = entry["reduced/opt"]
        assert 0 < row["median_s"] <= row["p90_s"] + 1e-12
        assert 0 < row["fraction_of_peak"] < 1
    # predictions a push of the reference: each group scores its draws, evaluates its
    # refined pushes at every Adam step and once more, and backpropagates through them once
    # a step (the input gradient costs about one forward); the drift rollout adds 16
    long = 8 * 16 + 2 * 2 * 16 + 2 * 1 * 16
    short = 4 * 5 + 1 * 2 * 5 + 1 * 1 * 5
    expected = (long + short + 16) * ref["mflop_per_prediction"]["whole_field"] / 1e3
    assert ref["reduced/opt"]["gflop_per_push"] == pytest.approx(expected, rel=0.05)
    assert result["speedup"]["reduced/opt"] == pytest.approx(
        ref["reduced/opt"]["median_s"] / new["reduced/opt"]["median_s"]
    )
    assert "| reference |" in planner.report_body(result)
