"""Metrics of a pile state (numpy), shared by the env, the tasks and the evaluations.

Success is defined here once: for gather/split the fraction of object centres inside a goal
zone; for spread the fraction of the coarse cells that hold at least half their even share
of the objects. The evaluation cost ``⟨EDF(G), s⟩`` is ``field_cost`` of the field and the
goals' distance field in pixels (``fields.costs.goal_distance_pixels``).
"""

from __future__ import annotations

import numpy as np

from .grid import Grid

NEAR_GOAL = 0.02  # m: a leftover object this close to a goal zone is a near miss
NEAR_SIDE = 0.035  # m: ... this close to a workspace side is hard to get behind


def _xy(object_xy) -> np.ndarray:
    return np.asarray(object_xy, dtype=np.float64).reshape(-1, 2)


def objects_in_goals(object_xy: np.ndarray, goals: list[dict]) -> np.ndarray:
    """Boolean ``[K]``: whether each object's centre lies inside any goal box."""
    xy = _xy(object_xy)
    inside = np.zeros(len(xy), dtype=bool)
    for g in goals:
        c = np.asarray(g["center"], dtype=np.float64)
        h = np.asarray(g["half_size"], dtype=np.float64)
        inside |= np.all(np.abs(xy - c) <= h, axis=1)
    return inside


def spread_counts(object_xy: np.ndarray, grid: Grid, cells: tuple[int, int]) -> np.ndarray:
    """Objects per coarse cell ``[cx, cy]`` (objects outside the workspace count nowhere)."""
    xy = _xy(object_xy)
    counts, _, _ = np.histogram2d(
        xy[:, 0], xy[:, 1], bins=cells, range=[[grid.x_min, grid.x_max], [grid.y_min, grid.y_max]]
    )
    return counts


def success(
    kind: str,
    object_xy: np.ndarray,
    goals: list[dict],
    grid: Grid,
    cells: tuple[int, int] = (4, 4),
) -> float:
    """Task success of object centres ``[K, 2]``: gather/split, the fraction inside a goal
    zone; spread, the fraction of ``cells`` holding at least half their even share."""
    xy = _xy(object_xy)
    if len(xy) == 0:
        raise ValueError("no object positions given")
    if kind == "spread":
        counts = spread_counts(xy, grid, cells)
        return float((counts >= 0.5 * len(xy) / counts.size).mean())
    if not goals:
        raise ValueError(f"task {kind!r} needs goal zones to measure success")
    return float(objects_in_goals(xy, goals).mean())


def field_cost(field: np.ndarray, goal_distance: np.ndarray) -> float:
    """⟨EDF(G), s⟩ in pixel units (the paper's evaluation cost)."""
    return float(np.sum(np.asarray(field, dtype=np.float64) * goal_distance))


def leftover_counts(object_xy: np.ndarray, goals: list[dict], grid: Grid) -> dict[str, int]:
    """Objects outside every goal zone, and how many of them lie within ``NEAR_GOAL`` of a
    zone (Chebyshev distance) or within ``NEAR_SIDE`` of a workspace side."""
    xy = _xy(object_xy)
    gap = np.full(len(xy), np.inf)
    for goal in goals:
        excess = np.abs(xy - np.asarray(goal["center"])) - np.asarray(goal["half_size"])
        gap = np.minimum(gap, np.maximum(excess, 0.0).max(1))
    side = np.minimum.reduce(
        [xy[:, 0] - grid.x_min, grid.x_max - xy[:, 0], xy[:, 1] - grid.y_min, grid.y_max - xy[:, 1]]
    )
    out = gap > 0
    return {
        "outside": int(out.sum()),
        "near_goal": int((out & (gap < NEAR_GOAL)).sum()),
        "near_side": int((out & (side < NEAR_SIDE)).sum()),
    }
