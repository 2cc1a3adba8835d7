"""Fitting the model to the episode's own physics from the pushes it has executed.

A push the loop executes shows the model steps of the scene in front of it: the field at
every waypoint and the blade pose reached there (``Executed``; in simulation the env's
``info["fields"]`` and ``info["reached"]``, on a robot the perceived field at each
waypoint). ``Adapt`` plans through a copy of the model that, before each push, takes
``cfg.adapt_steps`` Adam steps (``cfg.adapt_lr``) on the rollout error over every executed
push of the episode so far; the copy starts from the base weights at each episode, so
nothing learnt in one scene carries into the next.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ..training.data import Transitions
from ..training.loop import unroll_starts, unrolled_loss
from .config import PlannerConfig
from .search import Plan, _Adam
from .task import Task

# model steps a loss window rolls out, fed back, as the planner's rollouts are: longer than
# any push (windows are then the shortest executed push's length, so each is a whole push)
ADAPT_UNROLL = 16


@dataclass(frozen=True)
class Executed:
    """One executed push: the field ``[T+1, H, W]`` at each waypoint (the first after the
    blade is lowered) and the blade pose ``[T+1, 3]`` reached there."""

    fields: np.ndarray
    poses: np.ndarray

    def __post_init__(self) -> None:
        f, p = np.asarray(self.fields), np.asarray(self.poses)
        if f.ndim != 3 or p.shape != (f.shape[0], 3) or f.shape[0] < 2:
            raise ValueError(
                "an executed push needs fields [T+1, H, W] and poses [T+1, 3] with T >= 1, got "
                f"{tuple(f.shape)} and {tuple(p.shape)}"
            )


def executed_transitions(pushes: Sequence[Executed]) -> Transitions:
    """The model steps of ``pushes``: waypoint ``t`` to ``t + 1`` of each push, one episode,
    ``push`` numbering the pushes (``training.data.Transitions``)."""
    if not pushes:
        raise ValueError("no executed push to learn from")
    s_t, s_t1, x_t, x_t1, push, step = [], [], [], [], [], []
    for k, e in enumerate(pushes):
        f = torch.as_tensor(np.asarray(e.fields), dtype=torch.float32)
        x = torch.as_tensor(np.asarray(e.poses), dtype=torch.float32)
        n = f.shape[0] - 1
        s_t.append(f[:-1]), s_t1.append(f[1:]), x_t.append(x[:-1]), x_t1.append(x[1:])
        push.append(np.full(n, k)), step.append(np.arange(n))
    return Transitions(
        s_t=torch.cat(s_t), s_t1=torch.cat(s_t1), x_t=torch.cat(x_t), x_t1=torch.cat(x_t1),
        episode=np.zeros(sum(len(p) for p in push), dtype=np.int64),
        push=np.concatenate(push).astype(np.int64), step=np.concatenate(step).astype(np.int64),
    )  # fmt: skip


def adaptation_loss(model, data: Transitions, unroll: int = ADAPT_UNROLL) -> torch.Tensor:
    """Mean squared error of rollouts (fed back) of ``min(unroll, the shortest push's steps)``
    steps from every step of ``data`` that has as many after it in its push."""
    lengths = np.bincount(data.push)
    steps = int(min(unroll, lengths[lengths > 0].min()))
    starts = unroll_starts(data, steps)
    return unrolled_loss(model, data, starts, steps)


class Adapter:
    """A copy of ``base`` fitted step by step to one episode's executed pushes (Adam state
    kept across the episode's pushes)."""

    def __init__(self, base, lr: float) -> None:
        self.model = copy.deepcopy(base)
        self.params = list(self.model.parameters())
        self.opt = _Adam([p.detach() for p in self.params], lr)

    def fit(self, pushes: Sequence[Executed], steps: int, unroll: int = ADAPT_UNROLL) -> list[float]:
        """``steps`` Adam steps on ``adaptation_loss`` over ``pushes``; the loss before each.
        The weights take gradients during the fit only (a planning search through a frozen
        model is what the search expects)."""
        data = executed_transitions(pushes)
        losses = []
        frozen = [p.requires_grad for p in self.params]
        try:
            for p in self.params:
                p.requires_grad_(True)
            for _ in range(int(steps)):
                loss = adaptation_loss(self.model, data, unroll)
                self.opt.step(list(torch.autograd.grad(loss, self.params)))
                losses.append(float(loss.detach()))
        finally:
            for p, f in zip(self.params, frozen, strict=True):
                p.requires_grad_(f)
        return losses


class Adapt:
    """The NFD search of ``inner`` (a ``ModelPlanner``) through its model fitted to the
    episode's executed pushes (``Observation.executed``): before each push with new executed
    pushes, ``cfg.adapt_steps`` Adam steps at ``cfg.adapt_lr`` on all of them (``Adapter``);
    a new ``Task`` is a new episode, planned from the base weights.

    ``plan`` returns the search's plan with ``adapt_time`` the fitting's seconds, which
    ``planning_time`` includes (the robot waits for both)."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.tasks = inner.tasks
        self._task: Task | None = None
        self._adapter: Adapter | None = None
        self._seen = 0

    def plan(self, obs, task: Task, cfg: PlannerConfig, seed: int | None = None) -> Plan:
        if cfg.adapt_steps is None:
            raise ValueError("Adapt plans with PlannerConfig.adapt_steps set")
        if task is not self._task:  # a new episode: the base weights
            self._task, self._adapter, self._seen = task, None, 0
        executed = tuple(obs.executed or ())
        seconds = 0.0
        if len(executed) > self._seen and cfg.adapt_steps > 0:
            t0 = time.perf_counter()
            if self._adapter is None:
                self._adapter = Adapter(self.inner.model, cfg.adapt_lr)
            self._adapter.fit(executed, cfg.adapt_steps)
            seconds = time.perf_counter() - t0
        self._seen = len(executed)
        inner = self.inner if self._adapter is None else self.inner.with_model(self._adapter.model)
        plan = inner.plan(obs, task, cfg, seed)
        plan.adapt_time = seconds
        plan.planning_time += seconds
        return plan
