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
from dataclasses import dataclass, field

import numpy as np
import torch

from .config import PlannerConfig, curve_basis, planning_margin
from .sampling import FEASIBLE_OVERLAP, initial_controls, project
from .task import Task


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
