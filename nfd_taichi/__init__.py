"""nfd_taichi: Neural Field Dynamics for granular pile pushing.

Public names are imported lazily (PEP 562) so ``import nfd_taichi`` stays cheap and never
initialises Taichi or PyBullet; each name is resolved from its module on first access.
"""

from __future__ import annotations

import importlib

from .grid import Grid

__version__ = "0.1.0"

# public name -> module (relative to this package) that defines it
_LAZY = {
    "ensure_taichi": "ti_runtime",
    "render_pusher": "fields.rasterize",
    "render_pusher_dense": "fields.rasterize",
    "distance_field": "fields.distance",
    "geodesic_distance_field": "fields.distance",
    "voronoi_labels": "fields.distance",
    "gather_cost": "fields.costs",
    "split_cost": "fields.costs",
    "spread_cost": "fields.costs",
    "obstacle_cost": "fields.costs",
    "cell_masses": "fields.costs",
    "sample_scene": "scene",
    "PileEnv": "sim.env",
    "PileGymEnv": "sim.gym_env",
    "density_from_image": "perception.density",
    "Calibration": "perception.calibration",
    "calibrate_from_corners": "perception.calibration",
    "EnvConfig": "sim.env",
    "NFDModel": "models.nfd",
    "DVFModel": "models.dvf",
    "MLPDynamics": "models.mlp",
    "load_model": "models",
    "TransitionDataset": "data.dataset",
    "bezier_basis": "planning.trajectory",
    "bspline_basis": "planning.trajectory",
    "Task": "planning.task",
    "PlannerConfig": "planning.config",
    "plan_push": "planning.search",
    "run_episode": "evaluation.episode",
    "dataset_correlation": "analysis.curves",
    "model_correlation": "analysis.curves",
    "fit_correlation_length": "analysis.fit",
}


try:  # the Gymnasium ids (nfd_taichi/PileGather-v0, ...); gymnasium is a dependency
    from .gym_registration import register_envs as _register_envs

    _register_envs()
except ImportError:  # pragma: no cover - an install without gymnasium keeps the rest
    pass


def __getattr__(name: str):
    if name in _LAZY:
        module = importlib.import_module(f".{_LAZY[name]}", __name__)
        return getattr(module, name)
    raise AttributeError(f"module 'nfd_taichi' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_LAZY])


__all__ = ["Grid", *_LAZY]
