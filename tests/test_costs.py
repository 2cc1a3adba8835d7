"""Task costs and per-cell mass sums against numpy/scipy references, with float64 gradchecks."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.ndimage import distance_transform_edt

from nfd_taichi import Grid, gather_cost, obstacle_cost, split_cost, spread_cost
from nfd_taichi.fields.costs import cell_masses, coarse_cell_labels

GRID = Grid()
RES = GRID.resolution


def random_field(seed: int, batch: tuple[int, ...], dtype=torch.float64) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(*batch, 64, 64, generator=gen, dtype=dtype)


def random_goals(seed: int, n: int) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    goals = torch.zeros(n, 64, 64, dtype=torch.bool)
    for k in range(n):
        cx, cy = rng.uniform(0.33, 0.67), rng.uniform(-0.17, 0.17)
        goals[k] = GRID.box_mask((cx, cy), tuple(rng.uniform(0.005, 0.04, size=2)))
    return goals


def edf_pixels_np(goals: np.ndarray) -> np.ndarray:
    """Min over goals of scipy's EDT, in pixels."""
    return np.min([distance_transform_edt(~g) for g in goals.reshape(-1, 64, 64)], axis=0)


@settings(max_examples=15, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n_cells=st.integers(1, 40),
    batch=st.sampled_from([(), (3,), (2, 2)]),
)
def test_cell_masses_match_numpy_sums(seed, n_cells, batch):
    rng = np.random.default_rng(seed)
    labels = torch.from_numpy(rng.integers(0, n_cells, size=(64, 64)))
    s = random_field(seed, batch)
    masses = cell_masses(s, labels, n_cells)
    assert masses.shape == (*batch, n_cells)
    flat = s.reshape(-1, 64 * 64).numpy()
    ref = np.stack(
        [np.bincount(labels.numpy().ravel(), weights=f, minlength=n_cells) for f in flat]
    )
    np.testing.assert_allclose(masses.reshape(-1, n_cells).numpy(), ref, rtol=1e-12, atol=1e-12)
    m32 = cell_masses(s.float(), labels, n_cells)
    assert m32.dtype == torch.float32
    np.testing.assert_allclose(m32.reshape(-1, n_cells).numpy(), ref, rtol=1e-5)


def test_cell_masses_gradcheck_and_fresh_gradients():
    labels = torch.from_numpy(np.random.default_rng(0).integers(0, 7, size=(64, 64)))
    s = random_field(1, (2,)).requires_grad_()
    assert torch.autograd.gradcheck(lambda x: cell_masses(x, labels, 7), (s,), fast_mode=True)
    w = torch.randn(2, 7, dtype=torch.float64)
    (cell_masses(s, labels, 7) * w).sum().backward()
    once = s.grad.clone()
    np.testing.assert_allclose(once.numpy(), w[:, labels].numpy())
    (cell_masses(s, labels, 7) * w).sum().backward()
    torch.testing.assert_close(s.grad, 2 * once)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_goals=st.integers(1, 3))
def test_gather_cost_matches_reference(seed, n_goals):
    s = random_field(seed, (2, 3))
    goals = random_goals(seed, n_goals)
    alpha1, alpha2 = 1.5, 0.7
    cost = gather_cost(s, goals if n_goals > 1 else goals[0], GRID, alpha1, alpha2)
    assert cost.shape == (2, 3)
    edf = edf_pixels_np(goals.numpy())
    inside = goals.any(0).numpy()
    ref = (alpha1 * edf * s.numpy()).sum((-2, -1)) - (alpha2 * inside * s.numpy()).sum((-2, -1))
    np.testing.assert_allclose(cost.numpy(), ref, rtol=1e-12)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_goals=st.integers(2, 4))
def test_split_cost_matches_reference(seed, n_goals):
    s = random_field(seed, (3,))
    goals = random_goals(seed, n_goals)
    cost = split_cost(s, goals, GRID, split_weight=0.5)
    per_goal = np.stack([distance_transform_edt(~g) for g in goals.numpy()])
    labels = np.argmin(per_goal, axis=0)
    masses = np.stack(
        [np.bincount(labels.ravel(), weights=f.ravel(), minlength=n_goals) for f in s.numpy()]
    )
    edf = per_goal.min(0)
    gather = (edf * s.numpy()).sum((-2, -1)) - 2.0 * (goals.any(0).numpy() * s.numpy()).sum(
        (-2, -1)
    )
    np.testing.assert_allclose(cost.numpy(), gather + 0.5 * masses.std(axis=1, ddof=0), rtol=1e-12)


