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

import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from ..fields import costs
from ..grid import Grid
from .config import PLANNERS, PlannerConfig, curve_basis, model_spacing_range, planning_margin
from .sampling import FEASIBLE_OVERLAP, initial_controls, project, proposal_groups, seeded
from .task import Task


@dataclass
class Plan:
    """The chosen push and how the search went (costs are the model's predictions; None for a
    planner without a model, ``nfd_taichi.policies``)."""

    waypoints: torch.Tensor  # [T, 3]
    control_points: torch.Tensor  # [M, 2]
    predicted_cost: float | None  # of the planned sequence: this push and the `later` ones
    initial_cost: float | None  # best predicted cost among the random draws
    history: list[float] = field(default_factory=list)  # best cost after each Adam step
    planning_time: float = 0.0
    feasible: bool = True  # clear of obstacles and mass at the start, and touches mass
    # the pushes planned to follow it (a horizon of K > 1), each [T+1, 3]; only the first
    # push is executed before the planner looks again
    later: list[torch.Tensor] = field(default_factory=list)
    # the planner declines to push: no push found is predicted to lower the plan cost by
    # more than ``PlannerConfig.min_gain`` (the loop executes nothing)
    stay: bool = False
    # the plan cost of the observed field as it stands (None: a planner without a model)
    still_cost: float | None = None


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
    # a mass-conserving model (``conserves_mass``): no balancing of its predictions, and the
    # obstacles passed to its rollouts as blocked pixels
    conserving: bool = False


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
    # cropped rollouts keep the field outside their windows as observed: no drift to remove
    if cfg.drift_correction and cfg.crop is None:
        with torch.no_grad():
            drift = model.drift(s0[None], steps)
    if avoid is not None:
        avoid = torch.as_tensor(np.asarray(avoid), dtype=torch.float32).reshape(-1, 2, 2)
        avoid = avoid.to(device) if len(avoid) else None
    conserving = bool(getattr(model, "conserves_mass", False))
    return _Scene(s0[None], task, movable, drift, task.lost_mass_price(s0), avoid, conserving)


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
    walls = {"blocked": o} if scene.conserving and o is not None else {}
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
                    drift = model.drift(field_.detach(), poses.shape[1] - 1)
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


