"""Gymnasium-style pile-pushing environment on pybullet: one ``step`` is one push.

    env = PileEnv(EnvConfig())
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(waypoints)   # waypoints [T, 3]

The world is rebuilt on every reset (with ``deterministicOverlappingPairs``), which makes the
same seed give bit-identical observations; pybullet's saveState/restoreState does not.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from .. import metrics, scene
from ..grid import Grid
from ..scene import DEFAULT_FRICTION, DEFAULT_MASS, DEFAULT_SIZES
from . import bodies
from .camera import TopDownCamera
from .rgbd_camera import RGBDCamera, object_perception

CONSTRAINT_ERP = 0.25  # pybullet's fraction of a constraint's error corrected per step
OBSERVATIONS = ("segmentation", "camera")


@dataclass
class EnvConfig:
    """Scene, pusher and physics parameters. ``object_size`` None = the kind's default
    (cube edge 1 cm, octahedron tip-to-tip 6 mm, disk diameter 8 cm, bean length 8 mm);
    ``mass`` is an object's of that size. ``size_range`` (lo, hi) m draws each object's size
    uniformly at every drop (``bodies.SIZE_BINS`` distinct sizes), its mass scaling with
    the volume."""

    grid: Grid = field(default_factory=Grid)
    objects: str = "cubes"
    num_objects: int = 50
    object_size: float | None = None
    size_range: tuple[float, float] | None = None
    mass: float = DEFAULT_MASS
    friction: float = DEFAULT_FRICTION
    pile_center: tuple[float, float] = (0.5, 0.0)
    pile_spread: float = 0.04  # radius (m) of the disc the pile is dropped into
    pusher_length: float = 0.05
    pusher_thickness: float = 0.01
    push_speed: float = 0.1  # m/s along the path; blade tips turn no faster than this
    lower_height: float = 0.03  # the pusher is lowered in / lifted out over this height
    lower_speed: float = 0.3
    goals: list[dict] = field(default_factory=list)  # {"center": (x, y), "half_size": (hx, hy)}
    obstacles: list[dict] = field(default_factory=list)  # see bodies.add_obstacle
    max_pushes: int = 10
    time_step: float = 1.0 / 240.0
    solver_iterations: int = 10
    settle_time: float = 1.0  # max seconds of settling after the pile is dropped
    settle_speed: float = 0.005  # settled once no object moves faster (m/s)
    # after each push's lift, step on until every object rests (at most settle_time), so the
    # field observed is of a scene at rest, as a camera sees it once the arm is out of view
    settle_after_push: bool = False
    # the lateral friction of every body while the pile is dropped and settles (None:
    # ``friction``); ``friction`` applies from then on, so a pile is formed alike on any table
    drop_friction: float | None = None
    supersample: int = 4
    block_tolerance: float = 0.003  # pusher this far (m) behind its target = blocked
    # "segmentation": the top-down render (ground truth); "camera": the field perceived in
    # the RGB-D camera's image (sim/rgbd_camera.py); costs and success stay true either way
    observation: str = "segmentation"

    def __post_init__(self) -> None:
        if self.objects not in DEFAULT_SIZES:
            raise ValueError(
                f"objects must be one of {sorted(DEFAULT_SIZES)}, got {self.objects!r}"
            )
        if self.object_size is None:
            self.object_size = DEFAULT_SIZES[self.objects]
        if self.observation not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {OBSERVATIONS}, got {self.observation!r}")
        for name in ("object_size", "mass", "pusher_length", "pusher_thickness", "push_speed"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"EnvConfig.{name} must be a positive finite number, got {v}")
        if self.size_range is not None:
            try:
                lo, hi = (float(v) for v in self.size_range)
            except (TypeError, ValueError):
                raise ValueError(f"size_range must be (lo, hi) m, got {self.size_range!r}") from None
            if not (math.isfinite(hi) and 0 < lo <= hi):
                raise ValueError(f"size_range must hold 0 < lo <= hi, finite, got {self.size_range!r}")
            self.size_range = (lo, hi)
        if int(self.num_objects) != self.num_objects or self.num_objects < 1:
            raise ValueError(f"num_objects must be a positive integer, got {self.num_objects}")
        if not (self.friction >= 0 and self.pile_spread >= 0):
            raise ValueError("friction and pile_spread must be non-negative")
        if self.drop_friction is not None and not self.drop_friction >= 0:
            raise ValueError(f"drop_friction must be non-negative, got {self.drop_friction}")
        self.pile_center = (float(self.pile_center[0]), float(self.pile_center[1]))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["grid"] = self.grid.to_dict()
        return d

    @property
    def largest_size(self) -> float:
        """The largest object's size (m): what clearances and reaches must allow for."""
        return max(self.object_size, self.size_range[1] if self.size_range else 0.0)


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def yaw_of(quaternion) -> float:
    x, y, z, w = quaternion
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def segment_steps(a: np.ndarray, b: np.ndarray, speed: float, half_length: float, dt: float) -> int:
    """Physics steps to move from pose a to b: centre and blade tips at most ``speed``."""
    travel = max(
        float(np.hypot(*(b[:2] - a[:2]))), abs(float(wrap_angle(b[2] - a[2]))) * half_length
    )
    return max(1, math.ceil(travel / (speed * dt)))


