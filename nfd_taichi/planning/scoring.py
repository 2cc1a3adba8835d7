"""How the planner scores pushes through a model: the rollout from the observed field (on
windows round the blade, or whole fields less the model's drift), the objective of
``Task.plan_cost`` over a sequence of pushes, and the selection key that puts pushes
breaking a constraint, meeting no movable mass or repeating a failed one behind the rest."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ..fields import costs
from ..grid import Grid
from .config import PLANNERS, PlannerConfig, model_spacing_range
from .sampling import FEASIBLE_OVERLAP
from .task import Task


@dataclass
class _Scene:
    """What scoring pushes from one observed field needs, computed once a push and held on
    the model's device."""

    s0: torch.Tensor  # [1, H, W]
    task: Task
    movable: torch.Tensor  # [H, W]: mass still outside the goals
    drift: torch.Tensor | None  # [1, T, H, W] for whole-field rollouts with drift correction
    lost_price: float  # Task.lost_mass_price(s0)
    avoid: torch.Tensor | None = None  # [n, 2, 2]: start and end points of failed pushes
    # a mass-conserving model (``conserves_mass``): no balancing of its predictions
    conserving: bool = False
    # the obstacle mask as the rollouts' ``blocked`` (``{"blocked": mask}``) for a model
    # that conserves mass (walls) or sees obstacles (an input); {} otherwise
    walls: dict = field(default_factory=dict)


def model_on_grid(model, grid: Grid):
    """``model`` rendering and rolling out on ``grid``: itself on its own grid, else its
    ``on_grid(grid)`` (a fully convolutional model on another workspace of its resolution);
    ``ValueError`` for a model that runs on its training grid only, or a grid it cannot run
    on (another resolution, sides that do not fit the net)."""
    if model.grid == grid:
        return model
    if not hasattr(model, "on_grid"):
        raise ValueError(
            f"{type(model).__name__} runs on its training grid {model.grid} only, not on {grid}"
        )
    return model.on_grid(grid)


# a draw whose start and end both lie this close (m) to those of a push that failed on a
# field like the observed one is put behind every other feasible draw
AVOID_RADIUS = 0.02


def _scene(model, field_, task: Task, cfg: PlannerConfig, steps: int, avoid=None) -> _Scene:
    if cfg.planner not in PLANNERS:
        raise ValueError(
            f"planner {cfg.planner!r} does not search through the model: run it with "
            "nfd_taichi.policies.make_planner (plan_push runs rs, opt and curve)"
        )
    s0 = torch.as_tensor(np.asarray(field_), dtype=torch.float32)
    task.grid.check_field(s0, "field")
    if s0.dim() != 2:
        raise ValueError(f"field must be [H, W], got shape {tuple(s0.shape)}")
    if model.grid != task.grid:
        raise ValueError(f"model grid {model.grid} differs from the task grid {task.grid}")
    check_spacing(model, cfg)
    if not hasattr(model, "render"):
        raise ValueError(
            f"{type(model).__name__} renders no pusher fields: the planner scores models with "
            "render(poses) and rollout(s0, poses, pusher=...)"
        )
    if cfg.crop is not None and not hasattr(model, "rollout_windows"):
        raise ValueError(
            f"{type(model).__name__} has no cropped rollouts: plan it with crop=None (whole field)"
        )
    if cfg.crop is None and cfg.drift_correction and not hasattr(model, "drift"):
        raise ValueError(
            f"{type(model).__name__} has no drift to correct: plan it with drift_correction=False"
        )
    device = model_device(model)
    movable = s0 * (task.seed_weights(s0) > 0).to(s0.dtype)
    s0, movable, task = s0.to(device), movable.to(device), task.to(device)
    drift = None
    conserving = bool(getattr(model, "conserves_mass", False))
    o = task.obstacle_mask
    walled = bool(getattr(model, "takes_obstacle", False))
    walls = {"blocked": o.to(s0.dtype)} if walled and o is not None else {}
    # cropped rollouts keep the field outside their windows as observed: no drift to remove
    if cfg.drift_correction and cfg.crop is None:
        with torch.no_grad():
            drift = model.drift(s0[None], steps, **walls)
    if avoid is not None:
        avoid = torch.as_tensor(np.asarray(avoid), dtype=torch.float32).reshape(-1, 2, 2)
        avoid = avoid.to(device) if len(avoid) else None
    return _Scene(
        s0[None], task, movable, drift, task.lost_mass_price(s0), avoid, conserving, walls
    )


