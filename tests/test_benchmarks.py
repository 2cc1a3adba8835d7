"""The planner benchmark's quick run: every figure present and consistent."""

import pytest

from nfd_taichi.benchmarks import planner


def test_planner_benchmark_quick_run():
    result = planner.run(quick=True, baseline_rev="HEAD")
    assert result["scenes"] == 2 and result["matmul_peak_gflops"] > 0
    ref, new = result["rows"]
    assert (ref["implementation"], new["implementation"]) == ("reference", "default")
    assert ref["mflop_per_prediction"]["whole_field"] == pytest.approx(33.3, rel=0.01)
    assert "window" not in ref["mflop_per_prediction"]  # whole-field rollouts
    assert new["mflop_per_prediction"]["window"] < new["mflop_per_prediction"]["whole_field"]
    for row in (ref, new):
        assert 0 < row["median_s"] <= row["p90_s"] + 1e-12
        # a ratio of two timings: above 1 where other work slowed the peak's measurement
        assert 0 < row["fraction_of_peak"] < float("inf")
    # predictions a push of the reference: each group scores its draws, evaluates its
    # refined pushes at every Adam step and once more, and backpropagates through them once
    # a step (the input gradient costs about one forward); the drift rollout adds 16
    long = 8 * 16 + 2 * 2 * 16 + 2 * 1 * 16
    short = 4 * 5 + 1 * 2 * 5 + 1 * 1 * 5
    expected = (long + short + 16) * ref["mflop_per_prediction"]["whole_field"] / 1e3
    assert ref["gflop_per_push"] == pytest.approx(expected, rel=0.05)
    assert new["speedup_vs_reference"] == pytest.approx(ref["median_s"] / new["median_s"])
    assert ref["speedup_vs_reference"] == pytest.approx(1.0)
    assert "| reference |" in planner.report_body(result)
    # the network alone: part of the push's work, every call of the push replayed
    floor = result["network_floor"]["opt"]
    for run in floor["runs"]:
        assert run["calls"] > 0 and 0 < run["gflop"] <= new["gflop_per_push"] * (1 + 1e-9)
    assert floor["median_s"] > 0 and "network alone" in planner.report_body(result)
    # the closed loop: recorded pushes replayed in fresh processes by this code and by a
    # git revision (HEAD: the same code on a clean checkout) plan the same pushes
    loop = result["loop"]
    assert loop["cost_gap_current"] == 0.0  # deterministic: the same plan again
    assert loop["cost_gap_baseline"] < 1e-3
    for times in [loop["loop"], *loop["current"], *loop["baseline_runs"]]:
        assert times["first_s"] > 0
        assert 0 < times["opt"]["median_s"] <= times["opt"]["p90_s"] + 1e-12
    assert set(loop["speedup"]) == {"opt", "curve"} and loop["gflop_per_push"] > 0
    for times in loop["loop_time"].values():  # with a robot: at least the execution's time
        assert times["sequential"] > 1.0 and times["ahead"] > 1.0
    rows = {(r["code"], r["planner"]): r for r in loop["rows"]}
    assert rows[("current", "opt")]["speedup"] == loop["speedup"]["opt"]
    body = planner.report_body(result)
    assert "### closed loop" in body and "`HEAD`" in body


def test_benchmark_refuses_an_unknown_revision(tmp_path):
    from nfd_taichi.cli.benchmark import main

    assert main(["--only", "planner", "--baseline-rev", "no-such-rev", "--quick"]) == 2
    assert main(["--only", "kernels", "--baseline-rev", "HEAD", "--quick"]) == 2


