"""The scripted expert (true object positions) behind the planner interface, on the real
pybullet scene with few objects: one push into the goal, round an obstacle, inside the
planner's margins and spacing, deterministic, and in the rollout evaluation."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from nfd_taichi.fields.rasterize import render_pusher
from nfd_taichi.grid import Grid
from nfd_taichi.metrics import objects_in_goals
from nfd_taichi.planning import (
    ALL_PLANNERS,
    POLICIES,
    PlannerConfig,
    Task,
    config_for_model,
    plan_push,
)
from nfd_taichi.planning.config import planning_margin
from nfd_taichi.planning.sampling import FEASIBLE_OVERLAP
from nfd_taichi.policies import (
    POLICY_CLASSES,
    ExpertPlanner,
    ModelPlanner,
    Observation,
    check_task,
    make_planner,
)
from nfd_taichi.sim.bodies import footprint_radius
from nfd_taichi.sim.env import EnvConfig, PileEnv

CUBE = 0.01
RADIUS = footprint_radius("cubes", CUBE)
GOAL = (0.06, 0.06)


@pytest.fixture(scope="module")
def cfg(model) -> PlannerConfig:
    return config_for_model(model, planner="expert")


@pytest.fixture(scope="module")
def expert(model) -> ExpertPlanner:
    return make_planner("expert", model)


@pytest.fixture(scope="module")
def env(model):
    e = PileEnv(
        EnvConfig(
            num_objects=1,
            pusher_length=model.pusher_length,
            pusher_thickness=model.pusher_thickness,
        )
    )
    yield e
    e.close()


def flat(xy) -> np.ndarray:
    """``[K, 7]`` object states of cubes lying flat at the given centres."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    rest = np.tile([CUBE / 2, 0.0, 0.0, 0.0, 1.0], (len(xy), 1))
    return np.concatenate([xy, rest], axis=1)


def reset(env, objects, goal, obstacles=()):
    obs, info = env.reset(
        options={
            "object_states": flat(objects),
            "goals": [{"center": goal, "half_size": GOAL}],
            "obstacles": list(obstacles),
        }
    )
    return obs, info, Task.from_info("gather", info, env.grid)


def plan_for(expert, obs, info, task, cfg, seed=0):
    return expert.plan(Observation(obs, info["object_poses"], RADIUS), task, cfg, seed=seed)


def interpolated(waypoints: np.ndarray, steps: int = 12) -> np.ndarray:
    """The poses between waypoints as the env drives them: position and wrapped yaw linear."""
    out = [waypoints[:1]]
    for a, b in zip(waypoints[:-1], waypoints[1:], strict=True):
        t = np.arange(1, steps + 1)[:, None] / steps
        dyaw = (b[2] - a[2] + np.pi) % (2 * np.pi) - np.pi
        out.append(np.concatenate([a[:2] + t * (b[:2] - a[:2]), a[2] + t * dyaw], 1))
    return np.concatenate(out)


def blade_covers(poses: np.ndarray, points: np.ndarray, length=0.05, thickness=0.01) -> bool:
    """Whether any point ``[P, 2]`` lies inside the blade rectangle at any pose ``[N, 3]``."""
    c, s = np.cos(poses[:, 2:3]), np.sin(poses[:, 2:3])
    rx, ry = points[None, :, 0] - poses[:, :1], points[None, :, 1] - poses[:, 1:2]
    along, lateral = c * rx + s * ry, -s * rx + c * ry
    return bool(((np.abs(along) <= thickness / 2) & (np.abs(lateral) <= length / 2)).any())


def mask_points(mask: np.ndarray, grid: Grid) -> np.ndarray:
    X, Y = (a.numpy() for a in grid.pixel_centers(torch.float64))
    return np.stack([X[mask], Y[mask]], 1)


