"""Success pinned at its thresholds on hand-computed cases: an object centre on, just inside
and just outside a goal zone's edge (gather, split), and a spread cell holding exactly half
its even share or just below it. Every reported success rests on these comparisons."""

from __future__ import annotations

import numpy as np
import pytest

from nfd_taichi import Grid, metrics

GRID = Grid()  # x in [0.3, 0.7], y in [-0.2, 0.2]
# binary-exact numbers: a centre on the edge lies exactly on it, with no rounding either way
GOAL = {"center": (0.5, 0.0625), "half_size": (0.0625, 0.03125)}
OTHER = {"center": (0.5, -0.125), "half_size": (0.046875, 0.046875)}  # split's second zone
EPS = 1e-6  # m: a micrometre, far above rounding and far below anything physical


def _edges(goal: dict) -> list[tuple[float, float]]:
    """The midpoints of a zone's four edges."""
    (cx, cy), (hx, hy) = goal["center"], goal["half_size"]
    return [(cx - hx, cy), (cx + hx, cy), (cx, cy - hy), (cx, cy + hy)]


def _outward(point, goal: dict, step: float) -> tuple[float, float]:
    """``point`` on an edge of ``goal`` moved ``step`` away from the zone (negative: into it)."""
    d = np.subtract(point, goal["center"])
    d = np.sign(d) * (np.abs(d) == np.abs(d).max())  # along the edge's normal only
    return tuple(np.asarray(point) + step * d)


@pytest.mark.parametrize("kind", ["gather", "split"])
def test_a_centre_on_or_just_inside_an_edge_counts_and_just_outside_does_not(kind):
    goals = [GOAL] if kind == "gather" else [GOAL, OTHER]
    for goal in goals:
        for edge in _edges(goal):
            for point, inside in ((edge, True), (_outward(edge, goal, -EPS), True),
                                  (_outward(edge, goal, EPS), False)):  # fmt: skip
                assert metrics.success(kind, [point], goals, GRID) == float(inside), (goal, point)
    # the corner is inside; a micrometre past it along either axis is not
    (cx, cy), (hx, hy) = GOAL["center"], GOAL["half_size"]
    assert metrics.success(kind, [(cx + hx, cy + hy)], goals, GRID) == 1.0
    assert metrics.success(kind, [(cx + hx + EPS, cy + hy)], goals, GRID) == 0.0
    assert metrics.success(kind, [(cx + hx, cy + hy + EPS)], goals, GRID) == 0.0
    # the share of centres inside: 3 of 4 (one a micrometre out beyond the x edge)
    xy = [(cx, cy), (cx - hx + EPS, cy), (cx, cy + hy - EPS), (cx + hx + EPS, cy)]
    assert metrics.success(kind, xy, goals, GRID) == 0.75


def test_split_counts_a_centre_in_either_zone_once():
    xy = [(0.5, 0.0625), (0.5, -0.125), (0.5, -0.125 - 0.046875 - EPS), (0.5, 0.0)]
    # in GOAL, in the other, a micrometre below the other, between the two
    assert metrics.success("split", xy, [GOAL, OTHER], GRID) == 0.5
    both = {"center": (0.5, 0.03), "half_size": (0.0625, 0.03125)}  # overlaps GOAL
    assert metrics.success("split", [(0.5, 0.05)], [GOAL, both], GRID) == 1.0


# the 2 × 2 spread cells of the grid: x halves at 0.5, y halves at 0.0
CELLS = (2, 2)
CELL_CENTRES = [(0.4, -0.1), (0.4, 0.1), (0.6, -0.1), (0.6, 0.1)]


def _spread(counts: list[int]) -> np.ndarray:
    """Centres with ``counts[c]`` objects in spread cell ``c`` (at its centre)."""
    return np.array([xy for xy, n in zip(CELL_CENTRES, counts, strict=True) for _ in range(n)])


