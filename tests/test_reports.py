"""Generated reports and seed splits."""

import json

import numpy as np
import pytest
import torch

from nfd_taichi.evaluation import seeds
from nfd_taichi.grid import Grid
from nfd_taichi.reports import markdown_table, provenance, write_report


def test_report_has_its_header_and_json(tmp_path):
    prov = provenance("python scripts/x.py --a 1", seeds.describe("test", 0, 20))
    md, js = write_report(tmp_path / "r", "A title", "body text\n", {"rows": [1, 2]}, prov)
    text = md.read_text()
    assert text.startswith("# A title\n")
    assert "- command: `python scripts/x.py --a 1`" in text
    assert "- commit: `" in text and "UTC" in text
    assert f"{prov['machine']['cpus']} CPUs" in text and "torch threads" in text
    assert "test split, trials 0-19 (scene seeds 2000-2019" in text
    assert text.endswith("body text\n")
    doc = json.loads(js.read_text())
    assert doc["rows"] == [1, 2] and doc["provenance"]["command"] == prov["command"]
    assert doc["provenance"]["seeds"]["scene_seeds"] == [2000, 2019]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json", "r.md"]  # no temp files


def test_markdown_table():
    assert markdown_table(["a", "b"], [[1, "x"]]) == "| a | b |\n|---|---|\n| 1 | x |\n"


def test_seed_splits_never_overlap():
    dev = {seeds.scene_seed("dev", k) for k in range(seeds.SPLIT_SIZE)}
    test = {seeds.scene_seed("test", k) for k in range(seeds.SPLIT_SIZE)}
    assert len(dev) == len(test) == seeds.SPLIT_SIZE and not dev & test
    assert seeds.scene_seed("dev", 0) == 1000 and seeds.scene_seed("test", 0) == 2000
    with pytest.raises(ValueError, match="outside"):
        seeds.scene_seed("test", seeds.SPLIT_SIZE)
    with pytest.raises(ValueError, match="unknown seed split"):
        seeds.scene_seed("train", 0)


def test_standard_error_of_a_hand_worked_example():
    from nfd_taichi.evaluation.summary import mean_and_se

    # successes 1, 0, 1, 1: mean 0.75, sample variance (3 · 0.0625 + 0.5625) / 3 = 0.25, so
    # sample std 0.5 and standard error 0.5 / sqrt(4)
    mean, se = mean_and_se([1.0, 0.0, 1.0, 1.0])
    assert mean == 0.75 and se == pytest.approx(0.25, abs=1e-12)
    assert mean_and_se([0.5])[1] != mean_and_se([0.5])[1]  # one trial: NaN, no spread


def test_scene_options_reach_the_env_and_the_model_render():
    from nfd_taichi.evaluation.rollout import RolloutConfig, scene_label, scene_model_and_env
    from nfd_taichi.models import load_model

    model = load_model()
    scene = {"objects": "octahedra", "num_objects": 7, "pusher_length": 0.075}
    m, env = scene_model_and_env(model, scene)
    try:
        assert (env.config.objects, env.config.num_objects) == ("octahedra", 7)
        assert env.config.pusher_length == m.pusher_length == 0.075
        assert model.pusher_length == 0.05  # the shared model is left as it was
        assert (
            m.render(torch.tensor([[0.5, 0.0, 0.0]])).sum()
            > model.render(torch.tensor([[0.5, 0.0, 0.0]])).sum()
        )  # the longer blade covers more pixels
        obs, info = env.reset(seed=3)
        assert info["object_poses"].shape == (7, 3)
    finally:
        env.close()
    assert scene_label(scene) == "num_objects=7,objects=octahedra,pusher_length=0.075"
    assert scene_label({"num_objects": 50}) == ""  # the training scene has no label
    assert scene_label({"objects": "beans", "size_range": [0.006, 0.01]}) == (
        "objects=beans,size_range=0.006-0.01"
    )
    from nfd_taichi.evaluation.rollout_config import PRESETS

    labels = set()
    for scenes in PRESETS.values():  # every preset scene is a valid config of its own label
        for sc in scenes.values():
            RolloutConfig(scene=sc)
            labels.add(scene_label(sc))
    assert len(labels) == sum(len(v) for v in PRESETS.values()) - 1  # "" twice: training
    with pytest.raises(ValueError, match="unknown scene options"):
        RolloutConfig(scene={"gravity": 1.0})
    with pytest.raises(ValueError, match="objects"):
        RolloutConfig(scene={"objects": "spheres"})