def test_an_isolated_object_goes_into_the_goal_in_one_push(env, expert, cfg):
    goal = (0.60, 0.06)
    obs, info, task = reset(env, [(0.45, -0.08)], goal)
    assert info["success"] == 0.0
    plan = plan_for(expert, obs, info, task, cfg)
    assert plan.feasible and plan.predicted_cost is None and plan.planning_time > 0
    w = plan.waypoints.numpy().astype(np.float64)
    # a straight push along its own direction, lowered behind the cube on bare table
    heading = math.atan2(w[-1, 1] - w[0, 1], w[-1, 0] - w[0, 0])
    assert np.allclose(w[:, 2], heading, atol=1e-5)
    lowered = render_pusher(torch.from_numpy(w[:1]), env.grid)[0].numpy()
    assert float((lowered * obs).sum()) < FEASIBLE_OVERLAP
    _, _, _, _, info = env.step(w)
    assert info["success"] == 1.0 and not info["blocked"]
    # it stops well inside the zone, not at its far side
    ends = np.abs(info["object_poses"][0, :2] - goal)
    assert ends.max() < GOAL[0] - 0.01


def test_with_an_obstacle_in_the_way_the_push_goes_round_it(env, expert, cfg):
    goal, start = (0.62, 0.0), (0.40, 0.0)
    obstacle = {"shape": "cylinder", "center": (0.51, 0.0), "radius": 0.02, "height": 0.1}
    obs, info, task = reset(env, [start], goal, [obstacle])
    points = mask_points(info["obstacle_mask"], env.grid)
    straight = np.array([[0.38, 0.0, 0.0], [0.6, 0.0, 0.0]])
    assert blade_covers(interpolated(straight), points)  # the straight push would hit it
    before = float(np.hypot(*(info["object_poses"][0, :2] - goal)))
    mask = torch.from_numpy(info["obstacle_mask"]).double()
    for k in range(2):
        plan = plan_for(expert, obs, info, task, cfg)
        w = plan.waypoints.numpy().astype(np.float64)
        assert plan.feasible and (k > 0 or len(plan.control_points) >= 3)  # first: a polyline
        poses = interpolated(w)
        assert not blade_covers(poses, points)
        over = (render_pusher(torch.from_numpy(poses), env.grid) * mask).sum((-2, -1))
        assert float(over.max()) < FEASIBLE_OVERLAP
        obs, _, _, _, info = env.step(w)
        assert not info["blocked"]
        assert not blade_covers(np.asarray(info["reached"]), points)
        if info["success"] == 1.0:
            break
    after = float(np.hypot(*(info["object_poses"][0, :2] - goal)))
    assert after < 0.5 * before and info["success"] == 1.0


def test_waypoints_keep_the_planners_margins_spacing_and_lengths(model, expert, cfg):
    env = PileEnv(EnvConfig(num_objects=12))
    try:
        grid = env.grid
        margin = planning_margin(model, cfg)
        lo, hi = cfg.spacing_range
        short = cfg.short_group()
        rng = np.random.default_rng(5)
        # a corner pile far from its goal, one beside a side, one with an obstacle between
        scenes = [
            (rng.normal((0.34, -0.16), 0.01, (12, 2)), (0.62, 0.12), []),
            (rng.normal((0.55, 0.175), 0.01, (12, 2)), (0.40, 0.05), []),
            (
                rng.normal((0.40, 0.10), 0.012, (12, 2)),
                (0.60, -0.10),
                [{"shape": "cylinder", "center": (0.5, 0.0), "radius": 0.02, "height": 0.1}],
            ),
        ]
        lengths = []
        for objects, goal, obstacles in scenes:
            obs, info, task = reset(env, objects, goal, obstacles)
            for _ in range(3):
                plan = plan_for(expert, obs, info, task, cfg)
                w = plan.waypoints.numpy().astype(np.float64)
                assert plan.feasible
                assert grid.contains(torch.from_numpy(w[:, :2]), margin - 1e-6).all()
                step = np.hypot(*np.diff(w[:, :2], axis=0).T)
                assert (step >= lo - 1e-6).all() and (step <= hi + 1e-6).all()
                length = float(step.sum())
                assert length <= cfg.max_length + 1e-6 and len(w) <= cfg.num_points
                assert length >= short.min_length - 1e-6
                lengths.append(length)
                lowered = render_pusher(torch.from_numpy(w[:1]), grid)[0].numpy()
                assert float((lowered * info["true_field"]).sum()) < FEASIBLE_OVERLAP
                obs, _, _, _, info = env.step(w)
        assert max(lengths) > cfg.max_length - 1e-6  # long routes are cut to the longest push
    finally:
        env.close()


