"""Push planning through a learned field dynamics model (paper §3.4).

``config`` (planner choice and budget), ``trajectory`` (Bezier/B-spline bases from control
points to SE(2) waypoints), ``task`` (the gather/split/spread objective of Eq. 2-3),
``sampling`` (initial pushes behind mass), ``scoring`` (a push's rollout, objective and
selection key), ``search`` (draw, refine by Adam, pick). Nothing here runs pybullet or
parses a command line.
"""

from .config import (
    ALL_PLANNERS,
    MODEL_SEARCHES,
    PLANNERS,
    POLICIES,
    PlannerConfig,
    config_for_model,
    search_of,
)
from .search import Plan, model_on_grid, plan_push, predicted_cost
from .task import Task, Weights

__all__ = [
    "ALL_PLANNERS",
    "MODEL_SEARCHES",
    "PLANNERS",
    "POLICIES",
    "Plan",
    "PlannerConfig",
    "Task",
    "Weights",
    "config_for_model",
    "model_on_grid",
    "plan_push",
    "predicted_cost",
    "search_of",
]
