"""Random-push dataset generation: pushes that go through the pile, faults dropped.

Every episode ``e`` (one scene reset) is one task seeded from ``(seed, e)`` alone, and the
calling process alone writes finished episodes in index order, so the file's bytes depend
only on the seed and the settings, not on the backend (``nfd_taichi.distributed``: this
process, local processes or Ray), the worker count or interruptions (``resume``).
"""

from __future__ import annotations

import math
import os
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..distributed import Backend, LocalBackend
from ..locking import hold_lock
from ..sim.env import EnvConfig, PileEnv
from .physics import PHYSICS_COLUMNS, PhysicsRanges, physics_vector


@dataclass
class PushConfig:
    """Random pushes; lengths in metres."""

    waypoint_spacing: float = 0.015
    pushes_per_episode: int = 5
    curved_fraction: float = 0.5
    length_range: tuple[float, float] = (0.06, 0.20)
    behind_range: tuple[float, float] = (0.02, 0.06)  # start this far behind a pile object
    bend: float = 0.4  # Bezier control points off the chord by up to bend × length
    pile_center_margin: float = 0.1  # pile centres drawn this far inside the workspace
    max_deviation: float = 0.01  # a blocked pusher this far off its path is a fault
    # endgame scenes (where a gathering planner ends): the dropped pile with ``stragglers``
    # of its objects moved ``straggler_distance`` m from its centre, each push aimed from
    # behind a straggler at the pile (its heading off by up to ``aim_spread`` rad)
    endgame: bool = False
    stragglers: tuple[int, int] = (2, 6)
    straggler_distance: tuple[float, float] = (0.06, 0.16)
    aim_spread: float = 0.35
    # this share of the episodes places an obstacle (a cylinder of radius
    # ``obstacle_size`` m or a yawed box of that half side) ``obstacle_gap`` m beyond the
    # pile's drop disc, in a random direction; pushes keep the blade off it
    obstacle_fraction: float = 0.0
    obstacle_size: tuple[float, float] = (0.015, 0.035)
    obstacle_gap: tuple[float, float] = (0.0, 0.06)


# PushConfig fields that only endgame data records in its meta, and only data with obstacles
ENDGAME_FIELDS = ("endgame", "stragglers", "straggler_distance", "aim_spread")
OBSTACLE_FIELDS = ("obstacle_fraction", "obstacle_size", "obstacle_gap")


@dataclass
class EpisodeResult:
    episode: int
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    pushes_kept: int = 0
    faults: Counter = field(default_factory=Counter)

    @property
    def rows(self) -> int:
        return len(next(iter(self.arrays.values()))) if self.arrays else 0

    @property
    def transitions(self) -> int:
        return self.rows


def episode_rng(seed: int, episode: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(episode)]))


# numpy's AVX-512 loops for pow and atan2 round differently from libm, which its loops call
# on other x86 CPUs; a last-bit change in a waypoint diverges the pile, so these call libm
_pow = np.vectorize(math.pow, otypes=[np.float64])
_atan2 = np.vectorize(math.atan2, otypes=[np.float64])


def bezier_points(control: np.ndarray, num: int) -> np.ndarray:
    """``[num, 2]`` points of the cubic Bezier with ``control [4, 2]`` (Bernstein form)."""
    u = np.linspace(0.0, 1.0, num)[:, None]
    basis = np.hstack([_pow(1 - u, 3.0), 3 * u * (1 - u) ** 2, 3 * u**2 * (1 - u), _pow(u, 3.0)])
    return basis @ control