def check_spacing(model, cfg: PlannerConfig) -> None:
    """``ValueError`` unless ``cfg``'s waypoint spacing lies in ``[1/2, 1] ×`` the model's
    (the steps it was trained on, ``config_for_model``): a model that predicts 3 cm steps
    fed 1.5 cm ones sees poses it never saw."""
    a, b = model_spacing_range(model)
    lo, hi = cfg.spacing_range
    if lo < a * (1 - 1e-3) or hi > b * (1 + 1e-3):
        raise ValueError(
            f"the planner's waypoint spacing {lo * 100:.2f}-{hi * 100:.2f} cm does not fit the "
            f"model's steps (allowed: {a * 100:.2f}-{b * 100:.2f} cm): build the config with "
            "config_for_model(model, ...)"
        )


def model_device(model) -> torch.device:
    """The device of ``model``'s parameters (the CPU for a model without any)."""
    p = next(iter(model.parameters()), None)
    return torch.device("cpu") if p is None else p.device


@dataclass
class _PushTerms:
    """One push of ``B`` scored from its start fields: what the objective and the selection
    key need."""

    final: torch.Tensor  # [B, H, W]
    state: torch.Tensor | None  # Σ_t ⟨O, s_t⟩ [B] (None: no obstacle)
    blade: torch.Tensor | None  # Σ_i ⟨O, r(x_i)⟩ [B]
    violation: torch.Tensor  # [B], no gradient: blade over an obstacle or lowered onto mass
    contact: torch.Tensor  # [B], no gradient: blade over movable mass after it is lowered


def _push_terms(model, scene: _Scene, start, movable, poses, drift, cfg: PlannerConfig):
    """``_PushTerms`` of poses ``[B, T+1, 3]`` from start fields ``[1 or B, H, W]`` with the
    movable mass ``[H, W]`` (or one a push ``[B, H, W]``) and the no-pusher drift to subtract
    from whole-field rollouts (None: none)."""
    task = scene.task
    one = start.shape[0] == 1
    expanded = start.expand(poses.shape[0], *start.shape[-2:])
    o = None if task.obstacle_mask is None else task.obstacle_mask.to(start.dtype)
    walls = scene.walls
    if cfg.crop is not None:
        # every term from the windows: ⟨·, s_t⟩ from the changes, ⟨·, r(x_i)⟩ from the blade
        # rendered in them; no whole-field frame or rendering
        roll = model.rollout_windows(expanded, poses, cfg.crop, cfg.crop_margin, **walls)
        state = None if o is None else roll.state_dots(start, o).sum(1)
        blade = None if o is None else roll.pusher_dots(o).sum(1)
        with torch.no_grad():
            overlap = 0.0 if blade is None else blade.detach()
            violation = overlap + roll.start_dot(start.detach())
            contact = roll.pusher_dots(movable)[:, 1:].sum(1)
        return _PushTerms(roll.final, state, blade, violation, contact)
    pusher = model.render(poses)  # rendered once, for the rollout and the cost
    fields = model.rollout(expanded, poses, pusher=pusher, **walls)
    if drift is not None:
        fields = fields - drift[:, : fields.shape[1]]
    state = blade = None
    if o is not None:
        state = costs.obstacle_cost(fields, o).sum(1)
        blade = costs.obstacle_cost(pusher, o).sum(1)
    with torch.no_grad():  # ⟨r(x), s⟩ as matrix-vector products
        frames = pusher.detach().flatten(2)
        base = start.detach().flatten(1)
        m = movable.flatten(movable.dim() - 2)
        if one:
            lowered = frames[:, 0] @ base[0]
        else:
            lowered = (frames[:, 0] * base).sum(1)
        if m.dim() == 1:
            touched = (frames[:, 1:] @ m).sum(1)
        else:
            touched = (frames[:, 1:] @ m[:, :, None]).squeeze(-1).sum(1)
        violation = (0.0 if blade is None else blade.detach()) + lowered
    return _PushTerms(fields[:, -1], state, blade, violation, touched)


def _plus(a: torch.Tensor | None, b: torch.Tensor | None) -> torch.Tensor | None:
    return b if a is None else a + b


