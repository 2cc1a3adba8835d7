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
    "render_pusher": "rasterize",
    "render_pusher_dense": "rasterize",
    "distance_field": "distance",
    "geodesic_distance_field": "distance",
    "voronoi_labels": "distance",
    "gather_cost": "costs",
    "split_cost": "costs",
    "spread_cost": "costs",
    "obstacle_cost": "costs",
    "cell_masses": "costs",
    "PileEnv": "sim.env",
    "EnvConfig": "sim.env",
    "NFDModel": "model",
    "DVFModel": "baselines",
    "TransitionDataset": "dataset",
    "bezier_basis": "trajectory",
    "bspline_basis": "trajectory",
    "Task": "tasks",
    "PlannerConfig": "planning",
    "plan_push": "planning",
    "run_episode": "planning",
    "dataset_correlation": "correlation",
    "model_correlation": "correlation",
    "fit_correlation_length": "correlation",
    "MLPDynamics": "correlation",
}


def __getattr__(name: str):
    if name in _LAZY:
        module = importlib.import_module(f".{_LAZY[name]}", __name__)
        return getattr(module, name)
    raise AttributeError(f"module 'nfd_taichi' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_LAZY])


__all__ = ["Grid", *_LAZY]
