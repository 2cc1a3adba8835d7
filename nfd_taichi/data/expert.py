"""Expert push datasets: the scripted expert (``policies.ExpertPlanner``, true object
positions) gathering piles in the pybullet scene, recorded push by push for imitation
(``policies.transporter``).

Episode ``e`` is the closed-loop gather scene of scene seed ``first_seed + e`` (drawn by
``scene.sample_scene`` and reset as ``evaluation.run_episode`` does), with an obstacle on odd
episodes (``obstacles="alternate"``), or on none or all. The default first seed is
``evaluation.seeds.TRAIN_FIRST`` (2**31): the dev (1000-1999) and test (2000-2999) splits
are refused, and the random-push data resets below 2**31. The expert pushes until it has
nothing left to push (every object inside the inset goal) or ``pushes_per_episode``; a push
whose physics blows up ends the episode unrecorded (a fault).

One row a push (``EXPERT_ARRAYS``): ``field`` float32 ``[N, H, W]`` the observed density
before it, ``goal_mask`` and ``obstacle_mask`` uint8 ``[N, H, W]``, ``start`` and ``end``
float32 ``[N, 3]`` the first and last waypoints (x, y, yaw), ``vertices`` float32
``[N, 4, 2]`` the route's corners (start, the waypoints round an obstacle, end; padded with
the end), ``seed`` int64 the scene seed, ``episode`` int64 and ``push`` int32 (its index in
the episode). The file is written by the random-push data's mechanism
(``generate.write_episodes``, ``dataset.EpisodeWriter``): atomically renamed when done,
resumable, the same settings giving the same bytes.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field

import h5py
import numpy as np

from ..distributed import Backend
from ..evaluation.seeds import TRAIN_FIRST, check_training_seeds
from ..grid import Grid
from ..sim.env import EnvConfig
from .dataset import FIELD_CHUNK, ROW_CHUNK, EpisodeWriter, check_episode_file, split_episodes
from .generate import EpisodeResult, PushConfig, _env_for, dataset_meta, write_episodes

EXPERT_ARRAYS = (
    "field", "goal_mask", "obstacle_mask", "start", "end", "vertices", "seed", "episode", "push"
)  # fmt: skip
MAX_VERTICES = 4  # the expert's route: start, at most two waypoints round an obstacle, end
OBSTACLE_MODES = ("alternate", "none", "all")
MAX_EPISODES = 10**6  # scene seeds first_seed .. first_seed + MAX_EPISODES - 1 at most


@dataclass(frozen=True)
class ExpertDataConfig:
    """What an expert dataset holds: ``pushes_per_episode`` expert pushes at most a scene,
    obstacles on odd episodes, every episode, or none; scene seeds from ``first_seed``;
    ``planner``: ``PlannerConfig`` overrides of the push shape (waypoints, lengths, edge
    margin: the defaults are the shipped model's)."""

    pushes_per_episode: int = 10
    obstacles: str = "alternate"
    first_seed: int = TRAIN_FIRST
    planner: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        from ..planning import PlannerConfig

        if self.pushes_per_episode < 1:
            raise ValueError(f"pushes_per_episode must be >= 1, got {self.pushes_per_episode}")
        if self.obstacles not in OBSTACLE_MODES:
            raise ValueError(f"obstacles {self.obstacles!r}: choose from {OBSTACLE_MODES}")
        check_training_seeds(int(self.first_seed), MAX_EPISODES)
        PlannerConfig(planner="expert", **self.planner)

    def plan_config(self):
        from ..planning import PlannerConfig

        return PlannerConfig(planner="expert", **self.planner)

    def has_obstacle(self, episode: int) -> bool:
        return self.obstacles == "all" or (self.obstacles == "alternate" and episode % 2 == 1)


def expert_specs(shape: tuple[int, int]) -> dict:
    """``EpisodeWriter`` specs of an expert file on fields of ``shape``."""
    return {
        "field": (tuple(shape), np.float32, FIELD_CHUNK),
        "goal_mask": (tuple(shape), np.uint8, FIELD_CHUNK),
        "obstacle_mask": (tuple(shape), np.uint8, FIELD_CHUNK),
        "start": ((3,), np.float32, ROW_CHUNK),
        "end": ((3,), np.float32, ROW_CHUNK),
        "vertices": ((MAX_VERTICES, 2), np.float32, ROW_CHUNK),
        "seed": ((), np.int64, ROW_CHUNK),
        "episode": ((), np.int64, ROW_CHUNK),
        "push": ((), np.int32, ROW_CHUNK),
    }


def expert_meta(env_cfg: EnvConfig, data_cfg: ExpertDataConfig) -> dict:
    """The file's ``meta``: the scene and pusher settings (as the random-push data's), the
    expert's push shape and the seeds."""
    cfg = data_cfg.plan_config()
    meta = dataset_meta(env_cfg, PushConfig(waypoint_spacing=cfg.spacing_range[1]), 0)
    del meta["pushes"], meta["seed"]  # the random pushes' settings
    meta["kind"] = "expert"
    meta["expert"] = {**asdict(data_cfg), "plan_config": asdict(cfg)}
    return meta


def expert_episode(episode: int, env_cfg: EnvConfig, data_cfg: ExpertDataConfig) -> EpisodeResult:
    """The expert's pushes in the scene of ``episode``: one row each (module docstring)."""
    from ..planning import Task
    from ..policies import ExpertPlanner, Observation
    from ..scene import sample_scene
    from ..sim.bodies import footprint_radius

    seed = int(data_cfg.first_seed) + int(episode)
    env = _env_for(env_cfg)
    grid = env.grid
    scene = sample_scene(
        "gather", np.random.default_rng(seed), grid, data_cfg.has_obstacle(episode)
    )
    obs, info = env.reset(seed=seed, options=scene)
    task = Task.from_info("gather", info, grid)
    expert = ExpertPlanner(float(env_cfg.pusher_length), float(env_cfg.pusher_thickness))
    cfg = data_cfg.plan_config()
    radius = footprint_radius(env.config.objects, env.config.largest_size)
    goal = task.goal_mask.numpy().astype(np.uint8)
    obstacle = np.zeros(grid.shape, np.uint8)
    if task.obstacle_mask is not None:
        obstacle = task.obstacle_mask.numpy().astype(np.uint8)
    result = EpisodeResult(episode)
    rows = []
    for k in range(data_cfg.pushes_per_episode):
        view = Observation(obs, info["object_poses"], radius)
        plan = expert.plan(view, task, cfg, seed=seed * 1000 + k)
        if not plan.feasible:  # nothing left outside the goal, or nothing pushable
            if task.success(info["object_poses"][:, :2]) < 1.0:
                result.faults["no_push_found"] += 1
            break
        w = plan.waypoints.numpy()
        before = np.asarray(obs, dtype=np.float32)
        obs, _, _, _, info = env.step(w)
        if not (np.isfinite(info["object_poses"]).all() and np.isfinite(obs).all()):
            result.faults["nan"] += 1
            break
        corners = plan.control_points.numpy()
        if len(corners) > MAX_VERTICES:
            raise ValueError(f"an expert route of {len(corners)} corners: {MAX_VERTICES} at most")
        pad = np.repeat(corners[-1:], MAX_VERTICES - len(corners), 0)
        rows.append((before, w[0], w[-1], k, np.concatenate([corners, pad])))
        result.pushes_kept += 1
    if rows:
        n = len(rows)
        result.arrays = {
            "field": np.stack([r[0] for r in rows]),
            "goal_mask": np.repeat(goal[None], n, 0),
            "obstacle_mask": np.repeat(obstacle[None], n, 0),
            "start": np.stack([r[1] for r in rows]).astype(np.float32),
            "end": np.stack([r[2] for r in rows]).astype(np.float32),
            "vertices": np.stack([r[4] for r in rows]).astype(np.float32),
            "seed": np.full(n, seed, np.int64),
            "episode": np.full(n, episode, np.int64),
            "push": np.array([r[3] for r in rows], np.int32),
        }
    return result


def generate_expert_dataset(
    out: str,
    pushes: int,
    resume: bool = False,
    env_cfg: EnvConfig | None = None,
    data_cfg: ExpertDataConfig | None = None,
    progress: bool = True,
    workers: int = 1,
    max_episodes: int | None = None,
    backend: Backend | None = None,
) -> dict:
    """Write at least ``pushes`` expert pushes (whole episodes) to ``out``; returns run stats
    (``generate.write_episodes``: ``out + ".partial"`` renamed when done, ``resume``
    continues it or extends a finished file)."""
    if pushes < 1:
        raise ValueError(f"pushes must be positive, got {pushes}")
    env_cfg = env_cfg or EnvConfig()
    data_cfg = data_cfg or ExpertDataConfig()
    if not env_cfg.grid.is_square:
        raise ValueError("expert data are recorded on a square workspace (rotation augmentation)")
    meta = expert_meta(env_cfg, data_cfg)
    specs = expert_specs(env_cfg.grid.shape)
    limit = MAX_EPISODES if max_episodes is None else min(max_episodes, MAX_EPISODES)
    return write_episodes(
        out, pushes, lambda path, again: EpisodeWriter(path, meta, specs, resume=again),
        lambda e: (e, env_cfg, data_cfg), expert_episode, workers, resume, progress, limit,
        backend, rows_name="pushes", unit="push",
    )  # fmt: skip


class ExpertDataset:
    """Reads an expert file whole and checks it (``ValueError`` if missing, truncated, not
    an expert file or holding NaN): arrays as attributes (``ds.field``, ``ds.start``), masks
    as bool. ``first_pushes``: only the first whole episodes holding at least that many
    pushes (the file a run asking for that many would have written: episodes come in seed
    order and the same settings give the same bytes)."""

    def __init__(self, path: str, first_pushes: int | None = None) -> None:
        if not os.path.exists(path):
            raise ValueError(f"no expert dataset at {path}")
        self.path = path
        self.meta, self.stats, self.n = check_episode_file(path, EXPERT_ARRAYS, "expert")
        if self.meta.get("kind") != "expert":
            raise ValueError(f"{path} is not an expert dataset (meta kind {self.meta.get('kind')})")
        self.grid = Grid.from_dict(self.meta["grid"])
        try:
            with h5py.File(path, "r") as f:
                arrays = {name: f[name][...] for name in EXPERT_ARRAYS}
        except OSError as e:
            raise ValueError(f"{path} is corrupt: {e}") from e
        for name in ("field", "start", "end", "vertices"):
            if not np.isfinite(arrays[name].sum(dtype=np.float64)):
                raise ValueError(f"{path} is corrupt: {name} has NaN or inf")
        for name in ("goal_mask", "obstacle_mask"):
            arrays[name] = arrays[name].astype(bool)
        if first_pushes is not None:
            if first_pushes < 1 or first_pushes > self.n:
                raise ValueError(f"first_pushes {first_pushes}: {path} holds {self.n} pushes")
            episode = arrays["episode"]
            self.n = int(np.searchsorted(episode, episode[first_pushes - 1], side="right"))
            arrays = {name: a[: self.n] for name, a in arrays.items()}
        self.arrays = arrays

    def __len__(self) -> int:
        return self.n

    def __getattr__(self, name: str) -> np.ndarray:
        if name in EXPERT_ARRAYS and "arrays" in self.__dict__:
            return self.arrays[name]
        raise AttributeError(name)

    def split_by_episode(self, val_fraction: float, seed: int = 0):
        """Row indices ``(train, val)``, whole episodes (scenes) to one side."""
        return split_episodes(self.arrays["episode"], val_fraction, seed)