def test_a_spread_cell_with_exactly_half_its_share_counts_and_one_below_does_not():
    # 8 objects in 4 cells: an even share is 2, half of it 1
    assert metrics.success("spread", _spread([2, 2, 2, 2]), [], GRID, CELLS) == 1.0
    assert metrics.success("spread", _spread([5, 1, 1, 1]), [], GRID, CELLS) == 1.0  # exactly half
    assert metrics.success("spread", _spread([6, 1, 1, 0]), [], GRID, CELLS) == 0.75  # one below
    assert metrics.success("spread", _spread([8, 0, 0, 0]), [], GRID, CELLS) == 0.25
    # 12 objects: a share of 3, half of it 1.5: one object is just below, two is enough
    assert metrics.success("spread", _spread([6, 2, 2, 2]), [], GRID, CELLS) == 1.0
    assert metrics.success("spread", _spread([7, 2, 2, 1]), [], GRID, CELLS) == 0.75
    # 16 objects on the default 4 × 4 cells: a share of 1, half of it ½: one object a cell
    xs, ys = np.meshgrid(np.linspace(0.35, 0.65, 4), np.linspace(-0.15, 0.15, 4), indexing="ij")
    grid16 = np.stack([xs.ravel(), ys.ravel()], 1)
    assert metrics.success("spread", grid16, [], GRID) == 1.0
    moved = grid16.copy()
    moved[0] = moved[1]  # cell 0 emptied into its neighbour
    assert metrics.success("spread", moved, [], GRID) == 15 / 16


def test_a_spread_object_just_either_side_of_a_cell_edge_lands_in_that_cell():
    # cells split at x = 0.5 and y = 0.0; a centre at 0.5 - EPS is in the low cell
    base = [(0.4, -0.1), (0.4, 0.1), (0.6, -0.1), (0.6, 0.1)]
    low = [*base, (0.5 - EPS, -0.1), (0.5 - EPS, -0.1 + 0.001)]
    high = [*base, (0.5 + EPS, -0.1), (0.5 + EPS, -0.1 + 0.001)]
    # 6 objects in 4 cells: half a share is 0.75, so a cell's one object counts; the
    # counts are exact: cell (0, 0) holds 3 or 1 and cell (1, 0) 1 or 3
    np.testing.assert_array_equal(metrics.spread_counts(low, GRID, CELLS), [[3, 1], [1, 1]])
    np.testing.assert_array_equal(metrics.spread_counts(high, GRID, CELLS), [[1, 1], [3, 1]])
    # an object a micrometre outside the workspace counts in no cell
    out = [(0.3 - EPS, 0.1), (0.7 + EPS, -0.1), (0.6, 0.2 + EPS)]
    assert metrics.spread_counts(out, GRID, CELLS).sum() == 0
    # and its cell, emptied by it, fails: 4 objects, half a share ½, three cells hold one
    xy = [(0.4, -0.1), (0.4, 0.1), (0.6, -0.1), (0.7 + EPS, 0.1)]
    assert metrics.success("spread", xy, [], GRID, CELLS) == 0.75
    # on the workspace's far sides a centre still counts (the last cell is closed)
    xy = [(0.4, -0.1), (0.4, 0.1), (0.6, -0.1), (0.7, 0.2)]
    assert metrics.success("spread", xy, [], GRID, CELLS) == 1.0


def test_an_object_on_a_workspace_side_is_on_it_and_one_just_beyond_is_not():
    # what a report's "objects on the workspace at reset" counts
    # the sides x = 0.3, 0.7 and y = -0.2, 0.2, each approached from both sides
    sides = [(0.3, 0.0, (-1, 0)), (0.7, 0.0, (1, 0)), (0.5, -0.2, (0, -1)), (0.5, 0.2, (0, 1))]
    on = [(x, y) for x, y, _ in sides]
    beyond = [(x + EPS * dx, y + EPS * dy) for x, y, (dx, dy) in sides]
    within = [(x - EPS * dx, y - EPS * dy) for x, y, (dx, dy) in sides]
    assert GRID.contains(np.array(on + within)).all()
    assert not GRID.contains(np.array(beyond)).any()
    # a centre beyond a corner diagonally, or far off, is off the workspace
    assert not GRID.contains(np.array([(0.7 + EPS, 0.2 + EPS), (-0.27, -0.36)])).any()