def test_a_drop_friction_joins_each_preset_scene_whose_friction_differs():
    from nfd_taichi.evaluation.rollout_config import PRESETS, RolloutConfig, rollout_scenes

    scenes = rollout_scenes({"drop_friction": 0.5}, "physics")
    assert len(scenes) == len(PRESETS["physics"])
    for sc, plain in zip(scenes, PRESETS["physics"].values(), strict=True):
        slippery = plain.get("friction", 0.5) != 0.5
        assert sc == ({**plain, "drop_friction": 0.5} if slippery else plain)
        RolloutConfig(scene=sc)
    for plain in PRESETS["physics"].values():  # a slippery table's blade at the rule's speed
        if plain.get("friction", 0.5) < 0.5:
            assert plain["push_speed"] == pytest.approx(0.1 * plain["friction"] / 0.5)
    assert rollout_scenes({"friction": 0.2, "drop_friction": 0.2}) == [{"friction": 0.2}]
    assert rollout_scenes({"drop_friction": 0.5}) == [{}]  # the training scene, unlabelled
    with pytest.raises(ValueError, match="sets the scene; drop \\['friction'\\]"):
        rollout_scenes({"friction": 0.2}, "physics")
    from nfd_taichi.evaluation.rollout import scene_model_and_env
    from nfd_taichi.models import load_model

    scene = {"friction": 0.1, "drop_friction": 0.5, "push_speed": 0.03}
    _, env = scene_model_and_env(load_model(), scene)
    try:
        assert (env.config.friction, env.config.drop_friction, env.config.push_speed) == (0.1, 0.5, 0.03)
    finally:
        env.close()


def test_success_counts_centres_for_every_object_kind():
    from nfd_taichi import Grid, metrics

    goal = [{"center": (0.5, 0.0), "half_size": (0.06, 0.06)}]
    # a disk of radius 4 cm centred 5 cm from the goal's centre pokes 3 cm out: it counts
    assert metrics.success("gather", [[0.55, 0.0]], goal, Grid()) == 1.0
    # one just outside does not, however much of it overlaps the zone
    assert metrics.success("gather", [[0.5605, 0.0]], goal, Grid()) == 0.0


def test_split_gaps_pair_dev_and_test_rows_with_the_se_of_a_difference():
    from nfd_taichi.evaluation.summary import split_gaps

    def row(split, success, se, cost=0.01, cost_se=0.001, trials=20, setting="gather"):
        return {"split": split, "setting": setting, "scene": "", "model": "m", "planner": "opt",
                "budget": "b", "trials": trials, "mean_success": success, "se_success": se,
                "mean_normalized_cost": cost, "se_normalized_cost": cost_se}  # fmt: skip

    rows = [row("dev", 0.98, 0.003, trials=10), row("test", 0.95, 0.004),
            row("test", 0.9, 0.01, setting="split")]  # fmt: skip
    (g,) = split_gaps(rows)  # split has no dev row: no gap
    assert g["setting"] == "gather" and g["trials"] == [10, 20]
    assert g["success"]["gap"] == pytest.approx(0.03)
    assert g["success"]["se"] == pytest.approx(0.005)  # √(0.003² + 0.004²), a 3-4-5 triangle
    assert g["normalized_cost"]["gap"] == pytest.approx(0.0)


