"""The planner interface of the closed loop: what a planner sees before a push
(``Observation``), what it is (``Planner``), and the NFD planners behind it
(``ModelPlanner``)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import ClassVar, Protocol

import numpy as np

from ..planning import Plan, PlannerConfig, Task, plan_push
from ..scene import TASKS


@dataclass(frozen=True)
class Observation:
    """What the loop hands a planner before each push.

    ``field``: the observed density field ``[H, W]`` (what the NFD planners see).
    ``object_poses``: the true object poses ``[K, 3]`` (x, y, yaw) and ``object_radius`` (m)
    the radius of an object's footprint, privileged state for scripted experts and the OC
    baseline (None where nothing gives them, e.g. a photo); ``object_kind`` the env's
    objects (``EnvConfig.objects``: cubes, octahedra, disk; None: not given). Goals and
    obstacles travel in the ``Task``. ``avoid [n, 2, 2]``: start and end points of pushes
    that achieved far less than predicted on a field like this one (the loop's memory of
    its failures; searches choose them last). ``executed``: the episode's pushes so far, the
    field at each waypoint and the blade pose reached there (``planning.adapt.Executed``;
    what a planner that adapts its model learns from)."""

    field: np.ndarray
    object_poses: np.ndarray | None = None
    object_radius: float | None = None
    object_kind: str | None = None
    avoid: np.ndarray | None = None
    executed: tuple = ()


class Planner(Protocol):
    """One push from an observation: the NFD search, a scripted expert or a learned policy.

    ``tasks``: the task kinds it plans (others raise ``ValueError``). ``plan`` returns a
    ``Plan`` whose waypoints ``[T, 3]`` the env executes; deterministic for ``(cfg.seed,
    seed)``."""

    tasks: ClassVar[tuple[str, ...]]

    def plan(
        self, obs: Observation, task: Task, cfg: PlannerConfig, seed: int | None = None
    ) -> Plan: ...


@dataclass(frozen=True)
class ModelPlanner:
    """The NFD planners (rs, opt, curve): ``plan_push`` on the observed field alone; with
    ``init`` (a policy with ``proposals``, ``cfg.init``) its ``cfg.init_proposals`` best
    pushes replace as many random draws."""

    model: object
    init: object | None = None
    tasks: ClassVar[tuple[str, ...]] = TASKS

    def plan(
        self, obs: Observation, task: Task, cfg: PlannerConfig, seed: int | None = None
    ) -> Plan:
        proposals = None
        if self.init is not None and cfg.seeded:
            if task.kind not in self.init.tasks:
                raise ValueError(
                    f"init {cfg.init!r} proposes {', '.join(self.init.tasks)} pushes only, "
                    f"not {task.kind!r}"
                )
            proposals = self.init.proposals(obs, task, cfg, cfg.init_proposals)
        return plan_push(self.field_model(obs, cfg, task.grid), obs.field, task, cfg, seed=seed,
                         proposals=proposals, avoid=obs.avoid)  # fmt: skip

    def with_model(self, model) -> ModelPlanner:
        """This planner (its ``init``) through another ``model``."""
        return replace(self, model=model)

    def field_model(self, obs: Observation, cfg: PlannerConfig, grid=None):
        """The model the search scores: a field model itself; a particle model
        (``step_particles``, the DPI baseline) on the observation's true objects behind the
        field interface (``models.dpi.DPIFieldModel``; its footprints box-filtered for the
        gradient searches), ``ValueError`` where the observation has no object poses."""
        if not hasattr(self.model, "step_particles"):
            return self.model
        from ..models.dpi import DPIFieldModel

        if obs.object_poses is None or obs.object_radius is None:
            raise ValueError(f"{self.model.label} plans from the true object poses: none observed")
        field_model = DPIFieldModel(self.model, grid, differentiable=cfg.planner != "rs")
        kind = obs.object_kind or "cubes"
        return field_model.observe(obs.field, obs.object_poses, float(obs.object_radius), kind)
