import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from nfd_taichi.models import DEFAULT_CHECKPOINT, load_model

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "plan.py"


def load_evaluate_script():
    spec = importlib.util.spec_from_file_location(
        "evaluate_script", SCRIPT.with_name("evaluate.py")
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load_script():
    spec = importlib.util.spec_from_file_location("plan_script", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def checkpoint() -> str:
    """The shipped checkpoint: a missing or broken one fails every test that uses it."""
    load_model()
    return str(DEFAULT_CHECKPOINT)


@pytest.fixture(autouse=True)
def restore_threads():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


SMALL = ["--samples", "4", "--refine", "2", "--iters", "1", "--pushes", "2", "--num-objects", "8"]


def test_end_to_end_small_run_writes_complete_json(tmp_path, checkpoint, capsys):
    out = tmp_path / "out"
    js = out / "episodes.json"
    argv = [
        *SMALL,
        "--checkpoint",
        checkpoint,
        "--obstacles",
        "--planner",
        "curve",
        "--seed",
        "4",
        "--keep-going",
        "--min-gain",
        "none",
        "--out",
        str(out),
    ]
    assert load_script().main(argv) == 0
    printed = capsys.readouterr().out
    assert printed.count("normalized cost") == 2 and "planning" in printed
    assert (out / "episode_0.png").stat().st_size > 1000
    assert (out / "episode_0.gif").stat().st_size > 1000
    data = json.loads(js.read_text())
    (ep,) = data["episodes"]
    assert ep["planner"]["planner"] == "curve" and ep["planner"]["samples"] == 4
    assert len(ep["pushes"]) == 2
    for p in ep["pushes"]:
        for key in (
            "planning_time",
            "normalized_cost",
            "success",
            "waypoints",
            "reached",
            "blocked",
            "predicted_cost",
        ):
            assert key in p
        w = np.array(p["waypoints"])
        assert w.shape in ((9, 3), (4, 3)) and np.isfinite(w).all()  # long or short push
        assert p["planning_time"] > 0
    (goal,) = ep["goals"]
    assert len(goal["center"]) == 2 and goal["half_size"] == [0.06, 0.06]
    assert len(ep["scene"]["obstacles"]) == 1
    final = np.array(ep["final_object_poses"])
    assert final.shape == (8, 3)
    # success recomputed from the stored goal box and final object centres, by hand
    centre, half = np.array(goal["center"]), np.array(goal["half_size"])
    inside = (np.abs(final[:, :2] - centre) <= half).all(axis=1)
    assert ep["pushes"][-1]["success"] == pytest.approx(inside.mean(), abs=1e-12)
    assert data["mean_final_success"] == ep["pushes"][-1]["success"]
    config = json.loads((out / "config.json").read_text())
    assert config["planner"]["samples"] == 4 and config["args"]["seed"] == 4


@pytest.mark.parametrize(
    "bad,message",
    [
        (["--goal", "0.9", "0.0"], "outside the workspace"),
        (["--checkpoint", "/nonexistent/model.pt"], "does not exist"),
        (["--samples", "0"], "--samples"),
        (["--task", "split", "--goal", "0.5", "0.1"], "at least 2"),
        (["--pile", "0.45", "0.0"], "give the gather goal zone(s)"),
        (["--pile", "0.95", "0.0", "--goal", "0.6", "0.1"], "pile centre"),
        (["--device", "nonsense"], "not a torch device"),
        (["--device", "mps"], "the planner runs on cpu or cuda"),
    ]
    + ([] if torch.cuda.is_available() else [(["--device", "cuda"], "no CUDA device")]),
)
def test_bad_input_exits_2_and_writes_nothing(tmp_path, checkpoint, capsys, bad, message):
    out = tmp_path / "out"
    argv = [*SMALL, "--checkpoint", checkpoint, "--out", str(out), *bad]
    if bad[0] == "--samples":  # argparse rejects it while parsing: SystemExit(2)
        with pytest.raises(SystemExit) as e:
            load_script().main(argv)
        assert e.value.code == 2
    else:
        assert load_script().main(argv) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_damaged_checkpoint_and_unknown_task_exit_2(tmp_path, capsys):
    broken = tmp_path / "broken.pt"
    broken.write_bytes(b"not a checkpoint")
    assert load_script().main(["--checkpoint", str(broken), "--out", str(tmp_path / "o")]) == 2
    assert "damaged" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        load_script().main(["--task", "sweep"])
    assert e.value.code == 2
    assert not (tmp_path / "o").exists()


def test_rollout_evaluation_is_resumable(tmp_path, checkpoint):
    from nfd_taichi.evaluation.store import read_records
    from nfd_taichi.models.checkpoint import weights_tag

    evaluate = load_evaluate_script()
    out = tmp_path / "rollout"
    argv = [
        "rollout",
        "--split",
        "dev",
        "--trials",
        "1",
        "--pushes",
        "1",
        "--settings",
        "gather,spread",
        "--planners",
        "rs",
        "--other-planners",
        "rs",
        "--samples",
        "4",
        "--refine",
        "1",
        "--iters",
        "0",
        "--num-objects",
        "6",
        "--checkpoint",
        checkpoint,
        "--out",
        str(out),
    ]
    assert evaluate.main(argv) == 0
    lines = (out / "trials.jsonl").read_text().splitlines()
    assert len(lines) == 2
    with open(out / "trials.jsonl", "a") as f:
        f.write('{"torn": ')  # a crash mid-write leaves a partial line
    argv[4] = "2"  # one more trial: only the new ones run
    assert evaluate.main(argv) == 0
    records = read_records(out / "trials.jsonl")
    side = {"gather": "", "spread": "+spread_side_weight=0.1"}  # spread's term is on
    assert sorted(r["key"] for r in records) == sorted(
        f"dev/{s}[num_objects=6]/rs/s4r1i0p9c32m4+short4+edge0.008{side[s]}/trial{t}"
        for s in ("gather", "spread")
        for t in (0, 1)
    )
    assert {r["seed"] for r in records} == {1000, 1001}  # the dev split's scene seeds
    config = json.loads((out / "config.json").read_text())["num_objects=6"]  # one entry a scene
    assert config["split"] == "dev" and config["planner"]["samples"] == 4
    report = json.loads((out / "report.json").read_text())
    rows = report["rows"]
    assert {(r["setting"], r["trials"]) for r in rows} == {("gather", 2), ("spread", 2)}
    assert all(len(r["mean_success_by_push"]) == 1 for r in rows)  # one push a trial
    assert all(len(r["se_success_by_push"]) == 1 for r in rows)
    assert report["provenance"]["seeds"]["splits"][0]["scene_seeds"] == [1000, 1001]
    md = (out / "report.md").read_text()
    tag = weights_tag(load_model(checkpoint))  # each record names the weights it planned with
    assert {r["model_weights"] for r in records} == {tag}
    assert (
        f"| dev | gather | num_objects=6 | {load_model(checkpoint).label} [{tag}] | rs |" in md
        and "- command: `python scripts/evaluate.py rollout" in md
    )
    with pytest.raises(SystemExit) as e:  # argparse: an unknown setting
        evaluate.main([*argv[:-2], "--out", str(out), "--settings", "nope"])
    assert e.value.code == 2
    assert evaluate.main([*argv, "--first-trial", "2"]) == 2  # trials 2..1: none
    # the summary command rebuilds the same rows into a report elsewhere
    stem = tmp_path / "summary"
    archive = tmp_path / "trials.jsonl.gz"
    argv_summary = ["summarize", str(out), "--report", str(stem), "--paired", str(out)]
    assert evaluate.main([*argv_summary, "--archive", str(archive)]) == 0
    assert json.loads(stem.with_suffix(".json").read_text())["rows"] == rows
    assert "## Success after each push" in stem.with_suffix(".md").read_text()
    assert (tmp_path / "summary_by_push.png").stat().st_size > 1000
    assert read_records(archive) == read_records(out / "trials.jsonl")  # the archive reads back
    again = tmp_path / "again"
    assert evaluate.main(["summarize", str(archive), "--report", str(again)]) == 0
    assert json.loads(again.with_suffix(".json").read_text())["rows"] == rows
    # a folder beside the archive made from it: each trial counts once
    assert evaluate.main(["summarize", str(archive), str(out), "--report", str(again)]) == 0
    assert json.loads(again.with_suffix(".json").read_text())["rows"] == rows
    # --drop: the records matching all conditions of one --drop go, the rest stay
    argv_drop = ["summarize", str(archive), "--report", str(again), "--drop", "setting=spread"]
    assert evaluate.main([*argv_drop, "trial=1"]) == 0
    kept = json.loads(again.with_suffix(".json").read_text())["rows"]
    assert sorted((r["setting"], r["trials"]) for r in kept) == [("gather", 2), ("spread", 1)]
    assert evaluate.main([*argv_drop, "--drop", "setting=gather"]) == 2  # nothing left
    paired = json.loads((tmp_path / "summary_paired.json").read_text())["rows"]
    # paired with itself: every trial finds its own twin, at the summary's mean success
    final = {r["setting"]: r["mean_success_by_push"][-1] for r in rows}
    assert sorted((r["setting"], r["trials"]) for r in paired) == [("gather", 2), ("spread", 2)]
    for r in paired:
        assert r["success_after"] == r["success_before"] == pytest.approx(final[r["setting"]])
        assert r["difference"] == 0.0
    # --stay-at: every trial also as its loop would have run staying at that predicted gain
    stays, kept = tmp_path / "stays", tmp_path / "kept.jsonl.gz"
    argv_stay = ["summarize", str(out), "--report", str(stays), "--stay-at", "1e9"]
    assert evaluate.main([*argv_stay, "--archive", str(kept)]) == 0
    stay_rows = json.loads(stays.with_suffix(".json").read_text())["rows"]
    replayed = [r for r in stay_rows if "stays at gain ≤ 1e+09" in r["budget"]]
    assert len(stay_rows) == 2 * len(rows) and len(replayed) == len(rows)
    assert all(r["stopped"]["stay"] == r["trials"] and r["gain"] is None for r in replayed)
    assert read_records(kept) == read_records(out / "trials.jsonl")  # the recorded trials only
    assert evaluate.main([*argv_stay, "--worst-figures"]) == 2  # replays know no final poses


def test_leftover_counts_classify_objects_outside_the_goal():
    from nfd_taichi.evaluation.summary import record_leftovers

    record = {
        "grid": {"size": 0.4, "n": 64, "center": [0.5, 0.0]},
        "goals": [{"center": [0.5, 0.0], "half_size": [0.06, 0.06]}],
        "final_object_poses": [
            [0.50, 0.00, 0.0],  # inside
            [0.555, 0.055, 0.0],  # by the corner: inside
            [0.57, 0.00, 0.0],  # 1 cm outside: near the goal
            [0.50, 0.19, 0.0],  # far from the goal, 1 cm from the side y = 0.2
            [0.40, -0.10, 0.0],  # 4 cm outside, 10 cm from any side
        ],
    }
    assert record_leftovers(record) == {"outside": 3, "near_goal": 1, "near_side": 1}


def test_paired_comparison_matches_trials_by_setting_planner_and_number():
    from nfd_taichi.evaluation.summary import paired_comparison

    goal = [{"center": [0.5, 0.0], "half_size": [0.06, 0.06]}]
    inside, outside = [0.5, 0.0, 0.0], [0.3, 0.0, 0.0]

    def rec(trial, success, budget, planner="opt", poses=(inside,)):
        return {
            "setting": "gather",
            "planner_name": planner,
            "budget": budget,
            "trial": trial,
            "goals": goal,
            "final_object_poses": list(poses),
            "pushes": [{"success": success}],
        }

    base = [rec(0, 0.5, "old", poses=(outside,)), rec(1, 0.75, "old"), rec(0, 0.1, "old", "rs")]
    new = [rec(0, 1.0, "new"), rec(1, 0.75, "new"), rec(2, 0.9, "new")]  # trial 2: no base
    (row,) = paired_comparison(new, base)
    assert (row["planner"], row["budget"], row["trials"]) == ("opt", "new", 2)
    assert row["success_before"] == 0.625 and row["success_after"] == 0.875
    # differences 0.5 and 0.0: sample std 0.3536, over sqrt(2) trials
    assert row["difference"] == 0.25 and row["standard_error"] == pytest.approx(0.25)
    assert (row["left_outside_before"], row["left_outside_after"]) == (1, 0)


def test_paired_comparison_pairs_each_model_with_its_own_base_trials():
    from nfd_taichi.evaluation.summary import paired_comparison

    def rec(model, success, sampler):
        return {"setting": "gather", "planner_name": "rs", "budget": sampler, "trial": 0,
                "model": model, "goals": [], "pushes": [{"success": success}]}  # fmt: skip

    base = [rec("NFD", 0.9, "mass"), rec("DVF", 0.6, "mass")]
    new = [rec("DVF", 0.5, "uniform"), rec("NFD", 1.0, "uniform")]
    rows = {row["model"]: row for row in paired_comparison(new, base)}
    assert rows["NFD"]["success_before"] == 0.9 and rows["DVF"]["success_before"] == 0.6
    assert rows["DVF"]["difference"] == pytest.approx(-0.1)
    # one base model pairs with any model's trials; several, none the record's own: refused
    (row,) = paired_comparison([rec("OC", 0.7, "uniform")], base[:1])
    assert row["difference"] == pytest.approx(-0.2)
    with pytest.raises(ValueError, match="base-where model"):
        paired_comparison([rec("OC", 0.7, "uniform")], base)


def test_success_by_distance_halves_a_row_at_its_median_pile_goal_distance():
    from nfd_taichi.evaluation.summary import by_distance, pile_goal_distance

    goal = [{"center": [0.5, 0.0], "half_size": [0.06, 0.06]}]

    def rec(trial, dx, success, goals=goal):
        return {"setting": "gather", "planner_name": "opt", "budget": "b", "trial": trial,
                "scene": {"pile_center": [0.5 + dx, 0.0], "goals": goals},
                "pushes": [{"success": success}]}  # fmt: skip

    # distances 0.1, 0.2, 0.3, 0.4 m (given out of order): nearer half 1.0 and 0.8
    rs = [rec(0, 0.3, 0.4), rec(1, 0.1, 1.0), rec(2, 0.4, 0.2), rec(3, 0.2, 0.8)]
    assert pile_goal_distance(rs[0]) == pytest.approx(0.3)
    (row,) = by_distance(rs)
    assert row["median_distance"] == pytest.approx(0.25)
    assert row["distance_range"] == pytest.approx([0.1, 0.4])
    assert row["near"]["mean"] == pytest.approx(0.9) and row["far"]["mean"] == pytest.approx(0.3)
    assert row["near"]["se"] == pytest.approx(0.1) and row["far"]["trials"] == 2
    # a split scene has two goals: no distance to halve by
    two = goal * 2
    assert by_distance([rec(0, 0.1, 1.0, two), rec(1, 0.2, 1.0, two)]) == []


def test_the_far_setting_reaches_the_scene(tmp_path, checkpoint):
    from nfd_taichi.evaluation.store import read_records
    from nfd_taichi.scene import FAR_FRACTION

    evaluate = load_evaluate_script()
    out = tmp_path / "far"
    argv = ["rollout", "--split", "dev", "--trials", "1", "--pushes", "1", "--settings", "far",
            "--planners", "rs", "--samples", "4", "--num-objects", "6", "--checkpoint", checkpoint,
            "--out", str(out)]  # fmt: skip
    assert evaluate.main(argv) == 0
    (rec,) = read_records(out / "trials.jsonl")
    assert rec["setting"] == "far" and rec["key"].startswith("dev/far[num_objects=6]/rs/")
    pile = np.array(rec["scene"]["pile_center"])
    goal = np.array(rec["scene"]["goals"][0]["center"])
    assert np.linalg.norm(pile - goal) >= FAR_FRACTION * rec["grid"]["size"]


def test_a_planner_that_predicts_no_gain_stays_and_says_so(tmp_path, checkpoint, capsys):
    out = tmp_path / "out"
    argv = [*SMALL, "--checkpoint", checkpoint, "--min-gain", "1e9", "--out", str(out)]
    assert load_script().main(argv) == 0
    printed = capsys.readouterr().out
    assert "push 0: stay (no push is predicted to lower the plan cost" in printed
    (ep,) = json.loads((out / "episodes.json").read_text())["episodes"]
    assert ep["stopped"] == {"push": 0, "why": "stay"} and ep["pushes"][0]["stay"]


def test_the_transporter_planner_runs_the_shipped_policy_without_a_checkpoint(tmp_path, capsys):
    from nfd_taichi.policies.transporter import checkpoint_tag, shipped_policy_path

    out = tmp_path / "out"
    argv = ["--planner", "transporter", "--pushes", "1", "--num-objects", "6", "--out", str(out)]
    assert load_script().main(argv) == 0
    shipped = shipped_policy_path()
    assert f"learned policy: {shipped} ({checkpoint_tag(shipped)})" in capsys.readouterr().out
    config = json.loads((out / "config.json").read_text())
    assert config["policy"] == {
        "policy": "transporter", "checkpoint": str(shipped), "tag": checkpoint_tag(shipped)
    }
    (ep,) = json.loads((out / "episodes.json").read_text())["episodes"]
    assert ep["planner"]["planner"] == "transporter" and len(ep["pushes"]) == 1
    # a named checkpoint that is not there fails loudly, with nothing written
    missing = tmp_path / "none.pt"
    bad = tmp_path / "bad"
    argv = [*argv[:-1], str(bad), "--policy-checkpoint", str(missing)]
    assert load_script().main(argv) == 2
    assert f"--policy-checkpoint {missing} does not exist" in capsys.readouterr().err
    assert not bad.exists()


def test_the_diffusion_planner_runs_the_shipped_policy_without_a_checkpoint(tmp_path, capsys):
    from nfd_taichi.policies.diffusion import SHIPPED_POLICY
    from nfd_taichi.policies.learned import file_tag

    out = tmp_path / "out"
    argv = ["--planner", "diffusion", "--pushes", "2", "--num-objects", "6", "--out", str(out)]
    assert load_script().main(argv) == 0
    assert f"learned policy: {SHIPPED_POLICY} ({file_tag(SHIPPED_POLICY)})" in capsys.readouterr().out
    (ep,) = json.loads((out / "episodes.json").read_text())["episodes"]
    assert ep["planner"]["planner"] == "diffusion" and len(ep["pushes"]) == 2
    # the search's push shapes: the long group's waypoints or the short group's
    from nfd_taichi.models import load_model
    from nfd_taichi.planning import config_for_model

    cfg = config_for_model(load_model(), planner="diffusion")
    counts = (cfg.num_points, cfg.short_points)
    assert all(len(p["waypoints"]) in counts and p["feasible"] for p in ep["pushes"])


def test_a_given_pile_is_posed_where_asked(tmp_path, checkpoint):
    out = tmp_path / "out"
    argv = [*SMALL, "--pushes", "1", "--checkpoint", checkpoint, "--out", str(out),
            "--pile", "0.42", "-0.05", "--goal", "0.6", "0.1"]  # fmt: skip
    assert load_script().main(argv) == 0
    (ep,) = json.loads((out / "episodes.json").read_text())["episodes"]
    assert ep["scene"]["pile_center"] == pytest.approx([0.42, -0.05])
    assert ep["scene"]["obstacles"] == [] and len(ep["pushes"]) == 1


def test_planning_ahead_prints_the_loop_time_a_push(tmp_path, checkpoint, capsys):
    out = tmp_path / "out"
    argv = [*SMALL, "--checkpoint", checkpoint, "--ahead-iters", "1", "--min-gain", "none",
            "--keep-going", "--out", str(out)]  # fmt: skip
    assert load_script().main(argv) == 0
    printed = capsys.readouterr().out
    assert "(ahead " in printed and "loop time a push" in printed and "planned ahead" in printed
    (ep,) = json.loads((out / "episodes.json").read_text())["episodes"]
    assert ep["planner"]["ahead_iters"] == 1 and ep["pushes"][1]["ahead_time"] > 0