def test_compute_benchmark_quick_run_covers_every_model():
    from nfd_taichi.benchmarks import models

    result = models.run(quick=True)
    names = {r["model"] for r in result["rows"]}
    assert names == {"NFD (shipped)", "NFD 6/12/24 (classic)", "DVF", "DVF-improved", "DPI",
                     "OC (analytic)"}  # fmt: skip
    by = {(r["model"], r["planner"]): r for r in result["rows"]}
    assert by[("NFD (shipped)", "rs")]["time_vs_shipped_nfd"] == 1.0
    dpi = by[("DPI", "rs")]["gflop_per_prediction"]
    assert dpi["200_objects"] > 3 * dpi["50_objects"] > 0  # relations grow with the pile
    nfd = by[("NFD (shipped)", "rs")]["gflop_per_prediction"]
    assert nfd["50_objects"] == nfd["200_objects"] > nfd["window"] > 0
    dvf = by[("DVF", "opt")]
    assert dvf["params"] > by[("NFD (shipped)", "opt")]["params"]
    assert all(r["median_s"] > 0 for r in result["rows"])
    assert "OC (analytic)" in models.report_body(result)
    assert [a["model"].split()[0] for a in result["allocator"]] == ["DPI", "DVF"]
    assert all(a["returned_s"] > 0 and a["kept_s"] > 0 for a in result["allocator"])
    assert "freed memory kept" in models.report_body(result)
    dpi_alloc = result["allocator"][0]  # the particle model's steps, checkpointed or not
    assert dpi_alloc["graph_kept_s"] > 0 and "graph_kept_s" not in result["allocator"][1]
    assert all(v > 0 for v in dpi_alloc["peak_gb"].values())
    assert "every step's graph kept" in models.report_body(result)
    layout = result["layout"]
    assert layout["default_s"] > 0 and layout["channels_last_s"] > 0
    assert "channels-last" in models.report_body(result)


def test_the_compute_table_times_a_trained_baseline_in_place_of_the_built_one(tmp_path):
    from nfd_taichi.benchmarks import models
    from nfd_taichi.cli.benchmark import main
    from nfd_taichi.models import DPIConfig, DPIModel, DVFModel, load_model

    grid = load_model().grid
    DPIModel(grid, DPIConfig(hidden=8, steps=2, radius=0.045)).save(tmp_path / "dpi.pt")
    DVFModel(grid, "field", 4, 16).save(tmp_path / "dvfi.pt")
    built = models.models([str(tmp_path / "dpi.pt"), str(tmp_path / "dvfi.pt")])
    assert built["DPI"].config == DPIConfig(hidden=8, steps=2, radius=0.045)
    assert built["DVF-improved"].num_parameters() < built["DVF"].num_parameters()
    with pytest.raises(ValueError, match="not a baseline"):
        models.models(["nfd_taichi/checkpoints/nfd_8_16_gated.pt"])
    # bad input: exit 2 before anything is timed
    assert main(["--only", "models", "--baseline", "nfd_taichi/checkpoints/nfd_8_16_gated.pt"]) == 2
    assert main(["--only", "kernels", "--baseline", str(tmp_path / "dpi.pt")]) == 2


def test_a_policy_whose_expert_data_is_missing_fails_before_anything_is_timed(tmp_path, capsys):
    import torch

    from nfd_taichi.cli.benchmark import main

    ckpt = torch.load("nfd_taichi/checkpoints/transporter_1k.pt", weights_only=True)
    ckpt["training"]["data"]["path"] = str(tmp_path / "gone.h5")
    torch.save(ckpt, tmp_path / "policy.pt")
    assert main(["--only", "models", "--policy-checkpoint", str(tmp_path / "policy.pt")]) == 2
    out = capsys.readouterr()
    assert "gone.h5" in out.err and "== models ==" not in out.out


def test_soak_benchmark_quick_run_reports_a_slope_a_phase(tmp_path):
    import json
    import math

    from nfd_taichi.benchmarks import soak
    from nfd_taichi.cli.benchmark import main

    assert main(["--only", "soak", "--quick", "--out", str(tmp_path / "soak")]) == 0
    result = json.loads((tmp_path / "soak.json").read_text())["results"]["soak"]
    for phase, unit in (("evaluation", "trial"), ("datagen", "episode")):
        r = result[phase]
        n = soak.SIZES[phase][1]
        assert r[unit + "s"] == n == len(r["rss_mb"]) == len(r["seconds"])
        assert 1 <= r["warmup"] <= n - 2
        assert math.isfinite(r[f"slope_mb_per_{unit}"])  # a number, whatever its size
        assert isinstance(r["pass"], bool) and len(r["rss_deciles_mb"]) == 11
        assert r["rss_end_mb"] == pytest.approx(r["rss_mb"][-1], abs=0.06) and r["rss_peak_mb"] > 0
    assert result["datagen"]["transitions"] > 0
    md = (tmp_path / "soak.md").read_text()
    assert "## soak" in md and "| evaluation |" in md and "| datagen |" in md
    assert "A quick run" in md and result["quick"] is True
    # the fit itself: an exact line, and fewer than two samples
    assert soak.slope([3.0, 3.5, 4.0, 4.5]) == pytest.approx(0.5)
    assert math.isnan(soak.slope([1.0]))
