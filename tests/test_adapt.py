"""Fitting the model to the episode's executed pushes: the transitions it learns from, the
fit itself, the base weights kept, and the loop's records, in the real pybullet scene."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from nfd_taichi.evaluation.episode import run_episode
from nfd_taichi.evaluation.rollout_config import budget_label, run_key
from nfd_taichi.planning import PlannerConfig, Task, config_for_model
from nfd_taichi.planning.adapt import (
    Adapt,
    Adapter,
    Executed,
    adaptation_loss,
    executed_transitions,
)
from nfd_taichi.policies import ModelPlanner, Observation, make_planner
from nfd_taichi.scene import sample_scene
from nfd_taichi.sim.env import EnvConfig, PileEnv


@pytest.fixture
def env():
    e = PileEnv(EnvConfig(num_objects=12, friction=0.2))
    yield e
    e.close()


def _executed(env, model, pushes: int = 2, seed: int = 4) -> tuple[list[Executed], Task, np.ndarray]:
    """``pushes`` straight pushes through a pile, as executed."""
    obs, info = env.reset(seed=seed, options=sample_scene("gather", np.random.default_rng(seed), env.grid))
    task = Task.from_info("gather", info, env.grid)
    cfg = config_for_model(model, planner="rs", samples=8, seed=0)
    out = []
    for k in range(pushes):
        plan = ModelPlanner(model).plan(Observation(obs), task, cfg, seed=k)
        obs, _, _, _, info = env.step(plan.waypoints.numpy())
        out.append(Executed(info["fields"], info["reached"]))
    return out, task, obs


def _state(model) -> list[torch.Tensor]:
    return [p.detach().clone() for p in model.parameters()]


def test_executed_pushes_are_the_model_steps_of_the_episode():
    fields = np.random.default_rng(0).random((4, 64, 64)).astype(np.float32)
    poses = np.arange(12, dtype=np.float32).reshape(4, 3)
    other = Executed(fields[:3] * 2, poses[:3] + 1)
    data = executed_transitions([Executed(fields, poses), other])
    assert len(data) == 3 + 2
    np.testing.assert_array_equal(data.push, [0, 0, 0, 1, 1])
    np.testing.assert_array_equal(data.step, [0, 1, 2, 0, 1])
    np.testing.assert_array_equal(data.s_t[2].numpy(), fields[2])
    np.testing.assert_array_equal(data.s_t1[2].numpy(), fields[3])
    np.testing.assert_array_equal(data.x_t1[4].numpy(), poses[2] + 1)
    with pytest.raises(ValueError, match="fields"):
        Executed(fields[:1], poses[:1])
    with pytest.raises(ValueError, match="no executed push"):
        executed_transitions([])


def test_the_loss_is_the_rollout_error_of_the_shortest_push_windows(model):
    g = torch.Generator().manual_seed(1)
    f = (torch.rand(5, *model.grid.shape, generator=g) > 0.8).float().numpy()
    x = np.stack([np.linspace(0.40, 0.55, 5), np.zeros(5), np.zeros(5)], 1).astype(np.float32)
    long, short = Executed(f, x), Executed(f[:3], x[:3])
    data = executed_transitions([long, short])
    with torch.no_grad():
        loss = float(adaptation_loss(model, data))
        # windows of 2 steps (the short push's length) from each step with 2 after it
        errs = []
        for start, frames, poses in ((0, f, x), (1, f, x), (2, f, x), (0, f[:3], x[:3])):
            s = torch.as_tensor(frames[start])[None]
            e = 0.0
            for j in range(2):
                s = model.step(s, torch.as_tensor(poses[start + j])[None],
                               torch.as_tensor(poses[start + j + 1])[None])  # fmt: skip
                e += float(((s[0] - torch.as_tensor(frames[start + j + 1])) ** 2).mean())
            errs.append(e / 2)
    assert loss == pytest.approx(np.mean(errs), rel=1e-5)


def test_a_fit_lowers_the_loss_on_the_pushes_and_leaves_the_base_weights(env, model):
    pushes, _, _ = _executed(env, model)
    before = _state(model)
    frozen = [p.requires_grad for p in model.parameters()]
    adapter = Adapter(model, lr=1e-3)
    losses = adapter.fit(pushes, steps=6)
    assert len(losses) == 6 and losses[-1] < losses[0]
    with torch.no_grad():
        assert float(adaptation_loss(adapter.model, executed_transitions(pushes))) < losses[0]
    for p, q in zip(model.parameters(), before, strict=True):
        assert torch.equal(p.detach(), q)  # the base model is untouched
    assert [p.requires_grad for p in model.parameters()] == frozen
    assert not any(p.requires_grad for p in adapter.model.parameters()) or all(frozen)
    assert any(not torch.equal(p, q) for p, q in zip(adapter.model.parameters(), before, strict=True))


def test_the_planner_adapts_within_an_episode_and_starts_each_from_the_base(env, model):
    pushes, task, obs = _executed(env, model)
    cfg = config_for_model(model, planner="opt", samples=8, refine=2, iters=1, seed=0,
                           adapt_steps=2, adapt_lr=1e-3)  # fmt: skip
    planner = make_planner("opt", model, cfg)
    assert isinstance(planner, Adapt)
    plain = ModelPlanner(model).plan(Observation(obs), task, cfg, seed=3)
    # nothing executed yet: no fit, the base model's plan
    first = planner.plan(Observation(obs), task, cfg, seed=3)
    assert first.adapt_time == 0.0 and planner._adapter is None
    assert torch.equal(first.waypoints, plain.waypoints)
    second = planner.plan(Observation(obs, executed=tuple(pushes)), task, cfg, seed=3)
    assert second.adapt_time > 0 and second.planning_time >= second.adapt_time
    fitted = _state(planner._adapter.model)
    # the same pushes again: no new fit
    again = planner.plan(Observation(obs, executed=tuple(pushes)), task, cfg, seed=3)
    assert again.adapt_time == 0.0
    assert all(torch.equal(p, q) for p, q in zip(_state(planner._adapter.model), fitted, strict=True))
    # a new task is a new episode: the base weights
    fresh = planner.plan(Observation(obs), Task("gather", env.grid, task.goals), cfg, seed=3)
    assert planner._adapter is None and torch.equal(fresh.waypoints, plain.waypoints)


def test_the_loop_hands_its_pushes_to_the_planner_and_records_the_fit(env, model):
    cfg = config_for_model(model, planner="opt", samples=8, refine=2, iters=1, seed=0, adapt_steps=1)
    rec = run_episode(env, model, "gather", cfg, seed=11, pushes=2, stop_at_success=False)
    first, second = rec["pushes"]
    assert first["adapt_time"] == 0.0 and second["adapt_time"] > 0
    plain = replace(cfg, adapt_steps=None)
    assert run_episode(env, model, "gather", plain, seed=11, pushes=1)["pushes"][0][
        "adapt_time"] is None  # fmt: skip
    assert "+adapt1lr3e-05" in run_key("dev", "gather", "opt", cfg, 0)
    assert "+adapt" not in run_key("dev", "gather", "opt", plain, 0)  # keys kept
    assert "adapted 1 steps a push" in budget_label("opt", cfg)


def test_refusals(model):
    with pytest.raises(ValueError, match="adapt_steps"):
        PlannerConfig(adapt_steps=-1)
    with pytest.raises(ValueError, match="adapt_lr"):
        PlannerConfig(adapt_lr=0.0)
    with pytest.raises(ValueError, match="ahead_iters or adapt_steps"):
        make_planner("opt", model, PlannerConfig(ahead_iters=1, adapt_steps=1))
    with pytest.raises(ValueError, match="adapt_steps set"):
        goal = {"center": (0.6, 0.0), "half_size": (0.05, 0.05)}
        Adapt(ModelPlanner(model)).plan(Observation(np.zeros(model.grid.shape, np.float32)),
                                        Task("gather", model.grid, [goal]), PlannerConfig())  # fmt: skip
