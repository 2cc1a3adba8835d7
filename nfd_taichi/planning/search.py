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

How a push is scored (the rollout, the objective, the selection key) is ``scoring``'s.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from torch.optim.adam import adam

from .config import PlannerConfig, curve_basis, planning_margin
from .sampling import initial_controls, project, proposal_groups, seeded

# AVOID_RADIUS, _near_failed, check_spacing, model_device, predicted_cost: scoring names
# that the evaluation loop and the tests import from here
from .scoring import (
    AVOID_RADIUS,  # noqa: F401
    _evaluate,
    _evaluate_chunked,
    _near_failed,  # noqa: F401
    _push_terms,
    _pushes,
    _Scene,
    _scene,
    check_spacing,  # noqa: F401
    model_device,  # noqa: F401
    model_on_grid,
    predicted_cost,  # noqa: F401
)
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
    # seconds spent planning this push ahead, on the field predicted after the previous
    # push, while that push was executed (``planning.ahead``; None: not planned ahead)
    ahead_time: float | None = None
    # seconds spent fitting the model to the episode's executed pushes before this plan
    # (``planning.adapt``; included in ``planning_time``; None: not adapted)
    adapt_time: float | None = None


class _Adam:
    """torch's Adam update (``torch.optim.adam.adam``, the defaults of ``torch.optim.Adam``)
    on a tensor or a list of tensors, without an ``Optimizer``: constructing the first
    ``Optimizer`` of a process imports ``torch._dynamo``, which cost a fresh planner's first
    push seconds."""

    def __init__(self, x: torch.Tensor | list[torch.Tensor], lr: float) -> None:
        self.xs = [x] if isinstance(x, torch.Tensor) else list(x)
        self.lr = lr
        self.exp_avg = [torch.zeros_like(v) for v in self.xs]
        self.exp_avg_sq = [torch.zeros_like(v) for v in self.xs]
        self.steps = [torch.tensor(0.0) for _ in self.xs]

    def step(self, grad: torch.Tensor | list[torch.Tensor]) -> None:
        grads = [grad] if isinstance(grad, torch.Tensor) else list(grad)
        with torch.no_grad():
            adam(self.xs, grads, self.exp_avg, self.exp_avg_sq, [], self.steps,
                 foreach=False, amsgrad=False, beta1=0.9, beta2=0.999, lr=self.lr,
                 weight_decay=0.0, eps=1e-8, maximize=False)  # fmt: skip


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
                    steps = poses.shape[1] - 1
                    drift = scene.drift if k == 0 else model.drift(field_, steps, **scene.walls)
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
    model,
    scene: _Scene,
    task: Task,
    cfg: PlannerConfig,
    g: torch.Generator,
    proposals=None,
    trace: list | None = None,
):
    """Draw, score and refine one group of push sequences (``cfg.horizon`` pushes of
    ``cfg.num_points`` waypoints each); ``proposals [k, P, 2]`` (or None) replace the last
    ``k`` draws (``sampling.seeded``).

    The first pushes are drawn behind mass in the observed field; with a horizon of K > 1
    the ``refine // K`` best of them (the same number of push rollouts an Adam step as one
    push) are extended push by push, each by draws behind the mass its predicted field still
    has to move, and Adam refines the K pushes of every sequence together through the
    chained rollouts. ``trace`` (a list) gets, for every Adam step and the last scoring,
    ``{"step", "controls" [N, K, M, 2], "costs" [N], "keys" [N]}`` of the refined draws
    (CPU copies; the key is the cost an infeasible draw is ranked by). Draws are made on the
    CPU with ``g`` (the same plan on every device); scoring and refinement run on the
    model's device. Returns ``(key, control points [k, M, 2] of the pushes that count
    (k ≤ K), cost, best cost among the draws, history)``."""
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
        opt = _Adam(x, cfg.lr)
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
            if trace is not None:
                trace.append({"step": it, "controls": x.detach().cpu().clone(),
                              "costs": c.cpu().clone(), "keys": k.cpu().clone()})  # fmt: skip
            i = torch.argmin(k)
            if k[i] < best_key:
                best_key, best_ctrl, best_cost = k[i], x[i].detach().clone(), float(c[i])
                best_used = int(u[i])
            if it > 0:
                history.append(best_cost)
            if last:
                break
            opt.step(torch.cat(grad))
            with torch.no_grad():
                flat = project(x.flatten(0, 1), scene.task, cfg, basis, margin)
                x.copy_(flat.view_as(x))
    ctrl = best_ctrl.detach().cpu()[:best_used]
    return float(best_key), ctrl, best_cost, initial_cost, history


def plan_push(
    model,
    field_,
    task: Task,
    cfg: PlannerConfig,
    seed: int | None = None,
    proposals: torch.Tensor | None = None,
    avoid: np.ndarray | None = None,
    trace: list | None = None,
) -> Plan:
    """Plan one push for the observed field ``[H, W]`` on the task's grid (the model runs on
    it: ``model_on_grid``); deterministic for ``(cfg.seed, seed, proposals)``.

    ``proposals [k, P, 2]``: pushes (a learned policy's, ``PlannerConfig.init``: start and
    end points, or the search's own control points) that replace as many random draws, each in the group its length
    falls in (``sampling.proposal_groups``), so the budget is unchanged. ``avoid [n, 2, 2]``:
    start and end points of pushes that failed on a field like this one; draws near them
    (``AVOID_RADIUS``) are chosen only where no other feasible draw is left.

    With ``cfg.min_gain`` set, a plan whose predicted cost lowers the observed field's own
    plan cost (``Plan.still_cost``) by no more than it comes back with ``stay``: the loop
    then pushes nothing. ``trace`` (a list) records the refinement of the main group's draws,
    step by step (``_search``), for pictures of the optimisation.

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
        (_search(model, scene, task, c, g, p, trace if i == 0 else None), c)
        for i, (c, p) in enumerate(zip(groups, parts, strict=True))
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
