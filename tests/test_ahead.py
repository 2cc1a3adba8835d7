"""Planning the next push ahead while one executes: the predicted field, the refinement's
draws, the loop's records and its time a push, in the real pybullet scene."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from nfd_taichi.evaluation.episode import run_episode
from nfd_taichi.evaluation.rollout_config import budget_label, run_key
from nfd_taichi.execution import push_duration, waypoint_times
from nfd_taichi.planning import PlannerConfig, Task, config_for_model
from nfd_taichi.planning.ahead import PlanAhead, loop_seconds, predicted_field
from nfd_taichi.policies import ModelPlanner, Observation, make_planner
from nfd_taichi.scene import sample_scene
from nfd_taichi.sim.env import EnvConfig, PileEnv


@pytest.fixture
def env():
    e = PileEnv(EnvConfig(num_objects=12))
    yield e
    e.close()


def test_the_predicted_field_is_the_search_rollout_and_keeps_the_mass(model):
    g = torch.Generator().manual_seed(0)
    field = (torch.rand(model.grid.shape, generator=g) > 0.8).float().numpy()
    cfg = config_for_model(model, planner="opt")
    x = torch.linspace(0.40, 0.58, cfg.num_points)
    poses = torch.stack([x, torch.zeros_like(x), torch.zeros_like(x)], 1)
    task = Task("gather", model.grid, [{"center": (0.6, 0.0), "half_size": (0.05, 0.05)}])
    after = predicted_field(model, field, poses, task, cfg)
    frames = model.rollout(torch.as_tensor(field)[None], poses[None], crop=cfg.crop,
                           crop_margin=cfg.crop_margin)  # fmt: skip
    np.testing.assert_allclose(after, frames[0, -1].clamp(min=0).numpy(), atol=1e-6)
    assert after.sum() == pytest.approx(field.sum(), rel=1e-4)  # the default model conserves
    assert np.abs(after - field).sum() > 1.0  # and the push moved mass


def test_a_search_planned_ahead_refines_its_ahead_draws_on_the_observed_field(env, model):
    cfg = config_for_model(model, planner="opt", samples=16, refine=4, iters=2, seed=0,
                           ahead_iters=0, init_proposals=4)  # fmt: skip
    planner = make_planner("opt", model, cfg)
    assert isinstance(planner, PlanAhead)
    obs, info = env.reset(seed=5, options=sample_scene("gather", np.random.default_rng(5), env.grid))
    task = Task.from_info("gather", info, env.grid)
    first = planner.plan(Observation(obs), task, cfg, seed=0)
    assert first.ahead_time is None  # nothing was planned ahead of an episode's first push
    ahead = planner._ahead
    assert ahead is not None and ahead.task is task and len(ahead.proposals) == 4
    obs, *_ = env.step(first.waypoints.numpy())
    second = planner.plan(Observation(obs), task, cfg, seed=1)
    assert second.ahead_time is not None and second.ahead_time > 0
    # no Adam step (ahead_iters=0): the plan is one of the ahead draws, scored on the new field
    assert any(torch.allclose(second.control_points, p, atol=1e-6) for p in ahead.proposals)
    # a new task (the next episode) never reuses another episode's draws
    fresh = planner.plan(Observation(obs), Task.from_info("gather", info, env.grid), cfg, seed=2)
    assert fresh.ahead_time is None


def test_the_loop_records_ahead_and_execution_times(env, model):
    cfg = config_for_model(model, planner="opt", samples=8, refine=2, iters=1, seed=0,
                           ahead_iters=1, init_proposals=2)  # fmt: skip
    rec = run_episode(env, model, "gather", cfg, seed=11, pushes=2)
    first, second = rec["pushes"]
    assert first["ahead_time"] is None and second["ahead_time"] > 0
    for p in (first, second):
        w = np.array(p["waypoints"])
        expected = waypoint_times(w, env.config.push_speed, env.config.pusher_length)[-1]
        lowering = 2 * env.config.lower_height / env.config.lower_speed
        assert p["execution_time"] == pytest.approx(expected + lowering)
    sequential = replace(cfg, ahead_iters=None)
    assert run_episode(env, model, "gather", sequential, seed=11, pushes=1)["pushes"][0][
        "ahead_time"] is None  # fmt: skip
    assert "+ahead1" in run_key("dev", "gather", "opt", cfg, 0)
    assert "+ahead" not in run_key("dev", "gather", "opt", sequential, 0)  # keys kept
    assert "planned ahead, refined 1 steps" in budget_label("opt", cfg)


def test_loop_seconds_overlap_execution_with_the_next_ahead_search():
    pushes = [
        {"planning_time": 5.0, "execution_time": 2.5, "ahead_time": None},
        {"planning_time": 0.4, "execution_time": 2.5, "ahead_time": 4.0},
        {"planning_time": 0.3, "execution_time": 3.0, "ahead_time": 1.0},
        {"stay": True, "planning_time": 0.2, "ahead_time": 2.0},
    ]
    # each push: its planning, then the longer of its execution and the next ahead search
    assert loop_seconds(pushes) == pytest.approx([5.0 + 4.0, 0.4 + 2.5, 0.3 + 3.0])
    sequential = [{"planning_time": 5.0, "execution_time": 2.5, "ahead_time": None}] * 2
    assert loop_seconds(sequential) == pytest.approx([7.5, 7.5])


def test_push_duration_adds_lowering_and_refuses_bad_speeds():
    w = np.array([[0.4, 0.0, 0.0], [0.5, 0.0, 0.0]])
    assert push_duration(w, 0.05) == pytest.approx(0.1 / 0.1 + 2 * 0.03 / 0.3)
    with pytest.raises(ValueError, match="lower_speed"):
        push_duration(w, 0.05, lower_speed=0.0)


def test_ahead_iters_are_checked_and_exclude_a_learned_init(model):
    with pytest.raises(ValueError, match="ahead_iters"):
        PlannerConfig(ahead_iters=-1)
    cfg = config_for_model(model, planner="opt", ahead_iters=2, init="transporter")
    with pytest.raises(ValueError, match="ahead"):
        make_planner("opt", model, cfg)
    assert isinstance(make_planner("opt", model, config_for_model(model)), ModelPlanner)


def test_reports_read_the_loop_time_of_records_with_and_without_execution_times():
    from nfd_taichi.evaluation.summary import record_loop_seconds

    w = [[0.4, 0.0, 0.0], [0.5, 0.0, 0.0]]
    old = {"pusher": {"length": 0.05}, "pushes": [{"planning_time": 3.0, "waypoints": w}]}
    assert record_loop_seconds(old) == pytest.approx([3.0 + push_duration(np.array(w), 0.05)])
    new = {"pushes": [{"planning_time": 3.0, "waypoints": w, "execution_time": 9.0}]}
    assert record_loop_seconds(new) == pytest.approx([12.0])