def resample_path(points: np.ndarray, spacing: float) -> np.ndarray:
    """Poses ``[T, 3]`` every ``spacing`` metres of arc length along a dense polyline, yaw
    along the tangent (the blade faces where it goes)."""
    seg = np.hypot(*np.diff(points, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.arange(0.0, arc[-1] + 1e-9, spacing)
    xy = np.stack([np.interp(s, arc, points[:, k]) for k in range(2)], axis=1)
    tangent = np.gradient(points, arc, axis=0) if len(points) > 2 else np.diff(points, axis=0)
    tx = np.interp(s, arc[: len(tangent)], tangent[:, 0])
    ty = np.interp(s, arc[: len(tangent)], tangent[:, 1])
    return np.concatenate([xy, _atan2(ty, tx)[:, None]], axis=1)


def blade_clear(pose: np.ndarray, object_xy: np.ndarray, env_cfg: EnvConfig) -> bool:
    """Whether no object centre lies within an object size of the blade's footprint."""
    d = np.array([math.cos(pose[2]), math.sin(pose[2])])
    rel = object_xy - pose[:2]
    u, v = rel @ np.array([-d[1], d[0]]), rel @ d
    clear = env_cfg.largest_size
    hit = (np.abs(u) <= env_cfg.pusher_length / 2 + clear) & (
        np.abs(v) <= env_cfg.pusher_thickness / 2 + clear
    )
    return not hit.any()


def blade_hits(poses: np.ndarray, mask: np.ndarray, env_cfg: EnvConfig, margin: float = 0.005) -> bool:
    """Whether the blade at any of ``poses [T, 3]``, grown by ``margin`` m, covers a pixel of
    ``mask [H, W]`` (an obstacle): 9 × 3 points over its footprint, looked up in the mask."""
    grid = env_cfg.grid
    a = np.linspace(-0.5, 0.5, 9)[:, None] * (env_cfg.pusher_length + 2 * margin)
    b = np.linspace(-0.5, 0.5, 3)[None, :] * (env_cfg.pusher_thickness + 2 * margin)
    c, s_ = np.cos(poses[:, 2])[:, None, None], np.sin(poses[:, 2])[:, None, None]
    # blade frame: x along the push (thickness), y along the blade (length)
    x = poses[:, 0, None, None] + b * c - a * s_
    y = poses[:, 1, None, None] + b * s_ + a * c
    ij = np.floor(grid.world_to_pixel(np.stack([x, y], -1).reshape(-1, 2))).astype(np.int64)
    h, w = mask.shape
    inside = (ij[:, 0] >= 0) & (ij[:, 0] < h) & (ij[:, 1] >= 0) & (ij[:, 1] < w)
    return bool(mask[ij[inside, 0], ij[inside, 1]].any())


def sample_obstacle(
    rng: np.random.Generator, pile: np.ndarray, env_cfg: EnvConfig, push_cfg: PushConfig
) -> dict | None:
    """An obstacle ``push_cfg.obstacle_gap`` beyond the pile's drop disc, wholly inside the
    workspace (None if none fits in 20 draws): a cylinder or a yawed box."""
    for _ in range(20):
        size = float(rng.uniform(*push_cfg.obstacle_size))
        box = bool(rng.uniform() < 0.5)
        reach = size * (math.sqrt(2) if box else 1.0)
        r = env_cfg.pile_spread + reach + float(rng.uniform(*push_cfg.obstacle_gap))
        phi = float(rng.uniform(-np.pi, np.pi))
        at = pile + r * np.array([math.cos(phi), math.sin(phi)])
        if not env_cfg.grid.contains(at[None], margin=reach)[0]:
            continue
        centre = (float(at[0]), float(at[1]))
        if box:
            yaw = float(rng.uniform(-np.pi / 2, np.pi / 2))
            return {"shape": "box", "center": centre, "half_size": (size, size), "yaw": yaw,
                    "height": 0.1}  # fmt: skip
        return {"shape": "cylinder", "center": centre, "radius": size, "height": 0.1}
    return None


def sample_push(
    rng: np.random.Generator,
    object_xy: np.ndarray,
    env_cfg: EnvConfig,
    push_cfg: PushConfig,
    targets: np.ndarray | None = None,
    aim: np.ndarray | None = None,
    obstacle: np.ndarray | None = None,
) -> np.ndarray | None:
    """Waypoints ``[T, 3]`` of a random straight or curved push that starts in free space
    behind a random object (one of ``targets`` where given) and runs through it; with
    ``aim`` (a point), headed at it (off by up to ``push_cfg.aim_spread``) and as long as
    the way there, within ``length_range``; with ``obstacle`` (a mask ``[H, W]``), the blade
    never over it (``blade_hits``). None if no valid push was found."""
    grid = env_cfg.grid
    half_len = env_cfg.pusher_length / 2
    pool = object_xy if targets is None else targets
    inside = pool[grid.contains(pool, margin=half_len)]
    if len(inside) == 0:
        return None
    spacing = push_cfg.waypoint_spacing
    for _ in range(20):
        target = inside[rng.integers(len(inside))]
        if aim is None:
            theta = rng.uniform(-np.pi, np.pi)
        else:
            to = aim - target
            theta = _atan2(to[1], to[0]).item() + rng.uniform(-1, 1) * push_cfg.aim_spread
        d = np.array([math.cos(theta), math.sin(theta)])
        n = np.array([-d[1], d[0]])
        start = target - rng.uniform(*push_cfg.behind_range) * d
        length = rng.uniform(*push_cfg.length_range)
        if aim is not None:  # to the pile, give or take a few centimetres
            reach = float(np.hypot(*(aim - start))) + rng.uniform(-0.02, 0.02)
            length = float(np.clip(reach, *push_cfg.length_range))
        if rng.uniform() < push_cfg.curved_fraction:
            off = rng.uniform(-push_cfg.bend, push_cfg.bend, size=3) * length
            fracs = (1 / 3, 2 / 3, 1.0)
            control = np.stack(
                [start] + [start + d * length * f + n * o for f, o in zip(fracs, off, strict=True)]
            )
            dense = bezier_points(control, 256)
        else:
            dense = np.stack([start, start + d * length])
        poses = resample_path(dense, spacing)
        # back the start off along its heading until the blade can be lowered onto bare table
        for _back in range(10):
            if blade_clear(poses[0], object_xy, env_cfg):
                break
            h = poses[0, 2]
            lead = poses[0, :2] - spacing * np.array([math.cos(h), math.sin(h)])
            poses = np.concatenate([[[lead[0], lead[1], h]], poses])
        else:
            continue
        ok = grid.contains(poses[:, :2], margin=half_len)
        if not ok[0]:
            continue
        last = len(ok) if ok.all() else int(np.argmin(ok))  # cut where it leaves the workspace
        if last >= 3 and (obstacle is None or not blade_hits(poses[:last], obstacle, env_cfg)):
            return poses[:last]
    return None


def push_fault(info: dict, waypoints: np.ndarray, env: PileEnv, push_cfg: PushConfig) -> str | None:
    """Why a finished push must not be recorded, or None."""
    fields, poses = info["fields"], info["waypoint_object_poses"]
    if not (np.isfinite(fields).all() and np.isfinite(poses).all()):
        return "nan"
    # an object crossing a workspace side adds or takes mass the field cannot explain; one
    # that lay outside throughout (a slippery drop scatters some) changes nothing in it
    states = info["object_states"]
    inside = env.grid.contains(poses[..., :2])  # [T, K], at every waypoint
    after = env.grid.contains(states[:, :2]) & (states[:, 2] >= -0.005)
    if (inside != inside[0]).any() or (after != inside[0]).any():
        return "left_workspace"
    if info["blocked"]:
        dev = np.hypot(*(info["reached"][:, :2] - waypoints[:, :2]).T).max()
        if dev > push_cfg.max_deviation:
            return "blocked"
    return None


def scatter_stragglers(
    env: PileEnv, rng: np.random.Generator, center: np.ndarray, push_cfg: PushConfig
) -> dict:
    """Move ``push_cfg.stragglers`` random objects of the settled pile round ``center`` to
    ``straggler_distance`` from it (inside the workspace, upright at a random yaw), rebuild
    the scene from those states and return its ``info``."""
    from ..sim.bodies import object_half_height

    cfg = env.config
    states = env.object_states()
    lo, hi = push_cfg.stragglers
    k = min(int(rng.integers(lo, hi + 1)), len(states) - 1)
    margin = cfg.pusher_length / 2 + cfg.largest_size
    sizes = env.object_sizes
    for i in rng.choice(len(states), size=k, replace=False):
        for _ in range(50):
            r, phi = rng.uniform(*push_cfg.straggler_distance), rng.uniform(-np.pi, np.pi)
            xy = center + r * np.array([math.cos(phi), math.sin(phi)])
            if env.grid.contains(xy[None], margin=margin)[0]:
                break
        yaw = rng.uniform(-np.pi, np.pi)
        z = object_half_height(cfg.objects, float(sizes[i])) + 0.001
        states[i] = [xy[0], xy[1], z, 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]
    _, info = env.reset(options={"object_states": states, "obstacles": env.obstacles})
    return info


def stragglers_of(object_xy: np.ndarray, center: np.ndarray, push_cfg: PushConfig) -> np.ndarray:
    """The objects still apart from the pile at ``center``: farther than most of the nearest
    straggler distance (``straggler_distance[0]``, less a centimetre)."""
    far = np.hypot(*(object_xy - center).T) > push_cfg.straggler_distance[0] - 0.01
    return object_xy[far]


_ENV: PileEnv | None = None
_ENV_KEY: str | None = None


def _env_for(env_cfg: EnvConfig) -> PileEnv:
    """One env per process, reused across episodes (reset rebuilds the world anyway)."""
    global _ENV, _ENV_KEY
    key = repr(env_cfg)
    if _ENV is None or _ENV_KEY != key:
        if _ENV is not None:
            _ENV.close()
        _ENV, _ENV_KEY = PileEnv(env_cfg), key
    return _ENV


def generate_episode(
    episode: int, seed: int, env_cfg: EnvConfig, push_cfg: PushConfig,
    ranges: PhysicsRanges | None = None,
) -> EpisodeResult:  # fmt: skip
    """Reset a scene for ``episode`` and record its random pushes as transitions; with
    ``ranges`` the episode's physics is drawn first (rows carry it as ``physics``; object
    poses are not recorded, their count varying)."""
    rng = episode_rng(seed, episode)
    if ranges is not None:
        env_cfg = ranges.draw(rng, env_cfg)
    env = _env_for(env_cfg)
    grid = env_cfg.grid
    m = push_cfg.pile_center_margin
    center = (
        rng.uniform(grid.x_min + m, grid.x_max - m),
        rng.uniform(grid.y_min + m, grid.y_max - m),
    )
    pile = np.asarray(center, dtype=np.float64)
    options: dict = {"pile_center": center}
    if push_cfg.obstacle_fraction > 0 and rng.uniform() < push_cfg.obstacle_fraction:
        placed = sample_obstacle(rng, pile, env_cfg, push_cfg)
        options["obstacles"] = [placed] if placed else []
    _, info = env.reset(seed=int(rng.integers(2**31)), options=options)
    walls = info["obstacle_mask"] if info["obstacle_mask"].any() else None
    if push_cfg.endgame:
        info = scatter_stragglers(env, rng, pile, push_cfg)
    result = EpisodeResult(episode)
    chunks: list[dict[str, np.ndarray]] = []
    for p in range(push_cfg.pushes_per_episode):
        xy = info["object_poses"][:, :2]
        if push_cfg.endgame:
            apart = stragglers_of(xy, pile, push_cfg)
            if len(apart) == 0:  # all gathered: the scene is done
                break
            w = sample_push(rng, xy, env_cfg, push_cfg, apart, pile, walls)
        else:
            w = sample_push(rng, xy, env_cfg, push_cfg, obstacle=walls)
        if w is None:
            result.faults["no_push_found"] += 1
            break
        _, _, _, _, info = env.step(w)
        fault = push_fault(info, w, env, push_cfg)
        if fault is not None:
            result.faults[fault] += 1
            break  # the scene is suspect from here on: end the episode
        f, x, obj = info["fields"], info["reached"], info["waypoint_object_poses"]
        t = len(w) - 1
        if ranges is not None:
            obj = obj[:, :0]
        chunk = {
            "s_t": f[:-1],
            "s_t1": f[1:],
            "x_t": x[:-1],
            "x_t1": x[1:],
            "episode": np.full(t, episode),
            "push": np.full(t, episode * push_cfg.pushes_per_episode + p),
            "step": np.arange(t),
            "objects_t": obj[:-1],
            "objects_t1": obj[1:],
        }
        if ranges is not None:
            chunk["physics"] = np.repeat(physics_vector(env_cfg, env.object_sizes)[None], t, 0)
        if push_cfg.obstacle_fraction > 0:
            chunk["obstacle"] = np.repeat(info["obstacle_mask"][None].astype(np.uint8), t, 0)
        chunks.append(chunk)
        result.pushes_kept += 1
    if chunks:
        result.arrays = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}
    return result


def dataset_meta(
    env_cfg: EnvConfig, push_cfg: PushConfig, seed: int, ranges: PhysicsRanges | None = None
) -> dict:
    """The file's ``meta``: the settings the data depend on, not how the run was spread
    over processes (resume ignores a ``workers`` entry where a file has one). With
    ``ranges``: ``physics`` (the ranges and ``PHYSICS_COLUMNS``), and ``objects`` says the
    scene is drawn (no object poses: ``num_objects`` 0)."""
    meta = _meta(env_cfg, push_cfg, seed)
    if ranges is not None:
        meta["objects"] = {"kind": "drawn", "num_objects": 0}
        meta["physics"] = {"ranges": ranges.to_dict(), "columns": list(PHYSICS_COLUMNS)}
    return meta


def _meta(env_cfg: EnvConfig, push_cfg: PushConfig, seed: int) -> dict:
    import pybullet

    return {
        "grid": env_cfg.grid.to_dict(),
        "pusher": {
            "length": env_cfg.pusher_length,
            "thickness": env_cfg.pusher_thickness,
            "speed": env_cfg.push_speed,
            "waypoint_spacing": push_cfg.waypoint_spacing,
        },
        "objects": {
            "kind": env_cfg.objects,
            "num_objects": env_cfg.num_objects,
            "size": env_cfg.object_size,
            **({"size_range": list(env_cfg.size_range)} if env_cfg.size_range else {}),
            "mass": env_cfg.mass,
            "friction": env_cfg.friction,
            # the pile's friction while it forms, where it is not the table's
            **({"drop_friction": env_cfg.drop_friction} if env_cfg.drop_friction is not None else {}),
        },
        "sim": {
            "engine": "pybullet",
            "api_version": pybullet.getAPIVersion(),
            "time_step": env_cfg.time_step,
            "solver_iterations": env_cfg.solver_iterations,
            "supersample": env_cfg.supersample,
            "pile_spread": env_cfg.pile_spread,
            "settle_time": env_cfg.settle_time,
        },
        "pushes": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(push_cfg).items()
                   if (push_cfg.endgame or k not in ENDGAME_FIELDS)
                   and (push_cfg.obstacle_fraction > 0 or k not in OBSTACLE_FIELDS)},  # older files stay resumable
        "seed": int(seed),
    }


