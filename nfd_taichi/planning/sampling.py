"""Random initial pushes that start behind mass still to be moved, and the projection of
control points back into the workspace and the allowed push lengths."""

from __future__ import annotations

import math

import torch

from .config import PlannerConfig, curve_basis
from .task import Task
from .trajectory import CurveBasis, path_length

FEASIBLE_OVERLAP = 0.5  # pixels of blade over an obstacle (or mass, at the start) still "clear"


def downhill_at(task: Task, xy: torch.Tensor) -> torch.Tensor:
    """Unit direction ``[N, 2]`` of steepest descent of the task's planning distance at the
    pixels holding ``xy [N, 2]``: towards the free 16-neighbour with the largest drop per
    metre (the first step of the shortest path round obstacles); zero where nothing drops
    (inside the goals)."""
    from nfd_taichi.kernels.geodesic import STEPS

    grid = task.grid
    d = task.plan_distance.to(xy.dtype)
    if task.obstacle_mask is not None:
        d = d.masked_fill(task.obstacle_mask, math.inf)
    h, w = grid.shape
    ij = grid.world_to_pixel(xy).floor().long()
    i, j = ij[:, 0].clamp(0, h - 1), ij[:, 1].clamp(0, w - 1)
    steps = torch.tensor(STEPS, dtype=torch.long)  # [16, 2]
    ni, nj = i[:, None] + steps[:, 0], j[:, None] + steps[:, 1]
    inside = (ni >= 0) & (ni < h) & (nj >= 0) & (nj < w)
    dn = d[ni.clamp(0, h - 1), nj.clamp(0, w - 1)].masked_fill(~inside, math.inf)
    length = steps.to(xy.dtype).norm(dim=-1)
    drop = (d[i, j][:, None] - dn) / length  # [N, 16]
    best = drop.argmax(-1)
    unit = steps.to(xy.dtype)[best] / length[best][:, None]
    return torch.where(drop.gather(1, best[:, None]) > 0, unit, torch.zeros_like(unit))


def push_directions(task: Task, mass_xy: torch.Tensor, centroid: torch.Tensor, g: torch.Generator):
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
            downhill = downhill_at(task, mass_xy)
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
    if cfg.sampler == "uniform":
        return uniform_controls(task, cfg, margin, g)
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
        parts = [torch.multinomial(w, n - n // 2, replacement=True, generator=g)]
        if n // 2:  # a single draw (a one-draw short group) is the far-first kind
            parts.append(torch.multinomial(near, n // 2, replacement=True, generator=g))
        idx = torch.cat(parts)
    sd = s2.double().flatten()
    centroid = (xy * sd[:, None]).sum(0) / sd.sum() if sd.sum() > 1e-6 else xy.mean(0)
    mass = xy[idx] + (torch.rand(n, 2, generator=g, dtype=torch.float64) - 0.5) * grid.resolution
    d, reach = push_directions(task, mass, centroid, g)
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
    return _controls(start, end, d, length, task, cfg, margin, g)


def seeded(
    ctrl: torch.Tensor,
    proposals: torch.Tensor | None,
    task: Task,
    cfg: PlannerConfig,
    margin: float,
) -> torch.Tensor:
    """Draws ``ctrl [N, M, 2]`` with the last ``k`` replaced by ``proposals [k, P, 2]`` (at
    most N used; ``PlannerConfig.init``), projected as the draws are: control points of the
    search's own curve where ``P == M`` (a diffusion policy's curves for NFD-Curve), else
    ``M`` control points evenly along the chord from the first to the last (a straight push
    for every basis: the Transporter's start and end). The count, and so the budget, is
    unchanged."""
    if proposals is None or len(proposals) == 0:
        return ctrl
    n, m = ctrl.shape[:2]
    k = min(len(proposals), n)
    p = proposals[:k].to(torch.float64)
    if p.shape[1] != m:
        u = torch.linspace(0, 1, m, dtype=torch.float64)[None, :, None]
        p = p[:, :1] + u * (p[:, -1:] - p[:, :1])
    seeds = project(p.float(), task, cfg, curve_basis(cfg), margin)
    return torch.cat([ctrl[: n - k], seeds.to(ctrl.dtype)])


def proposal_groups(proposals: torch.Tensor | None, groups: list[PlannerConfig]) -> list:
    """``proposals [k, P, 2]`` shared out among the search's groups (``[cfg]`` or ``[cfg,
    cfg.short_group()]``): a push whose chord (first to last point) is no longer than the
    short group's longest to it, the others to the long one, as the expert's lengths fall;
    None for a group without any."""
    if proposals is None or len(proposals) == 0:
        return [None] * len(groups)
    length = (proposals[:, -1] - proposals[:, 0]).norm(dim=-1)
    if len(groups) == 1:
        return [proposals]
    short = length <= groups[1].max_length + 1e-9
    return [proposals[~short], proposals[short]]


def uniform_controls(
    task: Task, cfg: PlannerConfig, margin: float, g: torch.Generator
) -> torch.Tensor:
    """Random control points ``[samples, M, 2]`` of the paper's random shooting: start and
    end uniform over the workspace (inside ``margin``), kept where the push length lies in
    ``[min_length, max_length]`` (of 16 candidate pairs a draw); blind to where the mass is."""
    grid, n = task.grid, cfg.samples
    lo = torch.tensor([grid.x_min + margin, grid.y_min + margin], dtype=torch.float64)
    hi = torch.tensor([grid.x_max - margin, grid.y_max - margin], dtype=torch.float64)
    pairs = lo + (hi - lo) * torch.rand(16 * n, 2, 2, generator=g, dtype=torch.float64)
    length = (pairs[:, 1] - pairs[:, 0]).norm(dim=-1)
    fits = (length >= cfg.min_length) & (length <= cfg.max_length)
    # the fitting pairs first, in draw order; any shortfall is scaled into range by project
    order = torch.argsort((~fits).to(torch.int8), stable=True)[:n]
    start, end = pairs[order, 0], pairs[order, 1]
    length = (end - start).norm(dim=-1, keepdim=True).clamp(min=1e-9)
    return _controls(start, end, (end - start) / length, length, task, cfg, margin, g)


def _controls(start, end, d, length, task: Task, cfg: PlannerConfig, margin: float, g):
    """Control points from start to end (straight for rs/opt; for curves the interior points
    bent sideways at random), projected into the workspace and the length range."""
    n = start.shape[0]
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
