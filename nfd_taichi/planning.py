"""Push planners through the learned field dynamics, and the closed pushing loop.

Planners (paper §3.4, Tables 2 and 4):

- ``rs``: random shooting of straight pushes — forward passes only (NFD-RS);
- ``opt``: Adam on the start/end points of straight pushes (NFD-Opt);
- ``curve``: Adam on the control points of cubic Bezier pushes (NFD-Curve).

All planners draw ``samples`` random pushes that start behind mass (a pixel drawn where mass
still has to move, the start backed off from it against the direction towards the goal onto
bare table), so that the pusher touches the pile and the gradient is rarely zero.
``opt``/``curve`` then refine the ``refine`` best of those (all of them when
``refine >= samples``, as in the paper) for ``iters`` Adam steps on the objective of
``Task.plan_cost`` through ``model.rollout``, less the model's drift (its rollout with no
pusher, ``NFDModel.drift``: nothing moves without contact, so that change is model error, and
late in an episode it outweighs the effect of pushing a few stragglers). After every step the
control points are projected back into the workspace (so the curve, inside their convex hull,
is too) and the push length into ``[min_length, max_length]``. The best sample seen over all
iterations is returned, preferring pushes whose blade never overlaps an obstacle, is lowered
in on bare table, and meets mass that is still outside the goals.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch

from .tasks import Task, Weights
from .trajectory import DEFAULT_SPACING, CurveBasis, bezier_basis, path_length

PLANNERS = ("rs", "opt", "curve")
FEASIBLE_OVERLAP = 0.5  # pixels of blade over an obstacle (or mass, at the start) still "clear"


@dataclass(frozen=True)
class PlannerConfig:
    """Planner choice and budget. Lengths in metres; ``lr`` is Adam's step in metres.

    The defaults fit a ~10 s budget per push on a 2-core CPU (see the README): rs scores 256
    draws (forward only); opt/curve score 128 and refine the best 16 for 6 Adam steps. ``num_points``
    waypoints (16 steps) over pushes of 12-24 cm keep the waypoint spacing at 0.75-1.5 cm, inside
    the training pushes' range (6-20 cm long, resampled every 1.5 cm of arc, with a shorter
    last step); the model rolls out step by step, so a push longer than any training push
    is still a chain of steps it was trained on. A second group of 5-step pushes
    (``short_points``) nudges in objects left just outside a goal.
    """

    planner: str = "opt"
    samples: int | None = None  # None: 256 for rs (forward only, as the paper), 128 otherwise
    refine: int = 16
    iters: int = 6
    lr: float = 0.01
    num_points: int = 17
    min_length: float = 0.12
    max_length: float = 0.24
    degree: int = 3
    chunk: int = 64
    seed: int = 0
    # subtract the model's no-pusher drift (``NFDModel.drift``) from every rollout: over a
    # 12-step push it changes the field by ~10 pixels of mass even where nothing is touched,
    # which otherwise outweighs the effect of pushing a few stragglers
    drift_correction: bool = True
    # a second group of short pushes with this many waypoints at the same spacing (0: off),
    # scoring samples // 2 draws and refining refine // 2 of them: nudges for objects just
    # outside a goal, at the training pushes' spacing (unlike shorter spacing); the long
    # pushes finish the bulk sooner and leave pushes for these (see the README)
    short_points: int = 6
    # how far (m) waypoints stay inside the workspace sides (None: half the blade length, as
    # the training pushes' centres). 8 mm lets a blade held parallel to a side (1 cm thick)
    # get behind objects lying against it; the env only needs the blade centre inside, and
    # half a blade kept a quarter of the leftover objects out of reach (see the README)
    edge_margin: float | None = 0.008

    def __post_init__(self) -> None:
        if self.planner not in PLANNERS:
            raise ValueError(f"unknown planner {self.planner!r}: expected one of {PLANNERS}")
        if self.samples is None:
            object.__setattr__(self, "samples", 256 if self.planner == "rs" else 128)
        for name in ("samples", "refine", "num_points", "degree", "chunk"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ValueError(f"PlannerConfig.{name} must be a positive integer, got {v}")
        if int(self.iters) != self.iters or self.iters < 0:
            raise ValueError(
                f"PlannerConfig.iters must be a non-negative integer, got {self.iters}"
            )
        if self.num_points < 2:
            raise ValueError(f"a push needs at least 2 waypoints, got num_points={self.num_points}")
        if int(self.short_points) != self.short_points or not (
            self.short_points == 0 or 2 <= self.short_points < self.num_points
        ):
            raise ValueError(
                f"PlannerConfig.short_points must be 0 (off) or in [2, num_points), got "
                f"{self.short_points} with num_points={self.num_points}"
            )
        if self.edge_margin is not None and not (0 <= self.edge_margin < 0.5):
            raise ValueError(
                f"PlannerConfig.edge_margin must be None or in [0, 0.5) m, got {self.edge_margin}"
            )
        if not (0 < self.min_length <= self.max_length) or not (self.lr > 0):
            raise ValueError(
                "need 0 < min_length <= max_length and lr > 0, got "
                f"{self.min_length}, {self.max_length}, {self.lr}"
            )

    def short_group(self) -> PlannerConfig | None:
        """The config of the short-push group (same spacing range, half the budget)."""
        if not self.short_points:
            return None
        f = (self.short_points - 1) / (self.num_points - 1)
        return replace(
            self,
            num_points=self.short_points,
            short_points=0,
            samples=max(1, self.samples // 2),
            refine=max(1, self.refine // 2),
            min_length=self.min_length * f,
            max_length=self.max_length * f,
        )

    @property
    def spacing_range(self) -> tuple[float, float]:
        """Waypoint spacing (m) of the shortest and longest straight push allowed."""
        steps = self.num_points - 1
        return self.min_length / steps, self.max_length / steps


PLANNER_OPTIONS = ("samples", "refine", "iters", "short_points", "num_points", "edge_margin")


def add_planner_arguments(parser) -> None:
    """The ``PlannerConfig`` options (budget, push shape) shared by the scripts' parsers;
    ``planner_options(args)`` gives them back as keyword arguments."""
    d = PlannerConfig()
    parser.add_argument(
        "--samples",
        type=int,
        default=None,
        help="random pushes drawn (default 256 for rs, 128 for opt/curve)",
    )
    parser.add_argument("--refine", type=int, default=d.refine, help="best draws refined by Adam")
    parser.add_argument("--iters", type=int, default=d.iters, help="Adam steps (opt, curve)")
    parser.add_argument(
        "--short-points",
        type=int,
        default=d.short_points,
        help=f"waypoints of the short-push group (default {d.short_points}; 0: off)",
    )
    parser.add_argument(
        "--num-points",
        type=int,
        default=d.num_points,
        help=f"waypoints a push ({d.num_points}: {d.num_points - 1} steps; the length range "
        "scales with it)",
    )
    parser.add_argument(
        "--edge-margin",
        type=float,
        default=d.edge_margin,
        help=f"waypoint clearance from the workspace sides, m (default {d.edge_margin})",
    )


def planner_options(args) -> dict:
    """The ``add_planner_arguments`` options of parsed ``args`` as ``PlannerConfig`` fields."""
    return {name: getattr(args, name) for name in PLANNER_OPTIONS}


@dataclass
class Plan:
    """The chosen push and how the search went (costs are the model's predictions)."""

    waypoints: torch.Tensor  # [T, 3]
    control_points: torch.Tensor  # [M, 2]
    predicted_cost: float
    initial_cost: float  # best predicted cost among the random draws
    history: list[float] = field(default_factory=list)  # best cost after each Adam step
    planning_time: float = 0.0
    feasible: bool = True  # clear of obstacles and mass at the start, and touches mass


def training_spacing(model) -> float | None:
    """The waypoint spacing recorded anywhere in ``model.training_info`` (None if absent)."""

    def find(d):
        if isinstance(d, dict):
            if "waypoint_spacing" in d:
                return float(d["waypoint_spacing"])
            for v in d.values():
                if (found := find(v)) is not None:
                    return found
        return None

    return find(getattr(model, "training_info", {}))


def config_for_model(model, **kwargs) -> PlannerConfig:
    """A config whose pushes keep the waypoint spacing in ``[1/2, 1] ×`` the training spacing
    (read from ``model.training_info`` if recorded, else ``DEFAULT_SPACING`` = 1.5 cm)."""
    spacing = training_spacing(model) or DEFAULT_SPACING
    steps = int(kwargs.get("num_points", PlannerConfig.num_points)) - 1
    return PlannerConfig(
        **{"min_length": steps * spacing / 2, "max_length": steps * spacing, **kwargs}
    )


def env_for_model(model, **config):
    """A ``PileEnv`` on the model's grid with the pusher the model renders (so plans execute
    with the blade they were planned for); ``config`` sets the other ``EnvConfig`` fields."""
    from .sim.env import EnvConfig, PileEnv  # local: planning itself never needs pybullet

    return PileEnv(
        EnvConfig(
            grid=model.grid,
            pusher_length=model.pusher_length,
            pusher_thickness=model.pusher_thickness,
            **config,
        )
    )


def planning_margin(model, cfg: PlannerConfig) -> float:
    """How far (m) planned waypoints stay inside the workspace sides: ``cfg.edge_margin``, or
    half the blade length (datagen keeps the training pushes' centres this far in)."""
    return model.pusher_length / 2 if cfg.edge_margin is None else float(cfg.edge_margin)


def curve_basis(cfg: PlannerConfig) -> CurveBasis:
    degree = 1 if cfg.planner in ("rs", "opt") else cfg.degree
    return bezier_basis(degree, cfg.num_points)


def _downhill(task: Task, xy: torch.Tensor) -> torch.Tensor:
    """Unit direction ``[N, 2]`` of steepest descent of the task's planning distance at the
    pixels holding ``xy [N, 2]``: towards the free 16-neighbour with the largest drop per
    metre (the first step of the shortest path round obstacles); zero where nothing drops
    (inside the goals)."""
    from nfd_taichi.kernels.geodesic import STEPS

    grid = task.grid
    d = task.plan_distance.to(xy.dtype)
    if task.obstacle_mask is not None:
        d = d.masked_fill(task.obstacle_mask, math.inf)
    ij = grid.world_to_pixel(xy).floor().long().clamp(0, grid.n - 1)
    i, j = ij[:, 0], ij[:, 1]
    steps = torch.tensor(STEPS, dtype=torch.long)  # [16, 2]
    ni, nj = i[:, None] + steps[:, 0], j[:, None] + steps[:, 1]
    inside = (ni >= 0) & (ni < grid.n) & (nj >= 0) & (nj < grid.n)
    dn = d[ni.clamp(0, grid.n - 1), nj.clamp(0, grid.n - 1)].masked_fill(~inside, math.inf)
    length = steps.to(xy.dtype).norm(dim=-1)
    drop = (d[i, j][:, None] - dn) / length  # [N, 16]
    best = drop.argmax(-1)
    unit = steps.to(xy.dtype)[best] / length[best][:, None]
    return torch.where(drop.gather(1, best[:, None]) > 0, unit, torch.zeros_like(unit))


def _push_directions(task: Task, mass_xy: torch.Tensor, centroid: torch.Tensor, g: torch.Generator):
    """Unit directions ``[N, 2]`` and reach ``[N]`` (m, NaN where there is no aim): towards a
    goal centre (gather/split; with a geodesic planning distance, down its slope, so round
    obstacles) or away from the pile's centre (spread), with angular noise; a fifth of them
    uniform."""
    n = mass_xy.shape[0]
    if task.goals:
        centers = torch.tensor([goal["center"] for goal in task.goals], dtype=mass_xy.dtype)
        pick = torch.randint(len(task.goals), (n,), generator=g)
        aim = centers[pick] - mass_xy
        reach = aim.norm(dim=-1)
        if task.plan_distance is not None:
            downhill = _downhill(task, mass_xy)
            aim = torch.where(downhill.norm(dim=-1, keepdim=True) > 0, downhill, aim)
    else:
        aim = mass_xy - centroid
        reach = torch.full((n,), math.nan, dtype=mass_xy.dtype)
    base = torch.atan2(aim[:, 1], aim[:, 0])
    noise = 0.5 * torch.randn(n, generator=g, dtype=mass_xy.dtype)
    uniform = torch.rand(n, generator=g, dtype=mass_xy.dtype) * 2 * math.pi
    random_dir = torch.rand(n, generator=g) < 0.2
    angle = torch.where(random_dir, uniform, base + noise)
    reach = torch.where(random_dir, torch.full_like(reach, math.nan), reach)
    return torch.stack([angle.cos(), angle.sin()], -1), reach


def initial_controls(
    field_: torch.Tensor,
    task: Task,
    cfg: PlannerConfig,
    model,
    margin: float,
    g: torch.Generator,
) -> torch.Tensor:
    """Random control points ``[samples, M, 2]`` of pushes that start behind mass.

    A target pixel is drawn with probability ∝ ``task.seed_weights`` (mass still to be moved),
    the push heads from it towards a goal, and its start is backed off from the target in
    1 cm steps (1–8 cm) until the blade can be lowered onto bare table, as in the training
    pushes.
    """
    grid = task.grid
    s2 = field_.detach().float().clamp(min=0)
    w = task.seed_weights(s2).double().flatten()
    n = cfg.samples
    X, Y = grid.pixel_centers(torch.float64)
    xy = torch.stack([X.flatten(), Y.flatten()], -1)
    if w.sum() <= 1e-6:  # nothing left to move: push anywhere
        idx = torch.randint(len(w), (n,), generator=g)
    else:
        # half the draws ∝ mass × (1 + EDF) (far mass first), half ∝ the movable mass itself,
        # so mass just outside a goal is drawn too while far stragglers dominate the weights
        near = (w > 0).double() * s2.double().flatten()
        idx = torch.cat(
            [
                torch.multinomial(w, n - n // 2, replacement=True, generator=g),
                torch.multinomial(near, n // 2, replacement=True, generator=g),
            ]
        )
    sd = s2.double().flatten()
    centroid = (xy * sd[:, None]).sum(0) / sd.sum() if sd.sum() > 1e-6 else xy.mean(0)
    mass = xy[idx] + (torch.rand(n, 2, generator=g, dtype=torch.float64) - 0.5) * grid.resolution
    d, reach = _push_directions(task, mass, centroid, g)
    backs = 0.01 * torch.arange(1, 9, dtype=torch.float64)
    starts = mass[:, None] - backs[None, :, None] * d[:, None]  # [N, 8, 2]
    yaw = torch.atan2(d[:, 1], d[:, 0])[:, None, None].expand(n, len(backs), 1)
    with torch.no_grad():
        on_mass = (model.render(torch.cat([starts, yaw], -1).float()) * s2).sum((-2, -1))
    first_clear = torch.argmax((on_mass <= FEASIBLE_OVERLAP).int(), dim=1)
    start = starts[torch.arange(n), first_clear]
    # aimed draws end the blade near the goal centre (0.7–1.1 × the way there); the others
    # take a uniform length in range
    uniform = cfg.min_length + (cfg.max_length - cfg.min_length) * torch.rand(
        n, generator=g, dtype=torch.float64
    )
    aimed = backs[first_clear] + reach * (
        0.7 + 0.4 * torch.rand(n, generator=g, dtype=torch.float64)
    )
    length = torch.where(reach.isnan(), uniform, aimed).clamp(cfg.min_length, cfg.max_length)[
        :, None
    ]
    end = start + length * d
    m = 2 if cfg.planner in ("rs", "opt") else cfg.degree + 1
    u = torch.linspace(0, 1, m, dtype=torch.float64)[None, :, None]
    ctrl = start[:, None] + u * (end - start)[:, None]
    if m > 2:  # bend the interior control points sideways
        side = torch.stack([-d[:, 1], d[:, 0]], -1)[:, None]
        bend = 0.3 * length[:, None] * torch.randn(n, m - 2, 1, generator=g, dtype=torch.float64)
        ctrl[:, 1:-1] += bend * side
    return project(ctrl.float(), task, cfg, curve_basis(cfg), margin)


def project(
    ctrl: torch.Tensor, task: Task, cfg: PlannerConfig, basis: CurveBasis, margin: float
) -> torch.Tensor:
    """Control points with the push length scaled into range (about the start point), then
    clamped into the workspace shrunk by ``margin`` (no gradient flows through this)."""
    with torch.no_grad():
        length = path_length(basis.points(ctrl)).clamp(min=1e-6)[:, None, None]
        scale = length.clamp(cfg.min_length, cfg.max_length) / length
        ctrl = ctrl[:, :1] + (ctrl - ctrl[:, :1]) * scale
        g = task.grid
        lo = ctrl.new_tensor([g.x_min + margin, g.y_min + margin])
        hi = ctrl.new_tensor([g.x_max - margin, g.y_max - margin])
        return torch.maximum(torch.minimum(ctrl, hi), lo)


def _evaluate(
    model,
    s0: torch.Tensor,
    poses: torch.Tensor,
    task: Task,
    movable: torch.Tensor,
    drift: torch.Tensor | None = None,
):
    """Plan cost ``[B]`` of poses ``[B, T+1, 3]`` and its selection key ``[B]`` (float64).

    ``drift [1, T, H, W]`` (the model's change without a pusher) is subtracted from the
    predicted fields before scoring.

    The key puts last the pushes that break a constraint — the blade over an obstacle at any
    waypoint, or lowered in onto mass (training pushes always start on bare table) — and
    next to last those whose blade never meets ``movable`` mass (mass still outside the
    goals): in reality they change nothing, so a lower predicted cost can only be the
    model's error (an early checkpoint created mass inside the goal under an empty push).
    """
    fields = model.rollout(s0.expand(poses.shape[0], *s0.shape[-2:]), poses)
    if drift is not None:
        fields = fields - drift
    pusher = model.render(poses)
    cost = task.plan_cost(fields, pusher, s0)
    violation = task.pusher_overlap(pusher) + (pusher[:, 0] * s0).sum((-2, -1))
    contact = (pusher[:, 1:] * movable).sum((-3, -2, -1))
    key = (
        cost.detach().double()
        + 1e12 * (violation.detach() > FEASIBLE_OVERLAP).double()
        + 1e9 * (contact.detach() < FEASIBLE_OVERLAP).double()
    )
    return cost, key


def _evaluate_chunked(model, s0, poses, task, movable, drift, chunk):
    with torch.no_grad():
        parts = [
            _evaluate(model, s0, poses[i : i + chunk], task, movable, drift)
            for i in range(0, len(poses), chunk)
        ]
    return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])


def _search(
    model,
    s0: torch.Tensor,
    task: Task,
    cfg: PlannerConfig,
    movable: torch.Tensor,
    drift: torch.Tensor | None,
    g: torch.Generator,
):
    """Draw, score and refine one group of pushes with ``cfg.num_points`` waypoints.

    Returns ``(key, control points, cost, best cost among the draws, history)``."""
    margin = planning_margin(model, cfg)
    basis = curve_basis(cfg)
    ctrl = initial_controls(s0, task, cfg, model, margin, g)
    if drift is not None:
        drift = drift[:, : cfg.num_points - 1]
    cost, key = _evaluate_chunked(
        model, s0[None], basis.poses(ctrl), task, movable, drift, cfg.chunk
    )
    initial_cost = float(cost[torch.argmin(key)])
    best_key, best_ctrl, best_cost = key.min(), ctrl[torch.argmin(key)], initial_cost
    history = []
    if cfg.planner != "rs" and cfg.iters > 0:
        keep = torch.argsort(key)[: min(cfg.refine, cfg.samples)]
        x = ctrl[keep].clone().requires_grad_(True)
        opt = torch.optim.Adam([x], lr=cfg.lr)
        for it in range(cfg.iters + 1):
            c, k = _evaluate(model, s0[None], basis.poses(x), task, movable, drift)
            i = torch.argmin(k)
            if k[i] < best_key:
                best_key, best_ctrl, best_cost = k[i], x[i].detach().clone(), float(c[i].detach())
            if it > 0:
                history.append(best_cost)
            if it == cfg.iters:  # the last evaluation only scores the final step
                break
            # samples are independent, so the sum's gradient is each sample's own; grad() w.r.t.
            # x only leaves the model's parameters untouched
            (x.grad,) = torch.autograd.grad(c.sum(), x)
            opt.step()
            with torch.no_grad():
                x.copy_(project(x, task, cfg, basis, margin))
    return float(best_key), best_ctrl.detach(), best_cost, initial_cost, history


def plan_push(model, field_, task: Task, cfg: PlannerConfig, seed: int | None = None) -> Plan:
    """Plan one push for the observed field ``[H, W]``; deterministic for ``(cfg.seed, seed)``.

    With ``cfg.short_points`` a group of short pushes is searched too and the better push of
    the two groups (by the same selection key) is returned."""
    t0 = time.perf_counter()
    s0 = torch.as_tensor(np.asarray(field_), dtype=torch.float32)
    task.grid.check_field(s0, "field")
    if s0.dim() != 2:
        raise ValueError(f"field must be [H, W], got shape {tuple(s0.shape)}")
    if model.grid != task.grid:
        raise ValueError(f"model grid {model.grid} differs from the task grid {task.grid}")
    g = torch.Generator().manual_seed(
        int(cfg.seed) * 1_000_003 + (0 if seed is None else int(seed))
    )
    drift = None
    if cfg.drift_correction:
        with torch.no_grad():
            drift = model.drift(s0[None], cfg.num_points - 1)
    movable = s0 * (task.seed_weights(s0) > 0).to(s0.dtype)  # mass still outside the goals
    groups = [cfg] + ([cfg.short_group()] if cfg.short_points else [])
    results = [(_search(model, s0, task, c, movable, drift, g), c) for c in groups]
    (key, ctrl, cost, initial_cost, history), won = min(results, key=lambda r: r[0][0])
    waypoints = curve_basis(won).poses(ctrl[None])[0].detach()
    return Plan(
        waypoints=waypoints,
        control_points=ctrl,
        predicted_cost=cost,
        initial_cost=initial_cost,
        history=history,
        planning_time=time.perf_counter() - t0,
        feasible=bool(key < 1e8),
    )


def run_episode(
    env,
    model,
    kind: str,
    cfg: PlannerConfig,
    seed: int,
    pushes: int = 10,
    obstacle: bool = False,
    keep_frames: bool = False,
    goals: list[dict] | None = None,
    weights: Weights | None = None,
) -> dict:
    """Closed loop: reset a random scene, then ``pushes`` × (observe, plan, execute).

    Returns a JSON-ready record: the scene, per push the planner's timing and prediction, the
    executed and reached waypoints, the metrics after the push, and the final object poses.
    ``keep_frames`` adds ``"frames"`` (numpy fields seen during the pushes) for animations;
    ``goals`` replaces the random goal zones; ``weights`` the planning cost's weights.
    """
    from .tasks import sample_scene

    scene = sample_scene(kind, np.random.default_rng(seed), env.grid, obstacle, goals)
    obs, info = env.reset(seed=seed, options=scene)
    task = Task.from_info(kind, info, env.grid, weights)
    cost0 = float(task.eval_cost(torch.from_numpy(obs).double()))
    record = {
        "seed": int(seed),
        "task": kind,
        "planner": asdict(cfg),
        "weights": asdict(task.weights),
        "scene": scene,
        "grid": env.grid.to_dict(),
        "goals": [
            {"center": list(g["center"]), "half_size": list(g["half_size"])} for g in task.goals
        ],
        "pusher": {
            "length": float(env.config.pusher_length),
            "thickness": float(env.config.pusher_thickness),
        },
        "initial": {
            "cost": cost0,
            "success": task.success(info["object_poses"][:, :2]),
            "object_poses": info["object_poses"].tolist(),
        },
        "pushes": [],
    }
    frames = [obs] if keep_frames else None
    frame_poses: list = [None]  # the pusher pose seen in each frame (None: lifted out)
    for k in range(pushes):
        plan = plan_push(model, obs, task, cfg, seed=seed * 1000 + k)
        obs, _, _, _, info = env.step(plan.waypoints.numpy())
        cost = float(task.eval_cost(torch.from_numpy(obs).double()))
        record["pushes"].append(
            {
                "push": k,
                "planning_time": plan.planning_time,
                "predicted_cost": plan.predicted_cost,
                "initial_predicted_cost": plan.initial_cost,
                "feasible": plan.feasible,
                "waypoints": plan.waypoints.tolist(),
                "reached": np.asarray(info["reached"]).tolist(),
                "blocked": bool(info["blocked"]),
                "cost": cost,
                "normalized_cost": cost / cost0 if cost0 > 0 else float("nan"),
                "success": task.success(info["object_poses"][:, :2]),
            }
        )
        if keep_frames:
            frames.extend(list(info["fields"][1:]))
            frame_poses.extend(np.asarray(info["reached"])[1:].tolist())
            frames.append(obs)
            frame_poses.append(None)
    record["final_object_poses"] = info["object_poses"].tolist()
    if keep_frames:
        record["frames"] = frames
        record["frame_poses"] = frame_poses
    return record