def generate_dataset(
    out: str,
    transitions: int,
    seed: int = 0,
    workers: int = 1,
    resume: bool = False,
    env_cfg: EnvConfig | None = None,
    push_cfg: PushConfig | None = None,
    progress: bool = True,
    max_episodes: int | None = None,
    backend: Backend | None = None,
    ranges: PhysicsRanges | None = None,
) -> dict:
    """Write at least ``transitions`` rows (whole episodes) to ``out``; returns run stats.

    Writes into ``out + ".partial"`` and renames it to ``out`` when done; ``resume`` continues
    a partial file (or extends a finished one), whichever backend wrote it. Episodes run on
    ``backend`` (None: ``LocalBackend(workers)``); ``ranges`` draws each episode's physics
    (``data.physics``)."""
    from .dataset import TransitionWriter

    if transitions < 1:
        raise ValueError(f"transitions must be positive, got {transitions}")
    env_cfg = env_cfg or EnvConfig()
    push_cfg = push_cfg or PushConfig()
    meta = dataset_meta(env_cfg, push_cfg, seed, ranges)
    return write_episodes(
        out, transitions, lambda path, resume_: TransitionWriter(path, meta, resume=resume_),
        lambda e: (e, seed, env_cfg, push_cfg, ranges), generate_episode, workers, resume,
        progress, max_episodes, backend,
    )  # fmt: skip


