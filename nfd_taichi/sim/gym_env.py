"""The pile tasks as a Gymnasium environment over ``PileEnv``: one step is one push.

    import gymnasium, nfd_taichi
    env = gymnasium.make("nfd_taichi/PileGather-v0")          # ids: nfd_taichi.gym_registration
    obs, info = env.reset(seed=2000)                           # obs [3, 64, 64] float32

Observation: ``Box(0, 1, (3, H, W))`` — the density field the env observes (segmentation
render, or the RGB-D camera's field with ``observation="camera"``), the goal zones' mask
and the obstacles' mask. Action: a push as ``Box((K, 3))`` of waypoints ``(x, y, yaw)`` in
the table frame (metres, radians; yaw the direction the blade faces), or with
``action_type="start_end"`` a flat ``Box((4,))`` ``(x0, y0, x1, y1)``: a straight push of
``K`` waypoints facing along it. Reward: the decrease in the normalized evaluation cost (the
rollout evaluation's ``⟨EDF(G), s⟩ / its start value``, the spread cost for spread);
``terminated`` once success is 1, ``truncated`` after ``max_pushes`` pushes.

``reset(seed=k)`` poses the scene the rollout evaluation poses for scene seed ``k``
(``evaluation.episode.run_episode``); ``reset()`` draws the scene seed from the env's
generator. ``options={"goals": [...]}`` keeps those goal zones.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from .. import metrics
from ..fields import costs
from ..scene import TASKS, sample_scene
from .env import EnvConfig, PileEnv

ACTION_TYPES = ("waypoints", "start_end")
SPREAD_CELLS = (4, 4)  # as planning.Weights.spread_cells


class PileGymEnv(gym.Env):
    """``task`` gather / split / spread, ``obstacle`` a cylinder on the way; ``env_config``:
    ``EnvConfig`` overrides (objects, num_objects, friction, observation, ...)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(
        self,
        task: str = "gather",
        obstacle: bool = False,
        num_waypoints: int = 17,
        action_type: str = "waypoints",
        max_pushes: int = 10,
        env_config: dict | None = None,
        render_mode: str | None = None,
    ) -> None:
        if task not in TASKS:
            raise ValueError(f"task {task!r}: choose from {TASKS}")
        if action_type not in ACTION_TYPES:
            raise ValueError(f"action_type {action_type!r}: choose from {ACTION_TYPES}")
        if num_waypoints < 2 or max_pushes < 1:
            raise ValueError("num_waypoints must be at least 2 and max_pushes at least 1")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(
                f"render_mode {render_mode!r}: choose from {self.metadata['render_modes']}"
            )
        overrides = dict(env_config or {})
        fixed = sorted({"goals", "obstacles", "max_pushes"} & set(overrides))
        if fixed:
            raise ValueError(f"env_config must not set {fixed}: the task sets them")
        self.task, self.obstacle, self.action_type = task, bool(obstacle), action_type
        self.num_waypoints, self.max_pushes, self.render_mode = (
            int(num_waypoints),
            int(max_pushes),
            render_mode,
        )
        self.sim = PileEnv(EnvConfig(**overrides, max_pushes=self.max_pushes))
        g = self.grid = self.sim.grid
        self.observation_space = spaces.Box(0.0, 1.0, (3, *g.shape), np.float32)
        lo, hi = np.array([g.x_min, g.y_min]), np.array([g.x_max, g.y_max])
        if action_type == "waypoints":
            k = self.num_waypoints
            low = np.tile([g.x_min, g.y_min, -math.pi], (k, 1))
            high = np.tile([g.x_max, g.y_max, math.pi], (k, 1))
        else:
            low, high = np.concatenate([lo, lo]), np.concatenate([hi, hi])
        self.action_space = spaces.Box(
            low.astype(np.float32), high.astype(np.float32), dtype=np.float32
        )
        self._low, self._high = low, high
        self._obs: np.ndarray | None = None

    # ---- the task's measures ---------------------------------------------------------------

    def _eval_cost(self, field: np.ndarray) -> float:
        """The rollout evaluation's cost of the true field (``planning.Task.eval_cost``)."""
        s = torch.from_numpy(field).double()
        if self.task == "spread":
            return float(costs.spread_cost(s, self.grid, SPREAD_CELLS))
        return float(costs.gather_cost(s, self._goal_mask, self.grid, 1.0, 0.0))

    def _success(self, poses: np.ndarray) -> float:
        return metrics.success(self.task, poses[:, :2], self._goals, self.grid, SPREAD_CELLS)

    def _observation(self, field: np.ndarray) -> np.ndarray:
        s = np.clip(np.nan_to_num(field, nan=0.0, posinf=1.0), 0.0, 1.0)
        return np.stack([s, self._goal_mask.numpy(), self.sim.obstacle_mask]).astype(np.float32)

    # ---- the Gymnasium API ------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        scene_seed = int(seed) if seed is not None else int(self.np_random.integers(2**31))
        goals = (options or {}).get("goals")
        scene = sample_scene(
            self.task, np.random.default_rng(scene_seed), self.grid, self.obstacle, goals
        )
        obs, info = self.sim.reset(seed=scene_seed, options=scene)
        self._goals = info["goals"]
        self._goal_mask = torch.from_numpy(np.asarray(info["goal_mask"], dtype=bool))
        self._cost0 = self._eval_cost(info["true_field"])
        self._normalized = 1.0 if self._cost0 > 0 else 0.0
        self._pushes = 0
        self._obs = self._observation(obs)
        return self._obs, self._info(
            self._cost0, self._success(info["object_poses"]), False, scene_seed
        )

    def waypoints(self, action) -> np.ndarray:
        """The push ``[K, 3]`` float64 an action stands for (clipped to the action space)."""
        a = np.clip(
            np.asarray(action, dtype=np.float64).reshape(self._low.shape), self._low, self._high
        )
        if self.action_type == "waypoints":
            return a
        start, end = a[:2], a[2:]
        u = np.linspace(0.0, 1.0, self.num_waypoints)[:, None]
        d = end - start
        yaw = math.atan2(d[1], d[0]) if np.any(d) else 0.0
        return np.concatenate([start + u * d, np.full((self.num_waypoints, 1), yaw)], axis=1)

    def step(self, action):
        if self._obs is None:
            raise ValueError("call reset() before step()")
        obs, _, _, _, info = self.sim.step(self.waypoints(action))
        self._pushes += 1
        poses = info["object_poses"]
        # a physics blow-up (NaN poses) ends the episode where it stood, with no reward
        blew_up = not np.isfinite(poses).all()
        if blew_up:
            cost, success = self._cost0 * self._normalized, 0.0
        else:
            cost, success = self._eval_cost(info["true_field"]), self._success(poses)
        normalized = cost / self._cost0 if self._cost0 > 0 else 0.0
        reward = self._normalized - normalized
        self._normalized = normalized
        self._obs = self._observation(obs)
        terminated = blew_up or success >= 1.0
        truncated = self._pushes >= self.max_pushes
        out = self._info(cost, success, bool(info["blocked"]))
        out["physics_blew_up"] = blew_up
        return self._obs, float(reward), terminated, truncated, out

    def _info(
        self, cost: float, success: float, blocked: bool, scene_seed: int | None = None
    ) -> dict:
        info = {
            "cost": float(cost),
            "normalized_cost": float(self._normalized),
            "success": float(success),
            "pushes": self._pushes,
            "blocked": blocked,
        }
        if scene_seed is not None:
            info["scene_seed"] = scene_seed
        return info

    def render(self) -> np.ndarray | None:
        """``rgb_array``: ``[4H, 4W, 3]`` uint8, world x to the right and y up: mass dark,
        goal zones green, obstacles red."""
        if self.render_mode is None or self._obs is None:
            return None
        s, goal, obstacle = self._obs
        rgb = np.ones((*s.shape, 3))
        rgb[goal > 0] = (0.75, 0.95, 0.75)
        rgb[obstacle > 0] = (0.95, 0.6, 0.6)
        rgb *= (1.0 - 0.85 * s)[..., None]
        img = (255 * rgb).astype(np.uint8).transpose(1, 0, 2)[::-1]  # [i, j] = (x, y) -> rows y
        return np.ascontiguousarray(img.repeat(4, axis=0).repeat(4, axis=1))

    def close(self) -> None:
        self.sim.close()