@pytest.mark.parametrize("cells", [(4, 4), (2, 8), (3, 5), (1, 1)])
def test_spread_cost_matches_reference(cells):
    s = random_field(5, (4,))
    cost = spread_cost(s, GRID, cells)
    rows = np.arange(64) * cells[0] // 64
    cols = np.arange(64) * cells[1] // 64
    masses = np.zeros((4, cells[0], cells[1]))
    np.add.at(masses, (slice(None), rows[:, None], cols[None, :]), s.numpy())
    np.testing.assert_allclose(cost.numpy(), masses.reshape(4, -1).std(axis=1, ddof=0), rtol=1e-12)
    labels = coarse_cell_labels(GRID, cells)
    assert int(labels.max()) + 1 == cells[0] * cells[1]


def test_obstacle_cost_matches_reference():
    s = random_field(9, (5,))
    obstacle = GRID.disk_mask((0.5, 0.05), 0.03)
    np.testing.assert_allclose(
        obstacle_cost(s, obstacle).numpy(), (s.numpy() * obstacle.numpy()).sum((-2, -1))
    )
    assert float(obstacle_cost(s, torch.zeros(64, 64, dtype=torch.bool)).abs().max()) == 0.0


def test_costs_rank_states_the_way_the_tasks_mean():
    goal = GRID.box_mask((0.6, 0.1), (0.06, 0.06))
    near, far, inside = (torch.zeros(64, 64, dtype=torch.float64) for _ in range(3))
    near[28:32, 28:32], far[5:9, 5:9], inside[46:50, 46:50] = 1, 1, 1
    g = gather_cost(torch.stack([far, near, inside]), goal, GRID)
    assert float(g[0]) > float(g[1]) > 0 > float(g[2])  # inside earns α2 per unit of mass
    goals = torch.stack(
        [GRID.box_mask((0.4, -0.1), (0.03, 0.03)), GRID.box_mask((0.6, 0.1), (0.03, 0.03))]
    )
    even = goals.to(torch.float64).sum(0) * 0.5
    uneven = goals[0].to(torch.float64) * 1.0
    assert float(split_cost(even, goals, GRID)) < float(split_cost(uneven, goals, GRID))
    assert float(spread_cost(torch.full((64, 64), 0.3, dtype=torch.float64), GRID)) == 0.0
    assert float(spread_cost(near, GRID)) > 0.0


@pytest.mark.parametrize("n", [8, 64])
def test_gradcheck_every_cost_float64(n):
    # the full Jacobian on a small grid; torch's random-projection check on the default one
    grid = Grid(n=n)
    s = torch.rand(2, n, n, dtype=torch.float64, generator=torch.Generator().manual_seed(n))
    s.requires_grad_()
    goals = torch.stack(
        [
            grid.box_mask((0.4, -0.1), (0.05, 0.05)),
            grid.box_mask((0.6, 0.1), (0.05, 0.05)),
            grid.box_mask((0.6, -0.12), (0.03, 0.05)),
        ]
    )
    assert bool(goals.flatten(1).any(1).all())
    obstacle = grid.disk_mask((0.5, 0.0), 0.08)
    costs = {
        "gather": lambda x: gather_cost(x, goals[0], grid),
        "gather_multi": lambda x: gather_cost(x, goals, grid),
        "split": lambda x: split_cost(x, goals, grid),
        "spread": lambda x: spread_cost(x, grid, (2, 2) if n == 8 else (4, 4)),
        "obstacle": lambda x: obstacle_cost(x, obstacle),
    }
    for name, fn in costs.items():
        assert torch.autograd.gradcheck(fn, (s,), fast_mode=n > 8), name


def test_std_gradient_at_zero_spread_is_finite():
    s = torch.full((64, 64), 0.25, dtype=torch.float64, requires_grad=True)
    spread_cost(s, GRID).backward()
    assert bool(torch.isfinite(s.grad).all()) and float(s.grad.abs().max()) == 0.0


