"""The scene a pile task is posed in: goal zones, obstacles and a random draw of both.

Goals and obstacles travel as plain dicts (JSON records, ``PileEnv.reset`` options):
a goal is ``{"center": (x, y), "half_size": (hx, hy)}`` (metres); an obstacle is
``{"shape": "cylinder", "center", "radius", "height"}`` or
``{"shape": "box", "center", "half_size", "yaw", "height"}``. This module validates them,
rasterizes them to masks and samples random scenes; the env and the tasks both use it.
"""

from __future__ import annotations

import math

import numpy as np

from .grid import Grid

TASKS = ("gather", "split", "spread")
# object kinds and their default sizes (m): cube edge, octahedron tip to tip, disk diameter,
# bean length (here, not in sim/, so that callers without pybullet can name them)
DEFAULT_SIZES = {"cubes": 0.01, "octahedra": 0.006, "disk": 0.08, "beans": 0.008}
# the training scene's object mass (kg, a cube of the default size) and lateral friction
DEFAULT_MASS, DEFAULT_FRICTION = 0.01, 0.5
GOALS_PER_TASK = {"gather": 1, "split": 2, "spread": 0}
GOAL_HALF_SIZE = 0.06  # 12 cm × 12 cm goal zones, as in the paper's appendix
OBSTACLE_RADIUS = 0.02
PILE_SPREAD = 0.04
# the "far" evaluation setting: pile and goal centres at least this fraction of the workspace's
# shorter side apart (0.3 m in the 0.4 m workspace, where opposite corners are at most
# 0.375 m apart; the shorter side, not the diagonal, so that every rectangle can place it)
FAR_FRACTION = 0.75


def far_distance(grid: Grid, fraction: float = FAR_FRACTION) -> float:
    """The "far" setting's least pile-goal distance (m) on ``grid``: ``fraction`` of its
    shorter side."""
    return fraction * min(grid.sides)