def write_episodes(
    out: str,
    rows_wanted: int,
    make_writer: Callable,
    task_args: Callable[[int], tuple],
    run: Callable,
    workers: int = 1,
    resume: bool = False,
    progress: bool = True,
    max_episodes: int | None = None,
    backend: Backend | None = None,
    rows_name: str = "transitions",
    unit: str = "tr",
) -> dict:
    """The episode loop every dataset shares: episodes ``run(*task_args(e))`` (each an
    ``EpisodeResult``, seeded from its index alone) on ``backend``, appended in index order
    to ``make_writer(out + ".partial", resume)`` (an ``EpisodeWriter``) until at least
    ``rows_wanted`` rows, then renamed to ``out``. ``resume`` continues a partial file (or
    extends a finished one); the same settings give the same bytes whatever the backend or
    interruptions. The stats name the rows ``rows_name``; the progress bar counts ``unit``.
    One run writes ``out`` at a time (an advisory lock, ``out + ".lock"`` while it runs):
    another raises ``locking.InUse``."""
    if workers < 1:
        raise ValueError(f"workers must be positive, got {workers}")
    partial = out + ".partial"
    if not resume and (os.path.exists(out) or os.path.exists(partial)):
        raise ValueError(f"{out} (or its .partial) exists: pass resume=True/--resume or remove it")
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with hold_lock(out + ".lock", f"dataset {out}"):  # one run writes a dataset at a time
        if not resume and (os.path.exists(out) or os.path.exists(partial)):  # started meanwhile
            raise ValueError(f"{out} (or its .partial) exists: pass resume=True/--resume")
        reopened = resume and os.path.exists(out) and not os.path.exists(partial)
        if reopened:  # a finished file grows as a partial one
            os.replace(out, partial)
        try:
            writer = make_writer(partial, resume)
        except BaseException:
            if reopened and os.path.exists(partial):  # refused: the file goes back as it was
                os.replace(partial, out)
            raise
        return _write_held(out, partial, rows_wanted, writer, task_args, run, workers, progress,
                           max_episodes, backend, rows_name, unit)  # fmt: skip