def test_the_same_scene_and_seed_give_the_same_pushes(model, expert, cfg):
    from nfd_taichi.evaluation.episode import env_for_model, run_episode

    env = env_for_model(model, num_objects=10)
    try:
        runs = [run_episode(env, model, "gather", cfg, seed=1003, pushes=2, obstacle=True)]
        runs.append(run_episode(env, model, "gather", cfg, seed=1003, pushes=2, obstacle=True))
    finally:
        env.close()
    first, again = ([p["waypoints"] for p in r["pushes"]] for r in runs)
    assert first == again and runs[0]["final_object_poses"] == runs[1]["final_object_poses"]
    assert runs[0]["planner"]["planner"] == "expert"
    assert all(p["predicted_cost"] is None and p["feasible"] for p in runs[0]["pushes"])
    assert runs[0]["pushes"][-1]["success"] > runs[0]["initial"]["success"]
    # another planner seed plans the same push: nothing in the expert is drawn
    obs = np.zeros(Grid().shape, np.float32)
    poses = np.array([[0.40, -0.05, 0.0], [0.45, 0.12, 0.3]])
    task = Task("gather", Grid(), [{"center": (0.6, 0.0), "half_size": GOAL}])
    a, b = (expert.plan(Observation(obs, poses, RADIUS), task, cfg, seed=s) for s in (0, 7))
    assert torch.equal(a.waypoints, b.waypoints)


def test_split_pushes_the_farthest_object_to_its_nearest_goal(expert, cfg):
    grid = Grid()
    goals = [
        {"center": (0.40, -0.12), "half_size": GOAL},
        {"center": (0.60, 0.12), "half_size": GOAL},
    ]
    task = Task("split", grid, goals)
    # the second object is the farthest from its nearest goal (the first), the third in one
    poses = np.array([[0.45, 0.02, 0.0], [0.36, 0.10, 0.0], [0.60, 0.12, 0.0]])
    obs = np.zeros(grid.shape, np.float32)
    plan = expert.plan(Observation(obs, poses, RADIUS), task, cfg)
    w = plan.waypoints.numpy()
    heading = np.array([math.cos(w[0, 2]), math.sin(w[0, 2])])
    to_goal = np.subtract(goals[0]["center"], poses[1, :2])
    assert heading @ to_goal / np.linalg.norm(to_goal) > 0.999
    assert np.hypot(*(w[0, :2] - poses[1, :2])) < 0.03  # starts just behind that object
    # every object inside a zone: a push that meets nothing
    done = np.array([[0.40, -0.12, 0.0], [0.60, 0.12, 0.0]])
    idle = expert.plan(Observation(obs, done, RADIUS), task, cfg).waypoints.numpy()
    gap = np.hypot(*(interpolated(idle)[:, None, :2] - done[None, :, :2]).transpose(2, 0, 1))
    assert gap.min() > 0.05
    assert objects_in_goals(done[:, :2], goals).all()