def _extend(model, scene, task, cfg, basis, margin, ctrl, g: torch.Generator):
    """Each sequence of ``ctrl [B, k, M, 2]`` extended by one push: ``cfg.horizon_draws``
    (None: ``samples // B``, at least one) draws behind the mass its predicted end field still has to move, the one
    that scores best kept. Returns ``[B, k+1, M, 2]``."""
    b = ctrl.shape[0]
    per = cfg.horizon_draws or max(1, cfg.samples // b)
    with torch.no_grad():
        ends = []
        for i in range(0, b, cfg.chunk):
            part = _pushes(basis, ctrl[i : i + cfg.chunk])
            field_ = scene.s0
            for k, poses in enumerate(part):
                movable = scene.task.movable_mass(field_) if k else scene.movable
                drift = None
                if cfg.crop is None and cfg.drift_correction:
                    drift = scene.drift if k == 0 else model.drift(field_, poses.shape[1] - 1)
                field_ = _push_terms(model, scene, field_, movable, poses, drift, cfg).final
            ends.append(field_)
        ends = torch.cat(ends).cpu()
    draw = replace(cfg, samples=per)
    new = torch.stack([initial_controls(e, task, draw, model, margin, g) for e in ends])
    new = new.to(ctrl.device)  # [B, per, M, 2]
    candidates = torch.cat(
        [ctrl[:, None].expand(b, per, *ctrl.shape[1:]), new[:, :, None]], 2
    ).flatten(0, 1)  # [B·per, k+1, M, 2]
    _, key, _ = _evaluate_chunked(model, scene, candidates, basis, cfg)
    best = key.view(b, per).argmin(1)
    return candidates.view(b, per, *candidates.shape[1:])[torch.arange(b), best]


def _search(
    model, scene: _Scene, task: Task, cfg: PlannerConfig, g: torch.Generator, proposals=None
):
    """Draw, score and refine one group of push sequences (``cfg.horizon`` pushes of
    ``cfg.num_points`` waypoints each); ``proposals [k, 2, 2]`` (start/end points, or None)
    replace the last ``k`` draws (``sampling.seeded``).

    The first pushes are drawn behind mass in the observed field; with a horizon of K > 1
    the ``refine // K`` best of them (the same number of push rollouts an Adam step as one
    push) are extended push by push, each by draws behind the mass its predicted field still
    has to move, and Adam refines the K pushes of every sequence together through the
    chained rollouts. Draws are made on the CPU with ``g`` (the same plan on every device);
    scoring and refinement run on the model's device. Returns ``(key, control points
    [k, M, 2] of the pushes that count (k ≤ K), cost, best cost among the draws, history)``."""
    margin = planning_margin(model, cfg)
    device = scene.s0.device
    basis = curve_basis(cfg).to(device=device)
    horizon = cfg.horizon
    ctrl = initial_controls(scene.s0[0].cpu(), task, cfg, model, margin, g)
    ctrl = seeded(ctrl, proposals, task, cfg, margin).to(device)[:, None]
    if horizon > 1:
        once = replace(cfg, horizon=1)
        _, key, _ = _evaluate_chunked(model, scene, ctrl, basis, once)
        ctrl = ctrl[torch.argsort(key)[: max(1, cfg.refine // horizon)]]
        for _ in range(1, horizon):
            ctrl = _extend(model, scene, task, cfg, basis, margin, ctrl, g)
    cost, key, used = _evaluate_chunked(model, scene, ctrl, basis, cfg)
    initial_cost = float(cost[torch.argmin(key)])
    best_key, best_ctrl, best_cost = key.min(), ctrl[torch.argmin(key)], initial_cost
    best_used = int(used[torch.argmin(key)])
    history = []
    if cfg.planner != "rs" and cfg.iters > 0:
        keep = torch.argsort(key)[: min(cfg.refine, cfg.samples)]
        x = ctrl[keep].clone().requires_grad_(True)
        opt = torch.optim.Adam([x], lr=cfg.lr)
        for it in range(cfg.iters + 1):
            last = it == cfg.iters  # the last evaluation only scores the final step
            c, k, u, grad = [], [], [], []
            # chunks of cfg.chunk samples keep every temporary small; samples are independent,
            # so each chunk's gradient is its samples' own, and grad() w.r.t. x only leaves
            # the model's parameters untouched
            for part in x.split(cfg.chunk):
                with torch.set_grad_enabled(not last):
                    part_c, part_k, part_u = _evaluate(model, scene, _pushes(basis, part), cfg)
                if not last:
                    grad.append(torch.autograd.grad(part_c.sum(), part)[0])
                c.append(part_c.detach())
                k.append(part_k)
                u.append(part_u)
            c, k, u = torch.cat(c), torch.cat(k), torch.cat(u)
            i = torch.argmin(k)
            if k[i] < best_key:
                best_key, best_ctrl, best_cost = k[i], x[i].detach().clone(), float(c[i])
                best_used = int(u[i])
            if it > 0:
                history.append(best_cost)
            if last:
                break
            x.grad = torch.cat(grad)
            opt.step()
            with torch.no_grad():
                flat = project(x.flatten(0, 1), scene.task, cfg, basis, margin)
                x.copy_(flat.view_as(x))
    ctrl = best_ctrl.detach().cpu()[:best_used]
    return float(best_key), ctrl, best_cost, initial_cost, history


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


def plan_push(
    model,
    field_,
    task: Task,
    cfg: PlannerConfig,
    seed: int | None = None,
    proposals: torch.Tensor | None = None,
    avoid: np.ndarray | None = None,
) -> Plan:
    """Plan one push for the observed field ``[H, W]`` on the task's grid (the model runs on
    it: ``model_on_grid``); deterministic for ``(cfg.seed, seed, proposals)``.

    ``proposals [k, 2, 2]``: start and end points of pushes (a learned policy's,
    ``PlannerConfig.init``) that replace as many random draws, each in the group its length
    falls in (``sampling.proposal_groups``), so the budget is unchanged. ``avoid [n, 2, 2]``:
    start and end points of pushes that failed on a field like this one; draws near them
    (``AVOID_RADIUS``) are chosen only where no other feasible draw is left.

    With ``cfg.min_gain`` set, a plan whose predicted cost lowers the observed field's own
    plan cost (``Plan.still_cost``) by no more than it comes back with ``stay``: the loop
    then pushes nothing.

    With ``cfg.short_points`` a group of short pushes is searched too and the better push of
    the two groups (by the same selection key) is returned. With ``cfg.horizon`` K > 1 the
    push is the first of the best sequence of K found (receding horizon); K = 1 is the
    paper's one-push planner. The search runs on the model's
    device; the plan comes back on the CPU."""
    t0 = time.perf_counter()
    model = model_on_grid(model, task.grid)  # the task's workspace, which may be the model's
    scene = _scene(model, field_, task, cfg, cfg.num_points - 1, avoid)
    g = torch.Generator().manual_seed(
        int(cfg.seed) * 1_000_003 + (0 if seed is None else int(seed))
    )
    groups = [cfg] + ([cfg.short_group()] if cfg.short_points else [])
    parts = proposal_groups(proposals, groups)
    results = [
        (_search(model, scene, task, c, g, p), c) for c, p in zip(groups, parts, strict=True)
    ]
    (key, ctrl, cost, initial_cost, history), won = min(results, key=lambda r: r[0][0])
    pushes = curve_basis(won).poses(ctrl).detach()  # [K, T+1, 3]
    still = scene.task.still_cost(scene.s0[0], pushes.shape[1] - 1)
    return Plan(
        waypoints=pushes[0],
        control_points=ctrl[0],
        later=list(pushes[1:].unbind(0)),
        predicted_cost=cost,
        initial_cost=initial_cost,
        history=history,
        planning_time=time.perf_counter() - t0,
        feasible=bool(key < 1e8),
        stay=cfg.min_gain is not None and still - cost <= cfg.min_gain,
        still_cost=still,
    )
