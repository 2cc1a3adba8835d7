"""The learned policy behind the planner interface: its best push that passes the checks.

It plans gather, and split on the union of the goal zones as its goal channel: a task the
policy never saw, run to measure whether a model-free policy transfers across tasks (spread
has no goal mask to give it). It scores the top start pixels × the top end pixels of each by
log p(start) + log p(end | start), p(end | start) summed over the rotations. A straight
push's heading is its chord's, so the rotation shapes the score but adds no choice; and with
features that turn with the scene, turning the scene carries each rotation's heatmap along
without changing its index, so the index cannot follow an absolute heading anyway (in
Ravens it is the relative rotation of pick and place, zero for a straight push). It
executes the best straight push from start to end whose waypoints pass the expert's
constraints: inside the workspace less the edge margin, length in the short or long group's
range (lengthened by starting farther back, cut at ``max_length``), spacing within
``PlannerConfig.spacing_range``, yaw along the path and the blade (grown by the expert's
clearance) never over an obstacle pixel. ``proposals`` gives the top-k such pushes as
start/end pairs: the draws that seed NFD-Opt / NFD-Curve (``PlannerConfig.init =
"transporter"``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import torch

from ...planning import Plan, PlannerConfig, Task
from ...planning.config import planning_margin
from ..base import Observation
from ..expert import ExpertPlanner, _least_length, _Scene
from .checkpoint import load_policy
from .labels import net_input
from .network import TransporterNet

WIDENING = (1, 4, 16)  # the starts and ends scored, × the planner's, until k pushes pass


class _Scores:
    """One scene's policy scores: log p(start) over the allowed start pixels, and each
    start's log p(end | start) computed the first time a set of pairs includes it."""

    def __init__(self, net, x, xy, att, allowed: int, width: int) -> None:
        self.net, self.x, self.xy, self.att = net, x, xy, att
        self.allowed, self.width = allowed, width
        self.ends_of: dict[int, torch.Tensor] = {}  # start pixel -> log p(end | start) [H·W]

    def pairs(self, starts: int, ends: int) -> list:
        """``(log-probability, start xy, end xy)`` of the ``starts`` best start pixels × the
        ``ends`` best end pixels of each, best first."""
        w = self.width
        with torch.no_grad():
            top = torch.topk(self.att, min(starts, self.allowed or 1))
            new = [i for i in top.indices.tolist() if i not in self.ends_of]
            if new:
                idx = torch.tensor(new)
                ij = torch.stack([idx // w, idx % w], 1).to(torch.float32) + 0.5
                tr = self.net.transport_many(self.x, ij)  # [S, R, H, W]
                tr = torch.log_softmax(tr.flatten(1), 1).view(len(new), tr.shape[1], -1)
                # p(end | start): summed over the rotations (the push's heading is its chord's)
                self.ends_of.update(zip(new, torch.logsumexp(tr, 1), strict=True))
            tr = torch.stack([self.ends_of[i] for i in top.indices.tolist()])
            best = torch.topk(tr, min(ends, tr.shape[1]), dim=1)
        out = []
        for si, start in enumerate(top.indices.tolist()):
            s_xy = self.xy[start].numpy()
            for v, idx in zip(best.values[si].tolist(), best.indices[si].tolist(), strict=True):
                out.append((float(top.values[si]) + v, s_xy, self.xy[idx].numpy()))
        out.sort(key=lambda c: -c[0])
        return out


@dataclass(frozen=True)
class TransporterPlanner:
    """The learned push policy behind the planner interface (this module's docstring).
    Lengths in metres; ``starts`` start pixels × ``ends`` end pixels of each are scored."""

    net: TransporterNet
    pusher_length: float = 0.05
    pusher_thickness: float = 0.01
    starts: int = 8
    ends: int = 16
    record: dict = field(default_factory=dict, compare=False, repr=False)
    # split: the goal channel holds both zones (the trained task is gather)
    tasks: ClassVar[tuple[str, ...]] = ("gather", "split")
    model_label: ClassVar[str] = "none (learned policy)"

    @classmethod
    def for_model(cls, model, cfg: PlannerConfig | None = None) -> TransporterPlanner:
        """The policy of ``cfg.policy_checkpoint`` (None, or no ``cfg``: the shipped one)
        pushing the blade ``model`` renders (``ValueError`` for a missing or damaged one)."""
        net, record = load_policy(None if cfg is None else cfg.policy_checkpoint)
        return cls(net, float(model.pusher_length), float(model.pusher_thickness), record=record)

    @property
    def geometry(self) -> ExpertPlanner:
        """The expert's blade geometry and push helpers for this blade."""
        return ExpertPlanner(self.pusher_length, self.pusher_thickness)

    def scores(self, obs: Observation, task: Task, cfg: PlannerConfig) -> tuple[_Scores, _Scene]:
        """The policy's scores of one scene (``_Scores``: the attention computed here, each
        start's end scores when first asked for) and the scene the checks run on."""
        if task.kind not in self.tasks:
            raise ValueError(
                f"the transporter policy plans {', '.join(self.tasks)} only, not {task.kind!r}"
            )
        grid = task.grid
        h, w = grid.shape
        if h % 8 or w % 8:
            raise ValueError(f"the policy runs on grids of sides divisible by 8, not {grid}")
        margin = planning_margin(self, cfg)
        scene = _Scene.of(task, np.zeros((0, 2)), 0.0, margin)
        x = net_input(obs.field, task.goal_mask, task.obstacle_mask)[None]
        with torch.no_grad():
            att = torch.log_softmax(self.net.attention(x).flatten(), 0)
            X, Y = (a.flatten() for a in grid.pixel_centers(torch.float64))
            xy = torch.stack([X, Y], 1)
            ok = torch.as_tensor(scene.inside(xy.numpy()))
            if task.obstacle_mask is not None:
                ok &= ~task.obstacle_mask.flatten()
            att = att.masked_fill(~ok, -math.inf)
        return _Scores(self.net, x, xy, att, int(ok.sum()), w), scene

    def candidates(
        self, obs: Observation, task: Task, cfg: PlannerConfig, starts: int | None = None,
        ends: int | None = None,
    ) -> tuple[list, _Scene]:  # fmt: skip
        """The pushes of the ``starts`` best start pixels × the ``ends`` best end pixels of
        each (default: the planner's), scored ``(log-probability, start xy, end xy)``, best
        first, and the scene the checks run on."""
        scores, scene = self.scores(obs, task, cfg)
        return scores.pairs(self.starts if starts is None else int(starts),
                            self.ends if ends is None else int(ends)), scene  # fmt: skip

    def _straight(self, scene: _Scene, start: np.ndarray, end: np.ndarray, cfg: PlannerConfig):
        """``(vertices [2, 2], waypoints [T, 3])`` of the straight push from ``start`` towards
        ``end`` with the length in range and every check passed, or None."""
        geo = self.geometry
        d = end - start
        length = float(np.hypot(*d))
        if length < 1e-6:
            return None
        u = d / length
        least = _least_length(cfg, length)
        if length < least:  # start farther back, where the table allows
            start = end - least * u
            if not scene.inside(start[None]).all():
                start = np.clip(start, scene.lo, scene.hi)
                end = start + least * u
        length = float(np.clip(np.hypot(*(end - start)), least, cfg.max_length))
        end = start + length * u
        vertices = np.stack([start, end])
        if not scene.inside(vertices).all():
            return None
        wp = ExpertPlanner._waypoints(geo, list(vertices), cfg)
        if (
            len(scene.obstacle)
            and geo.blade_hits(geo.swept(wp), scene.obstacle, geo.clearance).any()
        ):
            return None
        return vertices, wp

    def pushes(self, obs: Observation, task: Task, cfg: PlannerConfig, k: int) -> list:
        """The ``k`` best pushes that pass the checks: ``(log-probability, vertices,
        waypoints)``, best first (fewer where fewer pass)."""
        checked: dict = {}  # (start, end) -> the push, or None where it fails the checks
        scores, scene = self.scores(obs, task, cfg)
        # where too few of the best pushes pass (a straight push round an obstacle), widen
        # the starts and ends scored: the policy's best pushes among those that pass
        for widen in WIDENING:
            found = []
            for score, s, e in scores.pairs(self.starts * widen, self.ends * widen):
                key = (*s.tolist(), *e.tolist())
                if key not in checked:
                    checked[key] = self._straight(scene, s, e, cfg)
                if checked[key] is not None:
                    found.append((score, *checked[key]))
                    if len(found) >= k:
                        return found
        return found

    def proposals(self, obs: Observation, task: Task, cfg: PlannerConfig, k: int) -> torch.Tensor:
        """Start/end points ``[n, 2, 2]`` (n ≤ k) of the ``k`` best pushes: NFD's seeds."""
        found = self.pushes(obs, task, cfg, k)
        if not found:
            return torch.zeros(0, 2, 2)
        return torch.as_tensor(np.stack([v for _, v, _ in found]), dtype=torch.float32)

    def plan(
        self, obs: Observation, task: Task, cfg: PlannerConfig, seed: int | None = None
    ) -> Plan:
        """The best push that passes the checks (deterministic: the seed is part of the
        interface only); where none does, the expert's shortest push at the centre
        (``feasible`` False)."""
        t0 = time.perf_counter()
        found = self.pushes(obs, task, cfg, 1)
        feasible = bool(found)
        if found:
            _, vertices, wp = found[0]
        else:
            scene = _Scene.of(task, np.zeros((0, 2)), 0.0, planning_margin(self, cfg))
            vertices, wp = self.geometry._fallback(scene, cfg)
        return Plan(
            waypoints=torch.as_tensor(wp, dtype=torch.float32),
            control_points=torch.as_tensor(vertices, dtype=torch.float32),
            predicted_cost=None,
            initial_cost=None,
            planning_time=time.perf_counter() - t0,
            feasible=feasible,
        )
