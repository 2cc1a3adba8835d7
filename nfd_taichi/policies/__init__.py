"""Planners behind one interface, run by the same closed loop (``evaluation.run_episode``):
the NFD search through the learned model (``ModelPlanner``: rs, opt, curve) and planners
without it (``planning.POLICIES``): the scripted ``expert`` with the true object positions,
the ``transporter`` policy learned from its pushes (a Transporter-style net on the field and
the goal and obstacle masks, ``policies.transporter``), the ``diffusion`` policy learned
from the same pushes (``policies.diffusion``), and ``oc-rs``, the same
random-shooting search through the object-centric analytic model (``OCPlanner``,
``models.oc``) on those positions (``oc-opt``: the Adam search through its soft form,
``SoftOCPlanner``).

A planner is an object with ``tasks`` (the task kinds it plans) and
``plan(Observation, Task, PlannerConfig, seed) -> Plan``; ``make_planner(name, model, cfg)``
builds the one a ``PlannerConfig.planner`` names (a policy from ``POLICY_CLASSES`` by its
``for_model(model, cfg)``; the NFD search seeded by the learned policy where ``cfg.init``
says so).
"""

from __future__ import annotations

from ..planning import ALL_PLANNERS, PLANNERS, PlannerConfig
from .base import ModelPlanner, Observation, Planner
from .diffusion import DiffusionPlanner
from .expert import ExpertPlanner
from .oc import OCPlanner, SoftOCPlanner
from .transporter import TransporterPlanner

# name -> class with ``tasks`` and ``for_model(model, cfg)``: one entry a name of
# ``planning.POLICIES`` (which PlannerConfig accepts without importing this package)
POLICY_CLASSES = {
    "expert": ExpertPlanner,
    "transporter": TransporterPlanner,
    "diffusion": DiffusionPlanner,
    "oc-rs": OCPlanner,
    "oc-opt": SoftOCPlanner,
}


def planner_tasks(name: str) -> tuple[str, ...]:
    """The task kinds planner ``name`` plans; ``ValueError`` for an unknown name."""
    if name in PLANNERS:
        return ModelPlanner.tasks
    if name in POLICY_CLASSES:
        return POLICY_CLASSES[name].tasks
    raise ValueError(f"unknown planner {name!r}: expected one of {ALL_PLANNERS}")


def check_task(name: str, kind: str) -> None:
    """``ValueError`` unless planner ``name`` plans task ``kind``."""
    tasks = planner_tasks(name)
    if kind not in tasks:
        raise ValueError(f"planner {name!r} plans {', '.join(tasks)} only, not {kind!r}")


def make_planner(name: str, model, cfg: PlannerConfig | None = None) -> Planner:
    """The planner ``name`` (a ``PlannerConfig.planner``) for ``model``: the NFD search
    through it (seeded by the learned policy where ``cfg.init`` names it), or a policy
    pushing the blade it renders on its grid's env (the learned one from
    ``cfg.policy_checkpoint``, the shipped one where it is None: ``ValueError`` where the
    file is missing or damaged)."""
    planner_tasks(name)  # a known name
    if name in PLANNERS:
        init = None
        if cfg is not None and cfg.init != "none":
            init = POLICY_CLASSES[cfg.init].for_model(model, cfg)
        if cfg is not None and cfg.ahead_iters is not None:
            if init is not None:
                raise ValueError("a search planned ahead is seeded by its ahead draws: use init none")
            if cfg.adapt_steps is not None:
                raise ValueError(
                    "a push planned ahead is planned before the push it follows is observed, "
                    "so the model cannot adapt to it first: use ahead_iters or adapt_steps"
                )
            from ..planning.ahead import PlanAhead

            return PlanAhead(ModelPlanner(model))
        if cfg is not None and cfg.adapt_steps is not None:
            if hasattr(model, "step_particles"):
                raise ValueError(f"{model.label} plans from the true objects: it does not adapt")
            from ..planning.adapt import Adapt

            return Adapt(ModelPlanner(model, init))
        return ModelPlanner(model, init)
    return POLICY_CLASSES[name].for_model(model, cfg)


def own_model_label(name: str) -> str | None:
    """The label of the model planner ``name`` brings itself (``model_label``: OC, a
    policy, the expert's true positions); None for a planner through the model it is given."""
    return getattr(POLICY_CLASSES.get(name), "model_label", None)


def planner_model_label(name: str, model) -> str:
    """The dynamics model planner ``name`` plans with, for tables: its own
    (``own_model_label``), else ``model``'s label."""
    return own_model_label(name) or getattr(model, "label", type(model).__name__)


__all__ = [
    "POLICY_CLASSES",
    "DiffusionPlanner",
    "ExpertPlanner",
    "ModelPlanner",
    "OCPlanner",
    "Observation",
    "TransporterPlanner",
    "Planner",
    "SoftOCPlanner",
    "check_task",
    "make_planner",
    "own_model_label",
    "planner_model_label",
    "planner_tasks",
]