class PileEnv:
    """Pile of objects on a table pushed by a flat blade; observation = density field (the
    segmentation render, or the RGB-D camera's perceived field)."""

    def __init__(self, config: EnvConfig | None = None) -> None:
        self.config = config or EnvConfig()
        self.grid = self.config.grid
        self.camera = TopDownCamera(self.grid, self.config.supersample)
        self.rgbd = RGBDCamera(self.grid) if self.config.observation == "camera" else None
        self.client = bodies.connect()
        self.bodies: bodies.SceneBodies | None = None
        self.rng = np.random.default_rng()
        self.object_sizes = np.zeros(0)
        self.goals: list[dict] = []
        self.obstacles: list[dict] = []
        self.num_pushes = 0
        self.sim_steps = 0

    # ---- lifecycle -----------------------------------------------------------------------

    def close(self) -> None:
        if self.client is not None:
            self.client.disconnect()
            self.client = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass

    def reset(self, seed: int | None = None, options: dict | None = None):
        """Rebuild the world and drop a new pile (or restore ``options["object_states"]``,
        ``[K, 7]`` positions + quaternions). Options may also override ``pile_center``,
        ``goals`` and ``obstacles``. Returns ``(obs, info)``."""
        cfg = self.config
        options = dict(options or {})
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.goals = [scene.check_goal(g, self.grid) for g in options.get("goals", cfg.goals)]
        self.obstacles = [dict(o) for o in options.get("obstacles", cfg.obstacles)]
        states = options.get("object_states")
        c = self.client
        bodies.configure_world(c, cfg.time_step, cfg.solver_iterations)
        # a pile dropped at another friction than the table's (a restored one is not dropped)
        dropping = states is None and cfg.drop_friction not in (None, cfg.friction)
        friction = cfg.drop_friction if dropping else cfg.friction
        table = bodies.add_table(c, friction, self.grid.center, self.grid.sides)
        if states is not None:
            states = np.asarray(states, dtype=np.float64)
            if states.ndim != 2 or states.shape[1] != 7 or not np.isfinite(states).all():
                raise ValueError(
                    f"object_states must be finite [K, 7] (xyz + quaternion), got {states.shape}"
                )
            pos, orn = states[:, :3], states[:, 3:]
            sizes = options.get("object_sizes")
            if sizes is None:  # one size for all, or the sizes of the last drop
                sizes = self.object_sizes if cfg.size_range else [cfg.object_size] * len(states)
            sizes = np.asarray(sizes, dtype=np.float64)
            if sizes.shape != (len(states),):
                raise ValueError(
                    f"object_sizes must give one size per object ({len(states)}), got "
                    f"{sizes.shape}; a restored scene of drawn sizes needs them"
                )
        else:
            center = options.get("pile_center", cfg.pile_center)
            sizes = self._draw_sizes()
            pos, orn = self._drop_positions(np.asarray(center, dtype=np.float64), sizes)
        self.object_sizes = sizes
        masses = cfg.mass * (sizes / cfg.object_size) ** 3
        objects = bodies.add_objects(c, cfg.objects, sizes, masses, friction, pos, orn)
        obstacles = [bodies.add_obstacle(c, o) for o in self.obstacles]
        for g in self.goals:
            bodies.add_goal_marker(c, g)
        high = bodies.pusher_center_z() + cfg.lower_height + 0.05
        pusher, cid = bodies.add_pusher(
            c, cfg.pusher_length, cfg.pusher_thickness, cfg.friction, high
        )
        # park the pusher far outside the workspace while the pile settles
        self._park = np.array([self.grid.x_min - 0.3, self.grid.center[1], high])
        c.resetBasePositionAndOrientation(pusher, self._park.tolist(), [0, 0, 0, 1])
        c.changeConstraint(cid, self._park.tolist(), maxForce=bodies.PUSHER_MAX_FORCE)
        self.bodies = bodies.SceneBodies(table, objects, pusher, cid, obstacles)
        self.sim_steps = 0
        if states is None:
            self._settle()
        if dropping:  # the table's own friction from here (the pusher has it already)
            for body in (table, *objects):
                c.changeDynamics(body, -1, lateralFriction=cfg.friction)
            self._settle()
        self.num_pushes = 0
        self._masks()
        truth = self.true_field()
        obs = truth if self.rgbd is None else self._perceive()
        self._goal_distance = self._goal_distance_pixels() if self.goals else None
        self._cost0 = self._cost(truth)
        self._last_cost = self._cost0
        info = self._info(truth)
        return obs, info

    def _draw_sizes(self) -> np.ndarray:
        """Each object's size: ``object_size``, or drawn in ``size_range`` and binned."""
        cfg = self.config
        if cfg.size_range is None:
            return np.full(cfg.num_objects, float(cfg.object_size))
        lo, hi = cfg.size_range
        return bodies.size_bins(self.rng.uniform(lo, hi, size=cfg.num_objects), lo, hi)

    def _drop_positions(
        self, center: np.ndarray, sizes: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Random clump: xy uniform in a disc, objects stacked in layers where they overlap."""
        cfg = self.config
        k = cfg.num_objects
        r = cfg.pile_spread * np.sqrt(self.rng.uniform(size=k))
        phi = self.rng.uniform(0, 2 * np.pi, size=k)
        xy = center + np.stack([r * np.cos(phi), r * np.sin(phi)], axis=1)
        h = np.array([bodies.object_half_height(cfg.objects, s) for s in sizes])
        z = np.empty(k)
        clear = sizes.max() * math.sqrt(2) * 1.05
        for i in range(k):
            below = np.hypot(*(xy[:i] - xy[i]).T) < clear if i else np.zeros(0, bool)
            if not below.any():
                z[i] = h[i] + 0.001
            else:  # on the highest one below, clear of it
                z[i] = (z[:i][below] + (h[:i][below] + h[i])).max() + 0.002
        yaw = self.rng.uniform(-np.pi, np.pi, size=k)
        orn = np.stack([np.zeros(k), np.zeros(k), np.sin(yaw / 2), np.cos(yaw / 2)], axis=1)
        return np.concatenate([xy, z[:, None]], axis=1), orn

    def _settle(self) -> None:
        cfg = self.config
        max_steps = int(cfg.settle_time / cfg.time_step)
        for s in range(max_steps):
            self._physics_step()
            if s % 24 == 23 and self._max_speed() < cfg.settle_speed:
                break

    def _come_to_rest(self) -> None:
        """Step until no object moves faster than ``settle_speed`` (none if none does)."""
        cfg = self.config
        for _ in range(int(cfg.settle_time / cfg.time_step)):
            if self._max_speed() < cfg.settle_speed:
                break
            self._physics_step()

    def _max_speed(self) -> float:
        c = self.client
        return max(np.linalg.norm(c.getBaseVelocity(b)[0]) for b in self.bodies.objects)

    def _physics_step(self) -> None:
        self.client.stepSimulation()
        self.sim_steps += 1

    # ---- observation ----------------------------------------------------------------------

    def observe(self) -> np.ndarray:
        """The observation ``[H, W]`` float32: ``true_field()``, or with ``observation=
        "camera"`` the density field perceived in the RGB-D camera's image."""
        return self.true_field() if self.rgbd is None else self._perceive()

    def _perceive(self) -> np.ndarray:
        cfg = self.config
        top = bodies.object_top_height(cfg.objects, cfg.object_size)
        return self.rgbd.perceive(self.client, **object_perception(top))

    def true_field(self) -> np.ndarray:
        """Density field ``[H, W]`` float32 of the objects seen from above (the segmentation
        render: ground truth)."""
        c = self.client
        xy = [c.getBasePositionAndOrientation(b)[0][:2] for b in self.bodies.objects]
        # half the space diagonal bounds every supported shape's reach from its centre
        reach = 0.87 * self.config.largest_size
        return self.camera.density(c, self.bodies.objects, np.asarray(xy), reach)

    def object_states(self) -> np.ndarray:
        """``[K, 7]`` float64 positions + quaternions (enough to rebuild the scene)."""
        c = self.client
        return np.array(
            [[*p, *q] for p, q in (c.getBasePositionAndOrientation(b) for b in self.bodies.objects)]
        )

    def object_poses(self) -> np.ndarray:
        """``[K, 3]`` float64 planar poses (x, y, yaw)."""
        st = self.object_states()
        return np.array([[s[0], s[1], yaw_of(s[3:])] for s in st]).reshape(-1, 3)

    def pusher_pose(self) -> np.ndarray:
        p, q = self.client.getBasePositionAndOrientation(self.bodies.pusher)
        return np.array([p[0], p[1], yaw_of(q)])

    def _masks(self) -> None:
        self.goal_masks = scene.goal_masks(self.goals, self.grid)
        self.goal_mask = self.goal_masks.any(axis=0)
        self.obstacle_mask = scene.obstacle_mask(self.obstacles, self.grid)

    def _goal_distance_pixels(self) -> np.ndarray:
        """EDF of the goal zones in pixels (the evaluation cost's weights)."""
        import torch

        from ..fields.costs import goal_distance_pixels

        edf, _ = goal_distance_pixels(torch.from_numpy(self.goal_mask), self.grid, torch.float64)
        return edf.numpy()

    def _cost(self, obs: np.ndarray) -> float:
        if self._goal_distance is None:
            return float("nan")
        return metrics.field_cost(obs, self._goal_distance)

    def _info(self, truth: np.ndarray) -> dict:
        poses = self.object_poses()
        cost = self._cost(truth)
        return {
            "true_field": truth,
            "object_poses": poses,
            "object_states": self.object_states(),
            "object_sizes": self.object_sizes.copy(),
            "goal_mask": self.goal_mask,
            "goal_masks": self.goal_masks,
            "goals": [dict(g) for g in self.goals],
            "obstacle_mask": self.obstacle_mask,
            "success": metrics.success("gather", poses[:, :2], self.goals, self.grid)
            if self.goals
            else float("nan"),
            "cost": cost,
            "normalized_cost": cost / self._cost0
            if self._cost0 and self._cost0 > 0
            else float("nan"),
            "blocked": False,
            "num_pushes": self.num_pushes,
        }

    # ---- acting ---------------------------------------------------------------------------

    def check_waypoints(self, waypoints) -> np.ndarray:
        """Validated ``[T, 3]`` float64 copy of a push (numpy or torch)."""
        if hasattr(waypoints, "detach"):
            waypoints = waypoints.detach().cpu().numpy()
        w = np.array(waypoints, dtype=np.float64)
        if w.ndim != 2 or w.shape[1] != 3:
            raise ValueError(f"waypoints must have shape [T, 3] (x, y, yaw), got {w.shape}")
        if len(w) == 0:
            raise ValueError("waypoints is empty: a push needs at least one pose")
        if not np.isfinite(w).all():
            raise ValueError("waypoints contain NaN or inf")
        outside = ~self.grid.contains(w[:, :2])
        if outside.any():
            k = int(np.argmax(outside))
            raise ValueError(
                f"waypoint {k} at ({w[k, 0]:.3f}, {w[k, 1]:.3f}) lies outside the workspace "
                f"x∈[{self.grid.x_min}, {self.grid.x_max}], y∈[{self.grid.y_min}, {self.grid.y_max}]"
            )
        return w

    def _drive(self, target_xyz: np.ndarray, yaw: float) -> float:
        """Step once towards the desired pose; returns the planar tracking error (m).

        The fixed constraint closes only ``CONSTRAINT_ERP`` of the gap per step (measured:
        a target moving at 0.1 m/s is trailed by 1.67 mm), so the constraint is aimed at
        ``pose + gap / ERP``; that leaves ~0.1 mm. Contacts still stop the body."""
        c, b = self.client, self.bodies
        pos, quat = c.getBasePositionAndOrientation(b.pusher)
        pos = np.asarray(pos)
        aim = pos + (np.asarray(target_xyz) - pos) / CONSTRAINT_ERP
        cur_yaw = yaw_of(quat)
        aim_yaw = cur_yaw + float(wrap_angle(yaw - cur_yaw)) / CONSTRAINT_ERP
        c.changeConstraint(
            b.pusher_constraint,
            aim.tolist(),
            jointChildFrameOrientation=c.getQuaternionFromEuler([0, 0, aim_yaw]),
            maxForce=bodies.PUSHER_MAX_FORCE,
        )
        self._physics_step()
        p = c.getBasePositionAndOrientation(b.pusher)[0]
        return float(np.hypot(p[0] - target_xyz[0], p[1] - target_xyz[1]))

    def _vertical(self, pose: np.ndarray, z_from: float, z_to: float) -> None:
        n = max(
            1, math.ceil(abs(z_to - z_from) / (self.config.lower_speed * self.config.time_step))
        )
        for k in range(1, n + 1):
            z = z_from + (z_to - z_from) * k / n
            self._drive(np.array([pose[0], pose[1], z]), pose[2])

    def step(self, waypoints):
        """Execute one push along ``waypoints [T, 3]``: lower in at the first pose, move
        linearly between poses at ``push_speed``, lift out. Stops early if blocked."""
        if self.bodies is None:
            raise ValueError("call reset() before step()")
        w = self.check_waypoints(waypoints)
        cfg, c, b = self.config, self.client, self.bodies
        z_low = bodies.pusher_center_z()
        z_high = z_low + cfg.lower_height
        start = w[0]
        # teleport above the first pose (nothing is up there), then lower in
        orn = c.getQuaternionFromEuler([0, 0, start[2]])
        c.resetBasePositionAndOrientation(b.pusher, [start[0], start[1], z_high], orn)
        c.resetBaseVelocity(b.pusher, [0, 0, 0], [0, 0, 0])
        self._vertical(start, z_high, z_low)
        fields = [self.true_field()]  # ground truth at every waypoint, whatever is observed
        reached = [self.pusher_pose()]
        object_poses = [self.object_poses()]
        blocked = False
        half = cfg.pusher_length / 2
        for a, nxt in zip(w[:-1], w[1:], strict=True):
            if not blocked:
                n = segment_steps(a, nxt, cfg.push_speed, half, cfg.time_step)
                dyaw = float(wrap_angle(nxt[2] - a[2]))
                for k in range(1, n + 1):
                    t = k / n
                    xy = a[:2] + (nxt[:2] - a[:2]) * t
                    if (
                        self._drive(np.array([xy[0], xy[1], z_low]), a[2] + dyaw * t)
                        > cfg.block_tolerance
                    ):
                        blocked = True
                        break
                if blocked:
                    # hold where it stopped so it does not keep ramming the obstacle
                    here = self.pusher_pose()
                    self._drive(np.array([here[0], here[1], z_low]), here[2])
                fields.append(self.true_field())
            else:
                fields.append(fields[-1])
            reached.append(self.pusher_pose())
            object_poses.append(self.object_poses())
        last = self.pusher_pose()
        self._vertical(last, z_low, z_high)
        park = self._park
        c.resetBasePositionAndOrientation(b.pusher, park.tolist(), [0, 0, 0, 1])
        c.changeConstraint(b.pusher_constraint, park.tolist(), maxForce=bodies.PUSHER_MAX_FORCE)
        if cfg.settle_after_push:
            self._come_to_rest()
        self.num_pushes += 1
        truth = self.true_field()
        obs = truth if self.rgbd is None else self._perceive()
        info = self._info(truth)
        prev = self._last_cost
        info.update(
            blocked=blocked,
            fields=np.stack(fields),
            reached=np.stack(reached),
            waypoint_object_poses=np.stack(object_poses),
        )
        reward = 0.0 if not self.goals else float(prev - info["cost"])
        self._last_cost = info["cost"]
        terminated = bool(self.goals) and info["success"] == 1.0
        truncated = self.num_pushes >= cfg.max_pushes
        return obs, reward, terminated, truncated, info