def _trial_record(trial: int, success: float, cost: float) -> dict:
    push = {"success": success, "normalized_cost": cost, "planning_time": 1.0, "blocked": False,
            "waypoints": [[0.45, 0.0, 0.0], [0.5, 0.0, 0.0]]}  # fmt: skip
    goal = {"center": [0.55, 0.0], "half_size": [0.05, 0.05]}
    return {"split": "test", "setting": "gather", "planner_name": "opt", "budget": "b",
            "model": "m", "trial": trial, "seed": 2000 + trial, "key": f"k{trial}",
            "task": "gather", "planner": {"planner": "opt"}, "scene": {"obstacles": []},
            "grid": Grid().to_dict(), "goals": [goal], "pushes": [push],
            "initial": {"object_poses": [[0.4, 0.0, 0.0], [0.42, 0.01, 0.0]]},
            "final_object_poses": [[0.55, 0.0, 0.0], [0.45, 0.12, 0.0]]}  # fmt: skip


def test_a_row_gives_the_objects_on_the_workspace_at_reset_and_those_leaving_it(tmp_path):
    from nfd_taichi.evaluation.report import write_rollout_report
    from nfd_taichi.evaluation.summary import summarize

    records = [_trial_record(k, 0.5, 0.01) for k in range(3)]
    # trial 1: one object of two dropped 1 cm beyond the side x = 0.7, where no field shows it
    records[1]["initial"]["object_poses"][1] = [0.71, 0.05, 0.0]
    (row,) = summarize(records)
    assert row["mean_on_workspace_at_start"] == pytest.approx(5 / 6)
    assert row["se_on_workspace_at_start"] == pytest.approx(np.std([1, 0.5, 1], ddof=1) / np.sqrt(3))
    write_rollout_report(tmp_path / "r", records, "cmd")
    assert "0.833 ± 0.167" in (tmp_path / "r.md").read_text()
    # trial 0: a cube pushed from the workspace to 1 cm beyond the side y = -0.2
    records[0]["final_object_poses"][1] = [0.5, -0.21, 0.0]
    (row,) = summarize(records)
    assert row["left_workspace"] == 1  # trial 1's cube was off at reset: it did not leave
    del records[2]["initial"]  # a record without its reset poses: the row does not guess
    (row,) = summarize(records)
    assert row["mean_on_workspace_at_start"] is None and row["left_workspace"] is None


def test_worst_trial_is_the_lowest_success_with_its_episode_figure(tmp_path):
    from nfd_taichi.evaluation.report import write_rollout_report
    from nfd_taichi.evaluation.summary import worst_trials

    records = [_trial_record(0, 0.9, 0.01), _trial_record(1, 0.5, 0.02),
               _trial_record(2, 0.5, 0.04), _trial_record(3, 1.0, 0.0)]  # fmt: skip
    ((worst, left),) = worst_trials(records)
    assert worst["trial"] == 2  # the lowest success; of the tied, the higher cost
    # the object at (0.45, 0.12) lies far from the goal and the sides
    assert left == {"outside": 1, "near_goal": 0, "near_side": 0}
    stem = tmp_path / "r"
    write_rollout_report(stem, records, "cmd", worst_figures=True)
    data = json.loads((tmp_path / "r.json").read_text())
    (entry,) = data["worst_trials"]
    assert entry["trial"] == 2 and entry["seed"] == 2002
    assert (tmp_path / "r_worst" / entry["figure"]).stat().st_size > 0
    assert f"r_worst/{entry['figure']}" in (tmp_path / "r.md").read_text()


def test_two_trainings_sharing_a_label_are_two_rows_named_by_their_weights():
    from nfd_taichi.evaluation.summary import summarize
    from nfd_taichi.models import NFDModel
    from nfd_taichi.models.checkpoint import weights_tag
    from nfd_taichi.models.oc import OCModel

    a, b = NFDModel(), NFDModel()
    b.load_state_dict(a.state_dict())
    assert weights_tag(a) == weights_tag(b) and len(weights_tag(a)) == 8
    with torch.no_grad():
        w = next(b.parameters())
        w[(0,) * w.dim()] += 1e-6
    assert weights_tag(a) != weights_tag(b)
    assert weights_tag(OCModel()) is None  # nothing trained: its label says it all
    records = [
        {**_trial_record(t, s, 0.0), "model": "DVF 8/256 single", "model_weights": w}
        for t, (s, w) in enumerate([(0.2, "0a0a0a0a"), (0.4, "0a0a0a0a"), (0.9, "1b1b1b1b")])
    ]
    rows = {r["model"]: r for r in summarize([*records, _trial_record(3, 1.0, 0.0)])}
    assert set(rows) == {"DVF 8/256 single [0a0a0a0a]", "DVF 8/256 single [1b1b1b1b]", "m"}
    assert rows["DVF 8/256 single [0a0a0a0a]"]["trials"] == 2
    assert rows["DVF 8/256 single [1b1b1b1b]"]["paper_success"] == 0.768  # the paper's DVF-Opt