def _write_held(out, partial, rows_wanted, writer, task_args, run, workers, progress,
                max_episodes, backend, rows_name, unit) -> dict:  # fmt: skip
    from tqdm import tqdm

    backend = backend if backend is not None else LocalBackend(workers)
    faults: Counter = Counter()
    start_rows, first = writer.rows, writer.next_episode
    t0 = time.time()
    bar = tqdm(total=rows_wanted, initial=min(start_rows, rows_wanted), disable=not progress,
               unit=unit, smoothing=0.05)  # fmt: skip
    rows, episode = start_rows, first
    results = None
    try:
        if rows < rows_wanted:
            limit = max_episodes if max_episodes is not None else 10**9
            tasks = (task_args(e) for e in range(first, limit))
            results = backend.imap(run, tasks)
            for res in results:
                writer.append_episode(
                    res.episode, res.arrays, res.pushes_kept, sum(res.faults.values())
                )
                faults.update(res.faults)
                rows += res.rows
                episode = res.episode + 1
                bar.update(min(rows, rows_wanted) - bar.n)
                bar.set_postfix(episodes=episode, dropped=sum(faults.values()))
                if rows >= rows_wanted:
                    break
    finally:
        bar.close()
        if results is not None:
            results.close()  # stops the workers; episodes past the last one written are dropped
    elapsed = time.time() - t0
    table = writer.done_table()
    # only counts go into the file, so the same seed gives the same bytes
    stats = {
        rows_name: rows,
        "episodes": episode,
        "pushes_kept": int(table[:, 2].sum()),
        "pushes_dropped": int(table[:, 3].sum()),
    }
    writer.finish(stats)
    os.replace(partial, out)
    return {
        **stats,
        "faults_this_run": dict(faults),
        f"new_{rows_name}": rows - start_rows,
        "seconds_this_run": round(elapsed, 1),
        f"{rows_name}_per_s": round((rows - start_rows) / max(elapsed, 1e-9), 2),
    }


def ensure_dataset(
    path: str | Path, transitions: int = 300, seed: int = 0, progress: bool = True
) -> str:
    """A small random-push dataset at ``path`` made with pybullet unless it is already there
    (a killed run resumes), so the analysis works on a fresh install."""
    path = str(path)
    if not os.path.exists(path):
        generate_dataset(
            path,
            transitions,
            seed=seed,
            resume=os.path.exists(path + ".partial"),
            progress=progress,
        )
    return path