def test_the_interface_runs_every_planner_and_the_nfd_search_unchanged(model):
    assert tuple(POLICY_CLASSES) == POLICIES and set(POLICIES) < set(ALL_PLANNERS)
    assert isinstance(make_planner("opt", model), ModelPlanner)
    assert isinstance(make_planner("expert", model), ExpertPlanner)
    grid = model.grid
    field_ = np.zeros(grid.shape, np.float32)
    field_[20:26, 30:36] = 0.8
    task = Task("gather", grid, [{"center": (0.6, 0.1), "half_size": GOAL}])
    cfg = config_for_model(model, planner="curve", samples=4, refine=2, iters=1, seed=3)
    through = make_planner("curve", model).plan(Observation(field_), task, cfg, seed=11)
    direct = plan_push(model, field_, task, cfg, seed=11)
    assert torch.equal(through.waypoints, direct.waypoints)
    assert through.predicted_cost == direct.predicted_cost


def test_bad_input_is_a_clear_value_error(model, expert, cfg, tmp_path, capsys):
    from nfd_taichi.cli import evaluate, plan
    from nfd_taichi.evaluation.rollout import RolloutConfig

    with pytest.raises(ValueError, match="not 'spread'"):
        RolloutConfig(settings=("spread",), other_planners=("expert",))
    with pytest.raises(ValueError, match="unknown planner"):
        PlannerConfig(planner="oracle")
    with pytest.raises(ValueError, match="unknown planner"):
        check_task("oracle", "gather")
    task = Task("spread", model.grid)
    obs = np.zeros(model.grid.shape, np.float32)
    poses = np.array([[0.5, 0.0, 0.0]])
    with pytest.raises(ValueError, match="spread"):
        expert.plan(Observation(obs, poses, RADIUS), task, cfg)
    gather = Task("gather", model.grid, [{"center": (0.6, 0.0), "half_size": GOAL}])
    with pytest.raises(ValueError, match="true object poses"):
        expert.plan(Observation(obs), gather, cfg)
    with pytest.raises(ValueError, match="does not search through the model"):
        plan_push(model, obs, gather, cfg)
    out = tmp_path / "out"
    argv = ["rollout", "--settings", "spread", "--other-planners", "expert", "--split", "dev"]
    assert evaluate.main([*argv, "--trials", "1", "--out", str(out)]) == 2
    assert "not 'spread'" in capsys.readouterr().err
    assert plan.main(["--planner", "expert", "--task", "spread", "--out", str(out)]) == 2
    assert "not 'spread'" in capsys.readouterr().err
    photo = ["--observation", "image", "--image", "a.png", "--calibration", "c.json"]
    assert plan.main(["--planner", "expert", *photo, "--goal", "0.6", "0", "--out", str(out)]) == 2
    assert "true object positions" in capsys.readouterr().err
    assert not out.exists()


def test_a_rollout_of_the_expert_records_it_by_name(model, tmp_path):
    from nfd_taichi.cli import evaluate
    from nfd_taichi.evaluation.store import read_records

    out = tmp_path / "rollout"
    argv = ["rollout", "--planners", "expert", "--settings", "gather,gather+obstacle"]
    argv += ["--trials", "1", "--pushes", "2", "--split", "dev", "--num-objects", "10"]
    assert evaluate.main([*argv, "--out", str(out)]) == 0
    records = read_records(out / "trials.jsonl")
    assert {r["key"] for r in records} == {
        f"dev/{s}[num_objects=10]/expert/p9+short4+edge0.008/trial0"
        for s in ("gather", "gather+obstacle")
    }
    for r in records:
        assert r["planner_name"] == "expert" and r["planner"]["planner"] == "expert"
        assert r["budget"].startswith("no search") and r["seed"] == 1000
        assert len(r["pushes"]) == 2 and all(p["predicted_cost"] is None for p in r["pushes"])
        assert r["pushes"][-1]["success"] > r["initial"]["success"]
    rows = json.loads((out / "report.json").read_text())["rows"]
    assert {(r["setting"], r["planner"]) for r in rows} == {
        ("gather", "expert"),
        ("gather+obstacle", "expert"),
    }
    assert "| expert | no search" in (out / "report.md").read_text()
    # the same trial run again is skipped: its key is in the store
    assert evaluate.main([*argv, "--out", str(out)]) == 0
    assert len(read_records(out / "trials.jsonl")) == 2