def check_goal(goal: dict, grid: Grid) -> dict:
    """A validated copy ``{"center": (x, y), "half_size": (hx, hy)}``; zones must lie inside the
    workspace and cover at least one pixel centre."""
    try:
        cx, cy = (float(v) for v in goal["center"])
        hx, hy = (float(v) for v in goal["half_size"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(
            f"a goal zone needs 'center' (x, y) and 'half_size' (hx, hy): {goal}"
        ) from e
    if not all(math.isfinite(v) for v in (cx, cy, hx, hy)) or hx <= 0 or hy <= 0:
        raise ValueError(f"goal zone {goal} must have a finite centre and positive half sizes")
    if cx - hx < grid.x_min or cx + hx > grid.x_max or cy - hy < grid.y_min or cy + hy > grid.y_max:
        raise ValueError(
            f"goal zone centred at ({cx}, {cy}) with half size ({hx}, {hy}) lies outside the "
            f"workspace x∈[{grid.x_min}, {grid.x_max}], y∈[{grid.y_min}, {grid.y_max}]"
        )
    if not grid.box_mask((cx, cy), (hx, hy)).any():
        raise ValueError(f"goal zone {goal} covers no pixel centre of the grid")
    return {"center": (cx, cy), "half_size": (hx, hy)}


def goal_masks(goals: list[dict], grid: Grid) -> np.ndarray:
    """Bool ``[N, H, W]``: the pixel centres inside each goal zone."""
    masks = [grid.box_mask(g["center"], g["half_size"]).numpy() for g in goals]
    return np.stack(masks) if masks else np.zeros((0, *grid.shape), dtype=bool)


def obstacle_mask(obstacles: list[dict], grid: Grid) -> np.ndarray:
    """Bool ``[H, W]``: the pixel centres covered by any obstacle (cylinder or yawed box)."""
    mask = np.zeros(grid.shape, dtype=bool)
    X, Y = (a.numpy() for a in grid.pixel_centers())
    for o in obstacles:
        cx, cy = o["center"]
        if o["shape"] == "cylinder":
            mask |= grid.disk_mask((cx, cy), float(o["radius"])).numpy()
        elif o["shape"] == "box":
            yaw = float(o.get("yaw", 0.0))
            u = np.cos(yaw) * (X - cx) + np.sin(yaw) * (Y - cy)
            v = -np.sin(yaw) * (X - cx) + np.cos(yaw) * (Y - cy)
            hx, hy = o["half_size"]
            mask |= (np.abs(u) <= hx) & (np.abs(v) <= hy)
        else:
            raise ValueError(f"obstacle shape must be 'cylinder' or 'box', got {o['shape']!r}")
    return mask


def sample_scene(
    kind: str,
    rng: np.random.Generator,
    grid: Grid | None = None,
    obstacle: bool = False,
    goals: list[dict] | None = None,
    min_goal_distance: float = 0.0,
) -> dict:
    """Random ``{"pile_center", "goals", "obstacles"}`` for ``PileEnv.reset(options=...)``.

    The pile (radius ``PILE_SPREAD``) is placed at least 6 cm clear of the goal zones (12 cm
    squares), so no object starts inside one; with ``obstacle`` a cylinder sits halfway between the pile and
    the (first) goal, or at the pile's side for spread. Given ``goals`` are kept (the pile is
    then placed clear of them where possible). ``min_goal_distance`` (m): the pile's centre at
    least this far from every goal zone's centre (long transport: ``far_distance``). The pile
    and the goals may lie anywhere in the workspace rectangle.
    """
    if kind not in TASKS:
        raise ValueError(f"unknown task {kind!r}: expected one of {TASKS}")
    g = grid or Grid()
    h, m = GOAL_HALF_SIZE, 0.005

    def uniform_in(margin: float) -> np.ndarray:
        return np.array(
            [
                rng.uniform(g.x_min + margin, g.x_max - margin),
                rng.uniform(g.y_min + margin, g.y_max - margin),
            ]
        )

    n_goals = GOALS_PER_TASK[kind]
    fixed = None if goals is None else [check_goal(z, g) for z in goals]
    for _ in range(10_000):
        if kind == "spread":
            pile = np.array(g.center) + rng.uniform(-0.05, 0.05, 2)
        else:
            pile = uniform_in(PILE_SPREAD + 0.03)
        if fixed is None:
            zones = [
                {"center": tuple(float(v) for v in uniform_in(h + m)), "half_size": (h, h)}
                for _ in range(n_goals)
            ]
            clearance = 0.06
        else:
            zones, clearance = fixed, 0.02
        centers = [np.array(z["center"]) for z in zones]
        # Chebyshev clearance between the pile disc and each zone, zones apart from each other
        far = all(
            np.abs(c - pile).max() >= z["half_size"][0] + PILE_SPREAD + clearance
            for c, z in zip(centers, zones, strict=True)
        )
        apart = fixed is not None or all(
            np.abs(a - b).max() >= 2 * h + 0.02
            for i, a in enumerate(centers)
            for b in centers[i + 1 :]
        )
        distant = all(np.linalg.norm(c - pile) >= min_goal_distance for c in centers)
        if far and apart and distant:
            break
    else:
        if fixed is None or min_goal_distance > 0:
            raise ValueError(
                f"could not place the pile and goals in the workspace (min_goal_distance "
                f"{min_goal_distance} m)"
            )
    obstacles = []
    if obstacle:
        if centers:
            at = pile + 0.5 * (centers[0] - pile)
        else:
            phi = rng.uniform(0, 2 * np.pi)
            at = pile + (PILE_SPREAD + OBSTACLE_RADIUS + 0.03) * np.array(
                [math.cos(phi), math.sin(phi)]
            )
        obstacles.append(
            {
                "shape": "cylinder",
                "center": (float(at[0]), float(at[1])),
                "radius": OBSTACLE_RADIUS,
                "height": 0.1,
            }
        )
    return {
        "pile_center": (float(pile[0]), float(pile[1])),
        "goals": zones,
        "obstacles": obstacles,
    }