def test_paper_numbers_follow_the_model_family_of_a_row():
    from nfd_taichi.evaluation.summary import model_family, paper_numbers

    assert model_family("NFD 8/16 stem2 add stride2") == "nfd"
    assert model_family("NFD 8/16 stem2 add single") == "nfd single"
    assert model_family("DVF-improved 8/256 stride2") == "dvf_improved"
    assert model_family("DPI 64x3 r3cm stride2") == "dpi"
    assert model_family("NFD 8/16 stem2 add single [0123abcd]") == "nfd single"
    assert paper_numbers("gather", "opt", "", "NFD 8/16 stem2 add stride2") == (0.0197, 0.966)
    assert paper_numbers("gather", "opt", "", "NFD 8/16 stem2 add single") == (0.07173, 0.899)
    assert paper_numbers("gather", "rs", "", "DVF 8/256 single") == (0.1838, 0.606)
    assert paper_numbers("gather", "rs", "", "DVF-improved 8/256 stride2") == (None, None)
    assert paper_numbers("gather", "curve", "pusher_length=0.075", "NFD 8/16") == (0.0156, None)
    assert paper_numbers("gather", "curve", "pusher_length=0.075", "DVF 8/256") == (None, None)


def test_by_push_legend_names_what_sets_each_row_apart(tmp_path):
    from nfd_taichi.evaluation.by_push_figure import save_by_push_figure, series_labels

    base = "256/256/10, 8 steps"

    def row(model, planner="opt", budget=base, setting="gather"):
        return dict(split="test", setting=setting, model=model, planner=planner, budget=budget)

    rows = [
        row("NFD [0123abcd]"),
        row("NFD [0123abcd]", budget=f"{base}, 16 draws from transporter c04b8139"),
        row("DVF"),
        row("none (learned policy)", "transporter", "no search, policy 28191f01"),
        row("NFD", setting="split"),
    ]
    policies = [{"path": "nfd_taichi/checkpoints/transporter_1k.pt", "tag": "c04b8139"}]
    labels = series_labels(rows, policies)
    assert labels == ["NFD opt", "NFD opt, 16 draws from transporter 1k", "DVF opt",
                      "transporter", "NFD opt"]  # fmt: skip
    for r in rows:
        r["mean_success_by_push"], r["se_success_by_push"] = [0.2, 0.5], [0.01, 0.02]
    save_by_push_figure(rows, tmp_path / "f.png", policies)
    assert (tmp_path / "f.png").stat().st_size > 1000


def test_pairs_across_a_scene_option_or_a_planner_match_the_same_seeds():
    from nfd_taichi.evaluation.summary import paired_comparison

    base = [_trial_record(t, s, 0.1) for t, s in ((0, 0.5), (1, 0.7))]
    settled = [{**_trial_record(t, s, 0.1), "scene_label": "friction=0.2,settle_after_push=True"}
               for t, s in ((0, 0.6), (1, 0.6))]  # fmt: skip
    assert paired_comparison(settled, base) == []  # another scene: no trial of its own
    (row,) = paired_comparison(settled, base, across=["scene"])
    assert row["trials"] == 2 and row["difference"] == pytest.approx(0.0)
    assert (row["success_before"], row["success_after"]) == pytest.approx((0.6, 0.6))
    expert = [{**r, "planner_name": "expert", "model": "none"} for r in base[:1]]
    (row,) = paired_comparison(settled, expert, across=["scene", "planner"])
    assert row["trials"] == 1 and row["difference"] == pytest.approx(0.1)  # 0.6 against 0.5
    with pytest.raises(ValueError, match="cannot pair across"):
        paired_comparison(settled, base, across=["budget"])
