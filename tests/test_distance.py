"""Exact distance fields and Voronoi labels against scipy / an argmin over per-goal fields."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.ndimage import distance_transform_edt

from nfd_taichi import Grid, distance_field, voronoi_labels

GRID = Grid()


def random_masks(seed: int, batch: tuple[int, ...], n: int, density: float) -> np.ndarray:
    """Sparse random masks with at least one pixel each (random blobs, lines and points)."""
    rng = np.random.default_rng(seed)
    m = rng.random((*batch, n, n)) < density
    flat = m.reshape(-1, n, n)
    for k in range(flat.shape[0]):
        if not flat[k].any():
            flat[k, rng.integers(n), rng.integers(n)] = True
    return flat.reshape(m.shape)


def scipy_edt(masks: np.ndarray, res: float) -> np.ndarray:
    flat = masks.reshape(-1, *masks.shape[-2:])
    out = np.stack([distance_transform_edt(~m, sampling=res) for m in flat])
    return out.reshape(masks.shape)


@settings(max_examples=20, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    density=st.sampled_from([1e-4, 1e-3, 0.01, 0.1, 0.5, 1.0]),
    n=st.sampled_from([2, 7, 32, 64]),
    batch=st.sampled_from([(), (3,), (2, 2)]),
)
def test_matches_scipy_exactly(seed, density, n, batch):
    grid = Grid(size=0.4, n=n)
    masks = random_masks(seed, batch, n, density)
    d = distance_field(torch.from_numpy(masks), grid, dtype=torch.float64)
    assert d.shape == masks.shape and d.dtype == torch.float64
    np.testing.assert_allclose(d.numpy(), scipy_edt(masks, grid.resolution), rtol=1e-14, atol=1e-15)
    assert bool((d[torch.from_numpy(masks)] == 0).all())
    f32 = distance_field(torch.from_numpy(masks), grid)
    assert f32.dtype == torch.float32
    np.testing.assert_allclose(f32.numpy(), d.numpy(), rtol=1e-6)


def test_known_distances_in_metres():
    mask = torch.zeros(64, 64, dtype=torch.bool)
    mask[10, 20] = True
    d = distance_field(mask, GRID, dtype=torch.float64)
    assert float(d[13, 24]) == pytest.approx(5 * GRID.resolution)  # a 3-4-5 triangle
    assert float(d[10, 20]) == 0.0
    # numpy input works too, and the result is deterministic
    assert torch.equal(distance_field(mask.numpy(), GRID), distance_field(mask, GRID))


def per_goal_argmin(masks: np.ndarray) -> np.ndarray:
    # pixel units keep equal distances bit-equal (sqrt of equal integers; in metres scipy's
    # (3r)²+(4r)² and (5r)² differ in the last bit); np.argmin takes the first of equal minima
    return np.argmin(scipy_edt(masks, 1.0), axis=0)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_goals=st.integers(1, 5))
def test_voronoi_is_argmin_over_per_goal_fields(seed, n_goals):
    rng = np.random.default_rng(seed)
    masks = np.zeros((n_goals, 64, 64), dtype=bool)
    for k in range(n_goals):  # random boxes, possibly overlapping
        i, j = rng.integers(0, 60, size=2)
        hi, hj = rng.integers(1, 12, size=2)
        masks[k, i : i + hi, j : j + hj] = True
    labels = voronoi_labels(torch.from_numpy(masks), GRID)
    assert labels.dtype == torch.int64 and labels.shape == (64, 64)
    np.testing.assert_array_equal(labels.numpy(), per_goal_argmin(masks))


def test_voronoi_ties_go_to_lower_index():
    masks = torch.zeros(2, 64, 64, dtype=torch.bool)
    masks[0, 10, 10] = True
    masks[1, 10, 20] = True  # column 15 is equidistant
    labels = voronoi_labels(masks, GRID)
    assert int(labels[10, 15]) == 0 and int(labels[40, 15]) == 0
    assert int(labels[10, 16]) == 1 and int(labels[10, 14]) == 0
    swapped = voronoi_labels(masks.flip(0), GRID)
    assert int(swapped[10, 15]) == 0  # still the lower index, now the other goal
    overlap = torch.zeros(3, 64, 64, dtype=torch.bool)
    overlap[:, 30:34, 30:34] = True
    assert bool((voronoi_labels(overlap, GRID) == 0).all())


def test_bad_masks_raise():
    one_empty = torch.ones(3, 64, 64, dtype=torch.bool)
    one_empty[1] = False
    with pytest.raises(ValueError, match=r"empty .* index 1"):
        distance_field(one_empty, GRID)
    with pytest.raises(ValueError, match="empty"):
        distance_field(torch.zeros(64, 64, dtype=torch.bool), GRID)
    with pytest.raises(ValueError, match="grid shape"):
        distance_field(torch.ones(32, 64, dtype=torch.bool), GRID)
    with pytest.raises(ValueError, match="boolean"):
        distance_field(torch.ones(64, 64), GRID)
    with pytest.raises(ValueError, match="masks is empty"):
        voronoi_labels(torch.zeros(2, 64, 64, dtype=torch.bool), GRID)
    with pytest.raises(ValueError, match=r"\[N, H, W\]"):
        voronoi_labels(torch.ones(64, 64, dtype=torch.bool), GRID)
    with pytest.raises(ValueError, match="grid shape"):
        voronoi_labels(torch.ones(2, 64, 63, dtype=torch.bool), GRID)


# ---- geodesic distance around obstacles ---------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_geodesic_distance_matches_dijkstra_on_the_same_graph(seed):
    from nfd_taichi.fields.distance import geodesic_distance_dijkstra, geodesic_distance_field

    grid = Grid(size=0.2, n=24)
    rng = np.random.default_rng(seed)
    region = np.zeros(grid.shape, bool)
    region[rng.integers(24), rng.integers(24)] = True
    blocked = (rng.random(grid.shape) < 0.25) & ~region
    ref = geodesic_distance_dijkstra(region, blocked)
    got = geodesic_distance_field(torch.from_numpy(region), torch.from_numpy(blocked), grid)
    got = got.numpy() / grid.resolution
    reached = np.isfinite(ref)
    np.testing.assert_allclose(got[reached], ref[reached], rtol=1e-12, atol=1e-9)
    # blocked or unreachable pixels: as far as the farthest pixel reached
    np.testing.assert_allclose(got[~reached], ref[reached].max())


def test_geodesic_distance_is_near_euclidean_in_the_open_and_longer_behind_a_wall():
    from nfd_taichi.fields.distance import geodesic_distance_field

    goal = GRID.box_mask((0.5, -0.1), (0.03, 0.03))
    open_space = geodesic_distance_field(goal, torch.zeros_like(goal), GRID)
    exact = distance_field(goal, GRID, torch.float64)
    out = exact > 0
    rel = (open_space[out] - exact[out]) / exact[out]
    assert float(rel.min()) >= -1e-9 and float(rel.max()) <= 0.03
    wall = GRID.box_mask((0.5, 0.0), (0.08, 0.01))  # a wall between y = 0.1 and the goal
    around = geodesic_distance_field(goal, wall, GRID)
    i, j = (GRID.world_to_pixel(torch.tensor([0.5, 0.1])).floor().long()).tolist()
    # straight down is 17 cm; round the end of the wall (8 cm to the side) about 1.4x that
    assert float(exact[i, j]) < 0.18 < 0.22 < float(around[i, j])
    with pytest.raises(ValueError, match="empty"):
        geodesic_distance_field(torch.zeros_like(goal), wall, GRID)


# ---- rectangular grids --------------------------------------------------------------------


@settings(max_examples=15, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    density=st.sampled_from([1e-3, 0.01, 0.1, 0.5]),
    shape=st.sampled_from([(2, 9), (9, 2), (20, 48), (48, 20), (80, 160), (160, 80)]),
)
def test_rectangle_distance_matches_scipy_exactly(seed, density, shape):
    h, w = shape
    grid = Grid.rect(h * 0.00625, w * 0.00625, 0.00625)
    assert grid.shape == (h, w)
    rng = np.random.default_rng(seed)
    masks = rng.random((3, h, w)) < density
    masks[:, rng.integers(h), rng.integers(w)] = True  # no empty mask
    d = distance_field(torch.from_numpy(masks), grid, dtype=torch.float64)
    assert d.shape == (3, h, w)
    np.testing.assert_allclose(d.numpy(), scipy_edt(masks, grid.resolution), rtol=1e-14, atol=1e-15)


def test_rectangle_distance_reaches_along_the_long_side():
    # one region pixel in the first column: the far column is W - 1 pixels away along y
    grid = Grid(size=(0.5, 1.0), n=(80, 160))
    mask = torch.zeros(grid.shape, dtype=torch.bool)
    mask[40, 0] = True
    d = distance_field(mask, grid, torch.float64)
    assert float(d[40, 159]) == pytest.approx(159 * grid.resolution)
    assert float(d[0, 0]) == pytest.approx(40 * grid.resolution)
    labels = voronoi_labels(torch.stack([mask, torch.flip(mask, [1])]), grid)
    # each half of the long side belongs to the region at its end
    assert labels.shape == (80, 160)
    assert bool((labels[:, :80] == 0).all()) and bool((labels[:, 80:] == 1).all())


@pytest.mark.parametrize("shape", [(12, 30), (30, 12)])
def test_rectangle_geodesic_distance_matches_dijkstra(shape):
    from nfd_taichi.fields.distance import geodesic_distance_dijkstra, geodesic_distance_field

    grid = Grid.rect(shape[0] * 0.01, shape[1] * 0.01, 0.01)
    rng = np.random.default_rng(sum(shape))
    region = np.zeros(grid.shape, bool)
    region[rng.integers(shape[0]), rng.integers(shape[1])] = True
    blocked = (rng.random(grid.shape) < 0.2) & ~region
    ref = geodesic_distance_dijkstra(region, blocked)
    got = geodesic_distance_field(torch.from_numpy(region), torch.from_numpy(blocked), grid)
    assert got.shape == shape
    reached = np.isfinite(ref)
    np.testing.assert_allclose(got.numpy()[reached] / grid.resolution, ref[reached], rtol=1e-12)