def _evaluate(model, scene: _Scene, pushes: list[torch.Tensor], cfg: PlannerConfig):
    """Plan cost ``[B]`` of a sequence of pushes (poses ``[B, T+1, 3]`` each, executed one
    after another from the observed field), its selection key ``[B]`` (float64) and how many
    of its pushes count ``[B]``.

    The cost of the first k pushes is the objective after them (the obstacle terms of each
    summed); a sequence scores its best first k (the pushes after them may be left out: a
    pile already in the goal needs no more), plus ``cfg.horizon_weight`` × the task cost
    after each push before the last. Whole-field rollouts have the model's drift (its change
    without a pusher) subtracted before scoring.

    The key puts last the sequences that break a constraint — the blade over an obstacle at
    any waypoint, or lowered in onto mass (training pushes always start on bare table) — and
    next to last those whose first push never meets movable mass (mass still outside the
    goals): in reality it changes nothing, so a lower predicted cost can only be the model's
    error (an early checkpoint created mass inside the goal under an empty push).
    """
    s0, task = scene.s0, scene.task
    field_, movable, drift = s0, scene.movable, scene.drift
    state = blade = violation = contact = None
    costs_, keys, middle = [], [], []
    for k, poses in enumerate(pushes):
        if k > 0:
            middle.append(field_)
            movable = task.movable_mass(field_)
            if cfg.crop is None and cfg.drift_correction:
                with torch.no_grad():
                    drift = model.drift(field_.detach(), poses.shape[1] - 1, **scene.walls)
        terms = _push_terms(model, scene, field_, movable, poses, drift, cfg)
        field_ = terms.final
        state, blade = _plus(state, terms.state), _plus(blade, terms.blade)
        violation = terms.violation if violation is None else violation + terms.violation
        contact = terms.contact if contact is None else contact
        # a conserving model's mass is the start's: nothing to balance
        balance = None if scene.conserving else s0
        cost = task.plan_cost_of(field_, state, blade, balance, scene.lost_price)
        costs_.append(cost)
        key = (
            cost.detach().double()
            + 1e12 * (violation > FEASIBLE_OVERLAP).double()
            + 1e9 * (contact < FEASIBLE_OVERLAP).double()
        )
        if k == 0 and scene.avoid is not None:
            key = key + 1e6 * _near_failed(pushes[0].detach(), scene.avoid).double()
        keys.append(key)
    if len(pushes) == 1:
        cost, key, used = costs_[0], keys[0], torch.ones_like(keys[0], dtype=torch.long)
    else:
        key, best = torch.stack(keys, 1).min(1)
        cost, used = torch.stack(costs_, 1).gather(1, best[:, None])[:, 0], best + 1
    if middle and cfg.horizon_weight > 0:
        balance = None if scene.conserving else s0
        extra = sum(task.plan_cost_of(f, None, None, balance, scene.lost_price) for f in middle)
        cost = cost + cfg.horizon_weight * extra
        key = key + cfg.horizon_weight * extra.detach().double()
    return cost, key, used


def _near_failed(poses: torch.Tensor, avoid: torch.Tensor) -> torch.Tensor:
    """Whether each push ``[B, T+1, 3]`` starts and ends within ``AVOID_RADIUS`` of the
    start and end of one of the pushes ``avoid [n, 2, 2]``, ``[B]`` bool."""
    start = (poses[:, None, 0, :2] - avoid[None, :, 0]).norm(dim=-1) < AVOID_RADIUS
    end = (poses[:, None, -1, :2] - avoid[None, :, 1]).norm(dim=-1) < AVOID_RADIUS
    return (start & end).any(1)


def _evaluate_chunked(model, scene: _Scene, controls: torch.Tensor, basis, cfg: PlannerConfig):
    """``_evaluate`` of control points ``[N, K, M, 2]`` (K pushes a sequence) in chunks,
    without gradients."""
    with torch.no_grad():
        parts = [
            _evaluate(model, scene, _pushes(basis, controls[i : i + cfg.chunk]), cfg)
            for i in range(0, len(controls), cfg.chunk)
        ]
    return tuple(torch.cat([p[j] for p in parts]) for j in range(3))


def _pushes(basis, controls: torch.Tensor) -> list[torch.Tensor]:
    """The poses ``[N, T+1, 3]`` of each of the K pushes of control points ``[N, K, M, 2]``."""
    n, k = controls.shape[:2]
    poses = basis.poses(controls.flatten(0, 1))
    return list(poses.view(n, k, *poses.shape[1:]).unbind(1))


def predicted_cost(model, field_, waypoints: torch.Tensor, task: Task, cfg: PlannerConfig) -> float:
    """The plan cost the planner assigns to ``waypoints [T+1, 3]`` from the observed field
    ``[H, W]``: the same rollout (cropped or drift-corrected as ``cfg`` says) and objective,
    for this one push (a horizon's later pushes are not part of it)."""
    poses = torch.as_tensor(waypoints, dtype=torch.float32)[None]
    model = model_on_grid(model, task.grid)
    scene = _scene(model, field_, task, cfg, poses.shape[1] - 1)
    with torch.no_grad():
        cost, _, _ = _evaluate(model, scene, [poses.to(scene.s0.device)], cfg)
    return float(cost[0])