def test_bad_inputs_raise():
    s = random_field(0, (2,))
    goal = GRID.box_mask((0.5, 0.0), (0.02, 0.02))
    with pytest.raises(ValueError, match="grid shape"):
        gather_cost(torch.rand(2, 32, 64), goal, GRID)
    with pytest.raises(ValueError, match="grid shape"):
        gather_cost(s, goal[:, :32], GRID)
    with pytest.raises(ValueError, match="empty"):
        gather_cost(s, torch.zeros(64, 64, dtype=torch.bool), GRID)
    two = torch.stack([goal, torch.zeros_like(goal)])
    with pytest.raises(ValueError, match="empty"):
        split_cost(s, two, GRID)
    with pytest.raises(ValueError, match=r"\[N, H, W\]"):
        split_cost(s, goal, GRID)
    with pytest.raises(ValueError, match="boolean"):
        gather_cost(s, goal.double(), GRID)
    with pytest.raises(ValueError, match="float32 or float64"):
        spread_cost(s.to(torch.int64), GRID)
    with pytest.raises(ValueError, match="cells"):
        spread_cost(s, GRID, (0, 4))
    with pytest.raises(ValueError, match="alpha1 must be finite"):
        gather_cost(s, goal, GRID, alpha1=float("nan"))
    with pytest.raises(ValueError, match="obstacle_mask shape"):
        obstacle_cost(s, goal[:10])
    with pytest.raises(ValueError, match=r"labels must lie in \[0, n_cells\)"):
        cell_masses(s, torch.full((64, 64), 3), 3)


GOAL_BOXES = st.tuples(
    st.floats(0.35, 0.65), st.floats(-0.15, 0.15), st.floats(0.02, 0.06), st.floats(0.02, 0.06)
)


def _pattern(seed: int) -> np.ndarray:
    """A 3x3 patch of random mass."""
    return np.random.default_rng(seed).uniform(0.1, 1.0, (3, 3))


@settings(max_examples=25, deadline=None)
@given(box=GOAL_BOXES, seed=st.integers(0, 2**31 - 1), alpha2=st.floats(0.0, 5.0))
def test_translating_mass_inside_a_goal_leaves_the_gather_cost_unchanged(box, seed, alpha2):
    cx, cy, hx, hy = box
    goal = GRID.box_mask((cx, cy), (hx, hy))
    rng = np.random.default_rng(seed)
    patch = _pattern(seed)
    # every placement of the patch whose 3x3 pixels all lie in the goal
    inner = goal.numpy()
    fits = np.argwhere(np.lib.stride_tricks.sliding_window_view(inner, (3, 3)).all(axis=(-2, -1)))
    a, b = fits[rng.choice(len(fits), size=2)]
    fields = np.zeros((2, 64, 64))
    fields[0, a[0] : a[0] + 3, a[1] : a[1] + 3] = patch
    fields[1, b[0] : b[0] + 3, b[1] : b[1] + 3] = patch
    cost = gather_cost(torch.from_numpy(fields), goal, GRID, alpha2=alpha2)
    # inside, the EDF is 0: each unit of mass earns -alpha2 wherever it sits
    np.testing.assert_allclose(cost.numpy(), -alpha2 * patch.sum(), rtol=1e-12, atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(box=GOAL_BOXES, seed=st.integers(0, 2**31 - 1))
def test_moving_mass_away_from_a_goal_raises_the_gather_cost(box, seed):
    cx, cy, hx, hy = box
    goal = GRID.box_mask((cx, cy), (hx, hy))
    rng = np.random.default_rng(seed)
    goal_ij = np.argwhere(goal.numpy())
    outside = np.argwhere(~goal.numpy())
    picks = outside[rng.choice(len(outside), size=6, replace=False)]
    fields = np.zeros((7, 64, 64))
    i0, j0 = goal_ij[rng.integers(len(goal_ij))]
    fields[0, i0, j0] = 0.5  # half a pixel of mass inside the goal ...
    for k, (i, j) in enumerate(picks, start=1):
        fields[k, i, j] = 0.5  # ... and the same mass at pixels outside it
    cost = gather_cost(torch.from_numpy(fields), goal, GRID).numpy()
    # brute force: pixels to the nearest goal pixel centre
    dist = np.hypot(*(picks[:, None, :] - goal_ij[None]).transpose(2, 0, 1)).min(1)
    np.testing.assert_allclose(cost[1:], 0.5 * dist, rtol=1e-9)
    assert (cost[1:] > cost[0]).all()
    order = np.argsort(dist)  # farther from the goal costs more
    assert (np.diff(cost[1:][order]) >= -1e-9).all()
