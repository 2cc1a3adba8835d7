"""A planned push as a robot controller runs it: the time of each waypoint and the JSON push
file, in the table frame (the grid's world frame, metres; yaw in radians, the direction the
blade faces and pushes, its length along ``(−sin yaw, cos yaw)``).

The timing follows the simulator's rule (``sim.env.segment_steps``, without its rounding to
physics steps): between consecutive waypoints the blade moves linearly, with its centre and
its tips at most ``push_speed``. The pusher is lowered at the first waypoint from
``lower_height`` above its pushing height and lifted the same way after the last, at
``lower_speed``. No pybullet here: this is the path from a photo to a robot.
"""

from __future__ import annotations

import math

import numpy as np

from .grid import Grid

# the simulator's defaults (EnvConfig; equal by tests/test_perception.py)
PUSH_SPEED = 0.1  # m/s
LOWER_HEIGHT = 0.03  # m
LOWER_SPEED = 0.3  # m/s
PUSH_FILE_FORMAT = "nfd-push/1"


def waypoint_times(waypoints, push_speed: float, pusher_length: float) -> np.ndarray:
    """Seconds ``[T]`` from the first waypoint to each one of a push ``[T, 3]``: each segment
    takes ``max(centre travel, blade-tip arc) / push_speed``."""
    w = np.asarray(waypoints, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != 3 or len(w) == 0 or not np.isfinite(w).all():
        raise ValueError(f"waypoints must be finite [T, 3] (x, y, yaw), got shape {w.shape}")
    if not (math.isfinite(push_speed) and push_speed > 0):
        raise ValueError(f"push_speed must be positive, got {push_speed}")
    d = np.diff(w, axis=0)
    turn = np.abs((d[:, 2] + np.pi) % (2 * np.pi) - np.pi)
    travel = np.maximum(np.hypot(d[:, 0], d[:, 1]), turn * pusher_length / 2)
    return np.concatenate([[0.0], np.cumsum(travel / push_speed)])


def push_duration(
    waypoints,
    pusher_length: float,
    push_speed: float = PUSH_SPEED,
    lower_height: float = LOWER_HEIGHT,
    lower_speed: float = LOWER_SPEED,
) -> float:
    """Seconds a robot takes to execute a push ``[T, 3]``: lowering the blade, the waypoints
    (``waypoint_times``) and lifting it again."""
    if not (math.isfinite(lower_speed) and lower_speed > 0 and lower_height >= 0):
        raise ValueError(f"lower_speed must be positive and lower_height >= 0, got "
                         f"{lower_speed}, {lower_height}")  # fmt: skip
    lowering = 2 * lower_height / lower_speed
    return float(waypoint_times(waypoints, push_speed, pusher_length)[-1]) + lowering


def push_file(
    waypoints,
    grid: Grid,
    *,
    pusher_length: float,
    pusher_thickness: float,
    push_speed: float = PUSH_SPEED,
    lower_height: float = LOWER_HEIGHT,
    lower_speed: float = LOWER_SPEED,
    **extra,
) -> dict:
    """The JSON-ready push a controller executes: ``waypoints`` as rows ``[t, x, y, yaw]``,
    the blade, the speeds and the workspace; ``extra`` (planner, costs, sources) is kept."""
    w = np.asarray(waypoints, dtype=np.float64)
    t = waypoint_times(w, push_speed, pusher_length)
    inside = grid.contains(w[:, :2])
    if not inside.all():
        k = int(np.argmin(inside))
        raise ValueError(f"waypoint {k} at {w[k, :2].round(4).tolist()} lies outside the workspace")
    return {
        "format": PUSH_FILE_FORMAT,
        "frame": "table frame of the workspace grid: x, y in metres; yaw in radians, the "
        "direction the blade faces and pushes (its length along (-sin yaw, cos yaw))",
        "columns": ["t", "x", "y", "yaw"],
        "waypoints": np.c_[t, w].tolist(),
        "duration": float(t[-1]),
        "motion": "linear between consecutive waypoints; lower the blade at the first "
        "waypoint and lift it after the last",
        "pusher": {"length": float(pusher_length), "thickness": float(pusher_thickness)},
        "push_speed": float(push_speed),
        "lower_height": float(lower_height),
        "lower_speed": float(lower_speed),
        "workspace": grid.to_dict(),
        **extra,
    }
