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
    cfg: PlannerConfig | None = None,
):
    """Plan cost ``[B]`` of poses ``[B, T+1, 3]`` and its selection key ``[B]`` (float64).

    ``drift [1, T, H, W]`` (the model's change without a pusher) is subtracted from
    whole-field rollouts before scoring.

    The key puts last the pushes that break a constraint — the blade over an obstacle at any
    waypoint, or lowered in onto mass (training pushes always start on bare table) — and
    next to last those whose blade never meets ``movable`` mass (mass still outside the
    goals): in reality they change nothing, so a lower predicted cost can only be the
    model's error (an early checkpoint created mass inside the goal under an empty push).
    """
    start = s0.expand(poses.shape[0], *s0.shape[-2:])
    o = None if task.obstacle_mask is None else task.obstacle_mask.to(s0.dtype)
    if cfg is not None and cfg.crop is not None:
        # every term from the windows: ⟨·, s_t⟩ from the changes, ⟨·, r(x_i)⟩ from the blade
        # rendered in them; no whole-field frame or rendering
        # (cropped rollouts carry no drift: the field outside the windows stays as observed)
        roll = model.rollout_windows(start, poses, cfg.crop, cfg.crop_margin)
        state = None if o is None else roll.state_dots(start, o).sum(1)
        blade = None if o is None else roll.pusher_dots(o).sum(1)
        cost = task.plan_cost_of(roll.final, state, blade, s0)
        with torch.no_grad():
            overlap = 0.0 if blade is None else blade.detach()
            violation = overlap + roll.pusher_dots(s0)[:, 0]
            contact = roll.pusher_dots(movable)[:, 1:].sum(1)
    else:
        pusher = model.render(poses)  # rendered once, for the rollout and the cost
        fields = model.rollout(start, poses, pusher=pusher)
        if drift is not None:
            fields = fields - drift
        cost = task.plan_cost(fields, pusher, s0)
        with torch.no_grad():  # ⟨r(x), s⟩ as matrix-vector products
            frames = pusher.detach().flatten(2)
            violation = task.pusher_overlap(pusher.detach()) + frames[:, 0] @ s0.flatten()
            contact = (frames[:, 1:] @ movable.flatten()).sum(1)
    key = (
        cost.detach().double()
        + 1e12 * (violation > FEASIBLE_OVERLAP).double()
        + 1e9 * (contact < FEASIBLE_OVERLAP).double()
    )
    return cost, key


def _evaluate_chunked(model, s0, poses, task, movable, drift, cfg):
    with torch.no_grad():
        parts = [
            _evaluate(model, s0, poses[i : i + cfg.chunk], task, movable, drift, cfg)
            for i in range(0, len(poses), cfg.chunk)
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
    cost, key = _evaluate_chunked(model, s0[None], basis.poses(ctrl), task, movable, drift, cfg)
    initial_cost = float(cost[torch.argmin(key)])
    best_key, best_ctrl, best_cost = key.min(), ctrl[torch.argmin(key)], initial_cost
    history = []
    if cfg.planner != "rs" and cfg.iters > 0:
        keep = torch.argsort(key)[: min(cfg.refine, cfg.samples)]
        x = ctrl[keep].clone().requires_grad_(True)
        opt = torch.optim.Adam([x], lr=cfg.lr)
        for it in range(cfg.iters + 1):
            last = it == cfg.iters  # the last evaluation only scores the final step
            c, k, grad = [], [], []
            # chunks of cfg.chunk samples keep every temporary small; samples are independent,
            # so each chunk's gradient is its samples' own, and grad() w.r.t. x only leaves
            # the model's parameters untouched
            for part in x.split(cfg.chunk):
                with torch.set_grad_enabled(not last):
                    part_c, part_k = _evaluate(
                        model, s0[None], basis.poses(part), task, movable, drift, cfg
                    )
                if not last:
                    grad.append(torch.autograd.grad(part_c.sum(), part)[0])
                c.append(part_c.detach())
                k.append(part_k)
            c, k = torch.cat(c), torch.cat(k)
            i = torch.argmin(k)
            if k[i] < best_key:
                best_key, best_ctrl, best_cost = k[i], x[i].detach().clone(), float(c[i])
            if it > 0:
                history.append(best_cost)
            if last:
                break
            x.grad = torch.cat(grad)
            opt.step()
            with torch.no_grad():
                x.copy_(project(x, task, cfg, basis, margin))
    return float(best_key), best_ctrl.detach(), best_cost, initial_cost, history


def _start_field(field_, task: Task, model) -> torch.Tensor:
    s0 = torch.as_tensor(np.asarray(field_), dtype=torch.float32)
    task.grid.check_field(s0, "field")
    if s0.dim() != 2:
        raise ValueError(f"field must be [H, W], got shape {tuple(s0.shape)}")
    if model.grid != task.grid:
        raise ValueError(f"model grid {model.grid} differs from the task grid {task.grid}")
    return s0


def _drift(model, s0: torch.Tensor, cfg: PlannerConfig, steps: int) -> torch.Tensor | None:
    """The no-pusher rollout subtracted from full-field rollouts (cropped ones keep the
    field outside their windows as observed, so there is no drift there to remove)."""
    if not cfg.drift_correction or cfg.crop is not None:
        return None
    with torch.no_grad():
        return model.drift(s0[None], steps)


def predicted_cost(model, field_, waypoints: torch.Tensor, task: Task, cfg: PlannerConfig) -> float:
    """The plan cost the planner assigns to ``waypoints [T+1, 3]`` from the observed field
    ``[H, W]``: the same rollout (cropped or drift-corrected as ``cfg`` says) and objective."""
    s0 = _start_field(field_, task, model)
    poses = torch.as_tensor(waypoints, dtype=torch.float32)[None]
    drift = _drift(model, s0, cfg, poses.shape[1] - 1)
    with torch.no_grad():
        cost, _ = _evaluate(model, s0[None], poses, task, s0, drift, cfg)
    return float(cost[0])


def plan_push(model, field_, task: Task, cfg: PlannerConfig, seed: int | None = None) -> Plan:
    """Plan one push for the observed field ``[H, W]``; deterministic for ``(cfg.seed, seed)``.

    With ``cfg.short_points`` a group of short pushes is searched too and the better push of
    the two groups (by the same selection key) is returned."""
    t0 = time.perf_counter()
    s0 = _start_field(field_, task, model)
    g = torch.Generator().manual_seed(
        int(cfg.seed) * 1_000_003 + (0 if seed is None else int(seed))
    )
    drift = _drift(model, s0, cfg, cfg.num_points - 1)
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
