"""The Gymnasium environment over PileEnv: registered ids, Gymnasium's own checker, the
evaluation's scene and cost, reward, termination and truncation."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import nfd_taichi  # noqa: F401 (registers the ids)
from nfd_taichi.gym_registration import ENVS
from nfd_taichi.scene import sample_scene
from nfd_taichi.sim.env import EnvConfig, PileEnv

FAST = dict(num_waypoints=4, env_config={"num_objects": 10})  # short pushes, few objects
IDS = [f"nfd_taichi/{name}" for name in ENVS]


@pytest.mark.parametrize(
    "env_id, action_type",
    [("nfd_taichi/PileGatherObstacle-v0", "waypoints"), ("nfd_taichi/PileSplit-v0", "start_end")],
)
def test_gymnasium_check_env_passes(env_id, action_type):
    env = gym.make(env_id, action_type=action_type, **FAST)
    try:
        check_env(env.unwrapped)  # spaces, seeding, determinism, render, close
    finally:
        env.close()


def test_every_id_makes_its_task_and_declares_its_spaces():
    assert IDS == [
        "nfd_taichi/PileGather-v0",
        "nfd_taichi/PileGatherObstacle-v0",
        "nfd_taichi/PileSplit-v0",
        "nfd_taichi/PileSpread-v0",
    ]
    for env_id, (task, obstacle) in zip(
        IDS, [("gather", 0), ("gather", 1), ("split", 0), ("spread", 0)], strict=True
    ):
        env = gym.make(env_id, env_config={"num_objects": 4})
        u = env.unwrapped
        assert (u.task, u.obstacle, u.max_pushes) == (task, bool(obstacle), 10)
        assert env.observation_space.shape == (3, 64, 64)
        assert env.observation_space.dtype == np.float32
        assert env.action_space.shape == (17, 3)
        obs, info = env.reset(seed=7)
        goals, obstacles = obs[1].sum(), obs[2].sum()
        assert (goals > 0) == (task != "spread") and (obstacles > 0) == bool(obstacle)
        assert info["normalized_cost"] == 1.0 and info["scene_seed"] == 7
        env.close()
    flat = gym.make("nfd_taichi:nfd_taichi/PileGather-v0", action_type="start_end")
    assert flat.action_space.shape == (4,)
    w = flat.unwrapped.waypoints([0.4, 0.0, 0.5, 0.1])
    assert w.shape == (17, 3)
    np.testing.assert_allclose(w[[0, -1], :2], [[0.4, 0.0], [0.5, 0.1]])
    np.testing.assert_allclose(w[:, 2], np.pi / 4)  # facing along the push
    flat.close()
    with pytest.raises(ValueError, match="task"):
        gym.make("nfd_taichi/PileGather-v0", task="sort")
    with pytest.raises(ValueError, match="must not set"):
        gym.make("nfd_taichi/PileGather-v0", env_config={"goals": []})


def test_reset_poses_the_evaluation_scene_and_reward_is_the_cost_decrease():
    from nfd_taichi.planning import Task

    seed = 1003
    env = gym.make("nfd_taichi/PileGatherObstacle-v0", max_pushes=2, **FAST)
    obs, info = env.reset(seed=seed)
    # the scene run_episode poses for this seed, and its evaluation cost
    scene = sample_scene("gather", np.random.default_rng(seed), obstacle=True)
    ref = PileEnv(EnvConfig(num_objects=10))
    field, ref_info = ref.reset(seed=seed, options=scene)
    ref.close()
    np.testing.assert_array_equal(obs[0], field)
    np.testing.assert_array_equal(obs[1], ref_info["goal_mask"])
    np.testing.assert_array_equal(obs[2], ref_info["obstacle_mask"])
    task = Task.from_info("gather", ref_info, ref.grid)
    assert info["cost"] == pytest.approx(float(task.eval_cost(torch.from_numpy(field).double())))
    # a push from behind the pile towards the goal
    pile, goal = np.array(scene["pile_center"]), np.array(scene["goals"][0]["center"])
    d = (goal - pile) / np.linalg.norm(goal - pile)
    start, end = pile - 0.06 * d, pile + 0.5 * (goal - pile)
    yaw = np.arctan2(d[1], d[0])
    push = np.c_[np.linspace(start, end, 4), np.full(4, yaw)]
    rewards = []
    for k in range(2):
        obs, reward, terminated, truncated, info = env.step(push.astype(np.float32))
        rewards.append(reward)
        assert truncated == (k == 1) and not terminated and info["pushes"] == k + 1
    assert sum(rewards) == pytest.approx(1.0 - info["normalized_cost"])
    assert info["normalized_cost"] < 0.95  # the push did bring mass closer to the goal
    assert info["normalized_cost"] == pytest.approx(info["cost"] / task.eval_cost(
        torch.from_numpy(field).double()).item())  # fmt: skip
    env.close()


def test_success_terminates_and_vector_envs_step():
    whole = {"center": (0.5, 0.0), "half_size": (0.2, 0.2)}  # a goal zone over everything
    env = gym.make("nfd_taichi/PileGather-v0", **FAST)
    _, info = env.reset(seed=0, options={"goals": [whole]})
    assert info["success"] == 1.0
    env.action_space.seed(0)  # an unseeded draw may push an object off the table
    _, _, terminated, truncated, info = env.step(env.action_space.sample())
    assert terminated and not truncated and info["success"] == 1.0
    env.close()
    envs = gym.make_vec("nfd_taichi/PileSplit-v0", num_envs=2, vectorization_mode="sync", **FAST)
    obs, info = envs.reset(seed=5)
    assert obs.shape == (2, 3, 64, 64) and list(info["scene_seed"]) == [5, 6]
    envs.action_space.seed(0)
    obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
    assert reward.shape == (2,) and np.isfinite(reward).all() and not truncated.any()
    envs.close()
