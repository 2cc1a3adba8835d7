"""The diffusion policy behind the planner interface: a sampled push that passes the checks.

It plans gather, and split with the union of the goal zones as its goal channel (as the
Transporter does). Each plan draws ``DiffusionConfig.samples`` pushes (Bezier control
points) from noise seeded by ``(cfg.seed, seed)``, projects each into the workspace less
the edge margin and into the length range of its group (short or long, the search's
``sampling.project``), and keeps those whose blade (grown by the expert's clearance) never
covers an obstacle pixel. It executes the first kept draw: a sample of the policy, as
Diffusion Policy executes one (the medoid of the kept draws, the most typical push, repeats
the same push while stragglers lie elsewhere; ``docs/design.md``). ``proposals`` gives the
kept pushes in draw order: the seeds of NFD-Opt / NFD-Curve (``PlannerConfig.init =
"diffusion"``), distinct draws rather than the policy's single best.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import ClassVar

import numpy as np
import torch

from ...planning import Plan, PlannerConfig, Task
from ...planning.config import planning_margin
from ...planning.sampling import project
from ...planning.trajectory import bezier_basis, path_length
from ..base import Observation
from ..expert import ExpertPlanner, _Scene
from ..transporter.labels import net_input
from .checkpoint import load_policy
from .labels import from_action
from .network import DiffusionNet
from .training import ddim_scheduler, sample_actions


@dataclass(frozen=True)
class DiffusionPlanner:
    """The learned push sampler behind the planner interface (this module's docstring).
    Lengths in metres."""

    net: DiffusionNet
    pusher_length: float = 0.05
    pusher_thickness: float = 0.01
    record: dict = field(default_factory=dict, compare=False, repr=False)
    tasks: ClassVar[tuple[str, ...]] = ("gather", "split")
    model_label: ClassVar[str] = "none (learned policy)"

    @classmethod
    def for_model(cls, model, cfg: PlannerConfig | None = None) -> DiffusionPlanner:
        """The policy of ``cfg.policy_checkpoint`` (None, or no ``cfg``: the shipped one)
        pushing the blade ``model`` renders (``ValueError`` for a missing or damaged one)."""
        net, record = load_policy(None if cfg is None else cfg.policy_checkpoint)
        ddim_scheduler(net.config, net.config.sample_steps)  # imported here, not in a plan
        return cls(net, float(model.pusher_length), float(model.pusher_thickness), record=record)

    @property
    def geometry(self) -> ExpertPlanner:
        return ExpertPlanner(self.pusher_length, self.pusher_thickness)

    def samples(
        self, obs: Observation, task: Task, cfg: PlannerConfig, n: int, seed: int | None = None
    ) -> torch.Tensor:
        """``n`` sampled pushes' control points ``[n, ctrl, 2]`` (world, float64), as drawn."""
        if task.kind not in self.tasks:
            raise ValueError(
                f"the diffusion policy plans {', '.join(self.tasks)} only, not {task.kind!r}"
            )
        if tuple(task.grid.shape) != self.net.shape:
            raise ValueError(
                f"the diffusion policy was trained on {self.net.shape} grids, not {task.grid.shape}"
            )
        x = net_input(obs.field, task.goal_mask, task.obstacle_mask)[None]
        g = torch.Generator().manual_seed(int(cfg.seed) * 1_000_003 + int(seed or 0))
        a = sample_actions(self.net, x, int(n), g)[0].double()
        return from_action(task.grid, a)

    def pushes(
        self, obs: Observation, task: Task, cfg: PlannerConfig, n: int, seed: int | None = None
    ) -> list:
        """Of ``n`` draws, those that pass the checks once projected: ``(control points
        [ctrl, 2], waypoints [T, 3])`` in draw order."""
        ctrl = self.samples(obs, task, cfg, n, seed).float()
        margin = planning_margin(self, cfg)
        scene = _Scene.of(task, np.zeros((0, 2)), 0.0, margin)
        geo = self.geometry
        degree = ctrl.shape[1] - 1
        short = cfg.short_group()
        long_basis = bezier_basis(degree, cfg.num_points)
        length = path_length(long_basis.points(ctrl))
        out = []
        for i in range(len(ctrl)):
            group = short if short is not None and float(length[i]) <= short.max_length else cfg
            group = replace(group, planner="curve", degree=degree)
            basis = bezier_basis(degree, group.num_points)
            c = project(ctrl[i : i + 1], task, group, basis, margin)
            wp = basis.poses(c)[0].double().numpy()
            if (
                len(scene.obstacle)
                and geo.blade_hits(geo.swept(wp), scene.obstacle, geo.clearance).any()
            ):
                continue
            out.append((c[0].double().numpy(), wp))
        return out

    def proposals(self, obs: Observation, task: Task, cfg: PlannerConfig, k: int) -> torch.Tensor:
        """Control points ``[n, ctrl, 2]`` (n ≤ k) of ``k`` draws that pass the checks: NFD's
        seeds (twice ``k`` are drawn, as some fail)."""
        found = self.pushes(obs, task, cfg, 2 * k)[:k]
        if not found:
            return torch.zeros(0, self.net.config.ctrl, 2)
        return torch.as_tensor(np.stack([c for c, _ in found]), dtype=torch.float32)

    def plan(
        self, obs: Observation, task: Task, cfg: PlannerConfig, seed: int | None = None
    ) -> Plan:
        """The first of the draws that pass the checks (deterministic for ``(cfg.seed,
        seed)``); where none does, the expert's shortest push at the centre (``feasible``
        False)."""
        t0 = time.perf_counter()
        found = self.pushes(obs, task, cfg, self.net.config.samples, seed)
        feasible = bool(found)
        if found:
            ctrl, wp = found[0]
        else:
            scene = _Scene.of(task, np.zeros((0, 2)), 0.0, planning_margin(self, cfg))
            ctrl, wp = self.geometry._fallback(scene, cfg)
        return Plan(
            waypoints=torch.as_tensor(wp, dtype=torch.float32),
            control_points=torch.as_tensor(ctrl, dtype=torch.float32),
            predicted_cost=None,
            initial_cost=None,
            planning_time=time.perf_counter() - t0,
            feasible=feasible,
        )
