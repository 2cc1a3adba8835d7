"""The shipped model zero-shot on other workspaces: scenes, the env, the model and the planner
on a rectangle of the training resolution, and the ``--workspace`` command-line option."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from nfd_taichi import Grid
from nfd_taichi.models import DEFAULT_CHECKPOINT
from nfd_taichi.planning import Task, config_for_model, model_on_grid, plan_push
from nfd_taichi.scene import FAR_FRACTION, TASKS, check_goal, far_distance, sample_scene

RES = Grid().resolution
RECT = Grid.rect(0.5, 1.0, RES)  # 80 × 160 at the training grid's centre
WIDE = Grid.rect(0.4, 0.8, RES, center=(0.5, 0.2))  # the training square, then 64 columns more


# ---- scenes -------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", TASKS)
def test_scenes_fill_the_rectangle(kind):
    piles, goals = [], []
    for seed in range(150):
        scene = sample_scene(kind, np.random.default_rng(seed), RECT, obstacle=seed % 2 == 1)
        piles.append(scene["pile_center"])
        for g in scene["goals"]:
            check_goal(g, RECT)  # inside the rectangle, or it raises
            goals.append(g["center"])
        for o in scene["obstacles"]:
            assert bool(RECT.contains(np.array(o["center"])))
    piles = np.array(piles)
    assert RECT.contains(piles, margin=0.04).all()  # the whole pile disc lies inside
    if kind == "spread":  # the pile sits near the workspace centre
        assert np.abs(piles - np.array(RECT.center)).max() <= 0.05
        return
    goals = np.array(goals)
    # both use the long side, well beyond the training square's |y| <= 0.2
    for xy in (piles, goals):
        assert xy[:, 1].max() > 0.3 and xy[:, 1].min() < -0.3
        assert xy[:, 0].min() >= RECT.x_min and xy[:, 0].max() <= RECT.x_max


def test_far_distance_is_a_fraction_of_the_shorter_side():
    assert far_distance(Grid()) == pytest.approx(FAR_FRACTION * 0.4)
    assert far_distance(RECT) == pytest.approx(FAR_FRACTION * 0.5)
    assert far_distance(Grid.rect(1.0, 0.5, RES)) == pytest.approx(FAR_FRACTION * 0.5)
    far = far_distance(RECT)
    for seed in range(20):
        scene = sample_scene("gather", np.random.default_rng(seed), RECT, min_goal_distance=far)
        d = np.subtract(scene["pile_center"], scene["goals"][0]["center"])
        assert np.linalg.norm(d) >= far


# ---- the env ------------------------------------------------------------------------------


def test_env_on_a_rectangle_resets_and_steps():
    from nfd_taichi.sim.bodies import table_half_extents
    from nfd_taichi.sim.env import EnvConfig, PileEnv

    env = PileEnv(EnvConfig(grid=RECT, num_objects=4))
    try:
        scene = sample_scene("gather", np.random.default_rng(5), RECT)
        obs, info = env.reset(seed=5, options=scene)
        assert obs.shape == (80, 160) and obs.dtype == np.float32
        assert info["goal_mask"].shape == info["obstacle_mask"].shape == (80, 160)
        assert RECT.contains(info["object_poses"][:, :2]).all()
        assert obs.sum() * RES**2 == pytest.approx(4 * 0.01**2, rel=0.1)
        # a cube near the far end of the long side, outside the training square
        q = [0.0, 0.0, 0.0, 1.0]
        states = [[0.5, 0.32, 0.005, *q], [0.3, -0.45, 0.005, *q], [0.7, 0.45, 0.005, *q],
                  [0.4, 0.0, 0.005, *q]]  # fmt: skip
        obs, info = env.reset(options={"object_states": states, "goals": scene["goals"]})
        i, j = (int(v) for v in RECT.world_to_pixel(np.array([0.5, 0.32])))
        assert obs[i - 2 : i + 3, j - 2 : j + 3].sum() == pytest.approx(0.01**2 / RES**2, rel=0.25)
        # push it 8 cm along +y with the blade facing +y
        ys = np.arange(0.28, 0.40 + 1e-9, 0.015)
        push = np.stack([np.full_like(ys, 0.5), ys, np.full_like(ys, np.pi / 2)], 1)
        obs, _, _, _, info = env.step(push)
        moved = info["object_poses"][0, :2]
        assert moved[1] > 0.38 and abs(moved[0] - 0.5) < 0.02
        assert RECT.contains(info["object_poses"][:, :2]).all()
        assert info["fields"].shape == (len(push), 80, 160)
        j1 = int(RECT.world_to_pixel(moved)[1])
        assert obs[:, j1 - 2 : j1 + 3].sum() > 0.5 * 0.01**2 / RES**2  # seen where it went
        with pytest.raises(ValueError, match="outside the workspace"):
            env.step(np.array([[0.5, 0.55, 0.0]]))
    finally:
        env.close()
    # the table grows to keep 0.8 m round a workspace side, and is never smaller than 2 m
    assert table_half_extents((0.4, 0.4)) == (1.0, 1.0, 0.05)
    assert table_half_extents((0.5, 1.0)) == pytest.approx((1.05, 1.3, 0.05))
    assert table_half_extents((0.3, 0.3)) == (1.0, 1.0, 0.05)


def test_camera_perceives_the_whole_rectangle():
    from nfd_taichi.sim.env import EnvConfig, PileEnv

    env = PileEnv(EnvConfig(grid=RECT, num_objects=3, observation="camera"))
    try:
        corners = env.rgbd.calibration().pixel_corners  # every corner inside the image
        assert corners.min() >= 0 and corners[:, 0].max() < 640 and corners[:, 1].max() < 480
        q = [0.0, 0.0, 0.0, 1.0]
        xy = [(0.3, -0.45), (0.7, 0.45), (0.5, 0.0)]  # two far corners and the centre
        obs, info = env.reset(options={"object_states": [[x, y, 0.005, *q] for x, y in xy]})
    finally:
        env.close()
    assert obs.shape == info["true_field"].shape == (80, 160)
    assert obs.sum() == pytest.approx(info["true_field"].sum(), rel=0.3)
    for x, y in xy:
        i, j = (int(v) for v in RECT.world_to_pixel(np.array([x, y])))
        assert obs[i - 3 : i + 4, j - 3 : j + 4].sum() > 1.0  # a cube covers 2.6 pixels


# ---- the model on another grid ------------------------------------------------------------


def test_on_grid_shares_the_weights_and_checks_the_grid(model):
    assert model_on_grid(model, model.grid) is model
    wide = model.on_grid(WIDE)
    assert wide.grid == WIDE and model.grid == Grid()
    assert next(wide.parameters()) is next(model.parameters())
    with pytest.raises(ValueError, match="mm pixels"):
        model.on_grid(Grid(size=0.5, n=64))  # 7.8 mm pixels
    with pytest.raises(ValueError, match="multiples of its alignment 4"):
        model.on_grid(Grid.rect(0.4125, 0.4, RES))  # 66 rows
    from nfd_taichi.models.dvf import DVFModel

    with pytest.raises(ValueError, match="training grid"):
        model_on_grid(DVFModel(Grid()), WIDE)


def test_model_on_a_wider_grid_equals_the_square_where_they_overlap(model):
    blob = Grid().disk_mask((0.45, -0.06), 0.03).float() * 0.8
    x = torch.linspace(0.38, 0.52, 9)
    poses = torch.stack([x, torch.full_like(x, -0.06), torch.zeros_like(x)], -1)[None]
    wide_s0 = torch.zeros(1, *WIDE.shape)
    wide_s0[0, :, :64] = blob
    wide = model.on_grid(WIDE)
    with torch.no_grad():
        # cropped: the same windows, so the same numbers, and nothing written beyond them
        square = model.rollout(blob[None], poses, crop=32, crop_margin=4)
        on_wide = wide.rollout(wide_s0, poses, crop=32, crop_margin=4)
        assert on_wide.shape == (1, 8, 64, 128)
        torch.testing.assert_close(on_wide[..., :64], square, rtol=0, atol=1e-6)
        assert float(on_wide[..., 64:].abs().max()) == 0.0
        # whole field: equal a receptive radius inside the square's side
        r = model.receptive_radius()
        whole_sq = model.rollout(blob[None], poses)
        whole_wide = wide.rollout(wide_s0, poses)
        torch.testing.assert_close(
            whole_wide[..., : 64 - r], whole_sq[..., : 64 - r], rtol=0, atol=1e-5
        )
        assert float((whole_sq[0, -1] - blob).abs().sum()) > 5  # the push moved mass


def test_one_push_plan_on_a_rectangle_with_the_shipped_model(model):
    # mass and goal beyond the training square's side (|y| <= 0.2)
    s = RECT.disk_mask((0.45, 0.38), 0.03).float() * 0.8
    task = Task("gather", RECT, [{"center": (0.55, 0.22), "half_size": (0.06, 0.06)}])
    cfg = config_for_model(model, planner="opt", samples=8, refine=4, iters=2, seed=0)
    plan = plan_push(model, s, task, cfg, seed=1)
    w = plan.waypoints
    assert bool(RECT.contains(w[:, :2]).all()) and plan.feasible
    assert float(w[:, 1].min()) > 0.2  # planned where the mass is, off the training square
    on_rect = model_on_grid(model, RECT)
    with torch.no_grad():
        final = on_rect.rollout(s[None], w[None].float(), crop=cfg.crop, crop_margin=4)[0, -1]
    assert float(task.eval_cost(final.double())) < 0.9 * float(task.eval_cost(s.double()))
    # a task of another resolution is refused, naming the pixels
    coarse = Grid(size=(0.5, 1.0), n=(40, 80))
    with pytest.raises(ValueError, match="mm pixels"):
        plan_push(model, torch.zeros(40, 80), Task("spread", coarse, []), cfg)


# ---- the rollout configuration and the command lines --------------------------------------


def test_workspace_scene_option_keys_and_preset(model):
    from nfd_taichi.evaluation.rollout import (
        PRESETS,
        RolloutConfig,
        for_model,
        pending_trials,
        scene_label,
        workspace_grid,
    )

    rows = PRESETS["workspaces"]
    assert list(rows) == ["0.4 m square (training)", "0.6 m square", "0.5 x 1.0 m"]
    labels = [scene_label(RolloutConfig(scene=sc).scene) for sc in rows.values()]
    assert labels == ["", "workspace=0.6x0.6", "workspace=0.5x1"]
    grids = [workspace_grid(model, sc) for sc in rows.values()]
    assert [g.shape for g in grids] == [(64, 64), (96, 96), (80, 160)]
    assert all(g.same_resolution(model.grid) and g.center == model.grid.center for g in grids)

    def keys(scene):
        config = for_model(RolloutConfig(trials=1, settings=("gather",), scene=scene), model)
        return [t.key for t in pending_trials(config, model, set())]

    # the model's own workspace keeps the keys of the trials run without one; others differ
    assert keys({"workspace": (0.4, 0.4)}) == keys({})
    assert all("[workspace=0.5x1]" in k for k in keys({"workspace": (0.5, 1.0)}))
    with pytest.raises(ValueError, match="not a whole number"):
        for_model(RolloutConfig(scene={"workspace": [0.5, 1.001]}), model)
    with pytest.raises(ValueError, match="workspace"):
        RolloutConfig(scene={"workspace": "big"})


def test_workspace_sides_parse():
    from nfd_taichi.cli.common import workspace_sides

    assert workspace_sides("0.6") == (0.6, 0.6)
    assert workspace_sides("0.5x1.0") == (0.5, 1.0)
    assert workspace_sides("0.5X1") == (0.5, 1.0)
    for bad in ("", "x", "abc", "0", "-1x2", "1x2x3", "0.5xnan", "inf"):
        with pytest.raises(ValueError, match="--workspace"):
            workspace_sides(bad)


@pytest.mark.parametrize(
    "value,message",
    [
        ("abc", "expected a side or XxY"),
        ("0.5x0", "expected a side or XxY"),
        ("0.5x1.001", "not a whole number"),
        ("0.4125", "alignment"),
    ],
)
def test_bad_workspace_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys, value, message):
    from nfd_taichi.cli import evaluate, plan

    out = tmp_path / "out"
    base = ["--checkpoint", str(DEFAULT_CHECKPOINT), "--out", str(out), "--workspace", value]
    assert evaluate.main(["rollout", "--trials", "1", *base]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert plan.main(base) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_workspace_with_a_preset_is_refused(tmp_path, capsys):
    from nfd_taichi.cli import evaluate

    argv = ["rollout", "--preset", "workspaces", "--workspace", "0.6", "--out", str(tmp_path / "o")]
    assert evaluate.main(argv) == 2
    assert "--preset workspaces sets the scene" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_rollout_and_plan_on_a_larger_table(tmp_path, capsys):
    from nfd_taichi.cli import evaluate, plan
    from nfd_taichi.evaluation.store import read_records

    out = tmp_path / "rollout"
    argv = ["rollout", "--split", "dev", "--trials", "1", "--pushes", "1", "--settings", "gather",
            "--planners", "rs", "--samples", "4", "--num-objects", "6", "--workspace", "0.5x1.0",
            "--checkpoint", str(DEFAULT_CHECKPOINT), "--out", str(out)]  # fmt: skip
    assert evaluate.main(argv) == 0
    (rec,) = read_records(out / "trials.jsonl")
    assert rec["key"].startswith("dev/gather[num_objects=6,workspace=0.5x1]/rs/")
    assert rec["grid"] == {"size": [0.5, 1.0], "n": [80, 160], "center": [0.5, 0.0]}
    assert rec["scene_options"]["workspace"] == [0.5, 1.0]
    assert "num_objects=6,workspace=0.5x1" in json.loads((out / "config.json").read_text())
    assert RECT.contains(np.array(rec["final_object_poses"])[:, :2]).all()

    out = tmp_path / "plan"
    argv = ["--samples", "4", "--refine", "2", "--iters", "1", "--pushes", "1",
            "--num-objects", "6", "--workspace", "0.6", "--out", str(out)]  # fmt: skip
    assert plan.main(argv) == 0
    (ep,) = json.loads((out / "episodes.json").read_text())["episodes"]
    assert ep["grid"] == {"size": 0.6, "n": 96, "center": [0.5, 0.0]}
    config = json.loads((out / "config.json").read_text())
    assert config["env"]["grid"] == ep["grid"]
    assert (out / "episode_0.png").stat().st_size > 1000
    capsys.readouterr()


def test_training_on_a_rectangle_refuses_the_square_symmetries(tmp_path):
    from nfd_taichi.models import NFDModel
    from nfd_taichi.training.loop import TrainConfig, train_model

    with pytest.raises(ValueError, match="8 symmetries of a square"):
        train_model(NFDModel(RECT), None, None, TrainConfig(augment=True), tmp_path / "run")
    assert not (tmp_path / "run").exists()
