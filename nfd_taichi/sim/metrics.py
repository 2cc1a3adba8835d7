"""Evaluation metrics of a pile state: goal success from poses, EDF cost from the field."""

from __future__ import annotations

import numpy as np

from ..grid import Grid


def goal_distance_pixels(goal_mask: np.ndarray, grid: Grid) -> np.ndarray:
    """Euclidean distance of every pixel centre to the goal mask, in pixels (0 inside)."""
    mask = np.asarray(goal_mask, dtype=bool)
    if not mask.any():
        raise ValueError("goal mask is empty: no pixel centre lies inside any goal zone")
    import torch  # local: only the cost needs the Taichi distance kernel

    from ..distance import distance_field
    from ..ti_runtime import ensure_taichi

    ensure_taichi()
    edf = distance_field(torch.from_numpy(mask), grid, dtype=torch.float64)
    return edf.numpy() / grid.resolution


def field_cost(field: np.ndarray, goal_distance: np.ndarray) -> float:
    """⟨EDF(G), s⟩ in pixel units (the paper's evaluation cost)."""
    return float(np.sum(np.asarray(field, dtype=np.float64) * goal_distance))


def objects_in_goals(object_xy: np.ndarray, goals: list[dict]) -> np.ndarray:
    """Boolean ``[K]``: whether each object's centre lies inside any goal box."""
    xy = np.asarray(object_xy, dtype=np.float64).reshape(-1, 2)
    inside = np.zeros(len(xy), dtype=bool)
    for g in goals:
        c = np.asarray(g["center"], dtype=np.float64)
        h = np.asarray(g["half_size"], dtype=np.float64)
        inside |= np.all(np.abs(xy - c) <= h, axis=1)
    return inside


def success_fraction(object_xy: np.ndarray, goals: list[dict]) -> float:
    """Fraction of objects whose centre is inside a goal zone (NaN when there are no goals)."""
    if not goals or len(object_xy) == 0:
        return float("nan")
    return float(objects_in_goals(object_xy, goals).mean())
