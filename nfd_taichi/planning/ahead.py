"""Planning the next push while the robot executes this one.

A robot takes seconds to execute a push (``execution.push_duration``); the search takes
seconds too. ``PlanAhead`` overlaps them: once a push is chosen, it plans the next one on
the field the model predicts after it (``predicted_field``), which in a real loop runs while
the push is being executed; when the field after the push is observed, the ahead search's
best draws (its last Adam step's best, and its plan) seed a short search on it —
``cfg.ahead_iters`` Adam steps over those draws only — so the robot waits for that
refinement alone. The time a push costs the loop is then ``refine + max(execute, ahead)``
instead of ``plan + execute`` (``loop_seconds``).

The ahead search is the configured one (budget, seed of the next push); the refinement's
draws are the ahead proposals (``PlannerConfig.init_proposals`` of them), with the short
group's draws alongside as usual, so its cost is a fraction of a full search. The first push
of an episode, with nothing planned ahead, is a full search.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
import torch

from .config import PlannerConfig
from .scoring import _push_terms, _scene, model_on_grid
from .search import Plan, plan_push
from .task import Task


def predicted_field(model, field_, waypoints: torch.Tensor, task: Task, cfg: PlannerConfig) -> np.ndarray:
    """The field ``[H, W]`` the model predicts after the push ``waypoints [T, 3]`` from
    ``field_``: the search's own rollout of it (``scoring._push_terms``: cropped windows, or
    whole fields less the drift; the obstacle blocked for a mass-conserving model)."""
    poses = torch.as_tensor(waypoints, dtype=torch.float32)[None]
    scene = _scene(model, field_, task, cfg, poses.shape[1] - 1)
    with torch.no_grad():
        terms = _push_terms(model, scene, scene.s0, scene.movable, poses.to(scene.s0.device),
                            scene.drift, cfg)  # fmt: skip
    return terms.final[0].clamp(min=0).cpu().numpy()


def best_draws(trace: list, plan: Plan, count: int) -> torch.Tensor:
    """Control points ``[≤ count, M, 2]``: the plan's push, then the best draws (by the
    search's selection key) of its last Adam step."""
    last = trace[-1]
    order = torch.argsort(last["keys"])[: max(0, count - 1)]
    return torch.cat([plan.control_points[None], last["controls"][order, 0]])


@dataclass
class _Ahead:
    task: Task
    proposals: torch.Tensor
    seconds: float


class PlanAhead:
    """The NFD search of ``inner`` (a ``ModelPlanner``), planning each push ahead on the
    predicted field and refining it on the observed one (``cfg.ahead_iters`` steps).

    ``plan`` returns the refined plan with ``planning_time`` the refinement's seconds (what
    the robot waits for) and ``ahead_time`` the ahead search's (run while the previous push
    executes); then it plans the next push ahead before returning."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.tasks = inner.tasks
        self._ahead: _Ahead | None = None

    def plan(self, obs, task: Task, cfg: PlannerConfig, seed: int | None = None) -> Plan:
        if cfg.ahead_iters is None:
            raise ValueError("PlanAhead plans with PlannerConfig.ahead_iters set")
        ahead = self._ahead if self._ahead is not None and self._ahead.task is task else None
        if ahead is None:  # the episode's first push: a full search
            plan = self.inner.plan(obs, task, cfg, seed)
        else:
            refine = replace(cfg, samples=len(ahead.proposals), refine=len(ahead.proposals),
                             iters=cfg.ahead_iters)  # fmt: skip
            model = self.inner.field_model(obs, cfg, task.grid)
            plan = plan_push(model, obs.field, task, refine, seed=seed,
                             proposals=ahead.proposals, avoid=obs.avoid)  # fmt: skip
            plan.ahead_time = ahead.seconds
        self._ahead = None if plan.stay else self._plan_next(obs, task, cfg, plan, seed)
        return plan

    def _plan_next(self, obs, task: Task, cfg: PlannerConfig, plan: Plan, seed) -> _Ahead:
        t0 = time.perf_counter()
        model = model_on_grid(self.inner.field_model(obs, cfg, task.grid), task.grid)
        after = predicted_field(model, obs.field, plan.waypoints, task, cfg)
        trace: list = []
        nxt = plan_push(model, after, task, cfg, seed=None if seed is None else seed + 1,
                        trace=trace)  # fmt: skip
        proposals = best_draws(trace, nxt, cfg.init_proposals) if trace else nxt.control_points[None]
        return _Ahead(task, proposals, time.perf_counter() - t0)


def loop_seconds(pushes: list[dict]) -> list[float]:
    """Seconds each executed push costs the loop, from a record's push entries
    (``planning_time``, ``execution_time``, ``ahead_time`` where planned ahead): the robot
    waits for the plan, then executes it while the next push is planned ahead, so a push
    costs its planning plus the longer of its execution and the next push's ahead search
    (plus its execution alone for a loop without one)."""
    out = []
    for k, p in enumerate(pushes):
        if p.get("stay"):
            break
        nxt = pushes[k + 1] if k + 1 < len(pushes) else {}
        out.append(p["planning_time"] + max(p["execution_time"], nxt.get("ahead_time") or 0.0))
    return out
