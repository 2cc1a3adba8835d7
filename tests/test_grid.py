import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from nfd_taichi import Grid


def test_defaults_match_design():
    g = Grid()
    assert g.shape == (64, 64)
    assert g.resolution == pytest.approx(0.00625)
    assert (g.x_min, g.x_max, g.y_min, g.y_max) == pytest.approx((0.3, 0.7, -0.2, 0.2))


def test_axis_convention_rows_are_world_x():
    g = Grid()
    X, Y = g.pixel_centers(torch.float64)
    # row index i walks along world x, column index j along world y
    assert X[1, 0] - X[0, 0] == pytest.approx(g.resolution)
    assert Y[0, 1] - Y[0, 0] == pytest.approx(g.resolution)
    assert X[0, 1] == X[0, 0] and Y[1, 0] == Y[0, 0]
    mask = g.box_mask((0.65, -0.15), (0.004, 0.004))
    i, j = np.argwhere(mask.numpy())[0]
    assert i > 32 and j < 32


def test_world_pixel_round_trip():
    g = Grid(size=0.3, n=48, center=(0.1, 0.2))
    xy = torch.rand(10, 2, dtype=torch.float64) * 0.3 + torch.tensor(
        [-0.05, 0.05], dtype=torch.float64
    )
    assert torch.allclose(g.pixel_to_world(g.world_to_pixel(xy)), xy)
    centre_px = g.world_to_pixel(np.array([0.1, 0.2]))
    assert centre_px == pytest.approx([24.0, 24.0])


def test_contains_and_bad_grid():
    g = Grid()
    assert bool(g.contains(torch.tensor([0.5, 0.0])))
    assert not bool(g.contains(torch.tensor([0.75, 0.0])))
    with pytest.raises(ValueError, match="size"):
        Grid(size=-1.0)
    with pytest.raises(ValueError, match="n"):
        Grid(n=1)
    with pytest.raises(ValueError, match="grid shape"):
        g.check_field(torch.zeros(32, 32))


def test_dict_round_trip():
    g = Grid(size=0.5, n=32, center=(0.4, -0.1))
    assert Grid.from_dict(g.to_dict()) == g


GRIDS = st.builds(
    Grid,
    size=st.floats(0.05, 2.0),
    n=st.integers(2, 96),
    center=st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0)),
)


@settings(max_examples=25, deadline=None)
@given(
    grid=GRIDS,
    u=st.lists(st.tuples(st.floats(-0.2, 1.2), st.floats(-0.2, 1.2)), min_size=1, max_size=20),
)
def test_world_pixel_transforms_are_inverse_and_agree_with_contains(grid, u):
    # points from a little outside to a little inside the square, by fraction of its side
    frac = np.array(u, dtype=np.float64)
    xy = np.array([grid.x_min, grid.y_min]) + frac * grid.size
    ij = grid.world_to_pixel(xy)
    np.testing.assert_allclose(ij, frac * grid.n, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(grid.pixel_to_world(ij), xy, rtol=0, atol=1e-12)
    t = torch.from_numpy(xy)
    torch.testing.assert_close(grid.world_to_pixel(t), torch.from_numpy(ij))
    # away from the sides (rounding), inside the workspace = pixel coordinates in [0, n]
    clear = (np.abs(frac) > 1e-9).all(1) & (np.abs(frac - 1.0) > 1e-9).all(1)
    inside = ((ij >= 0) & (ij <= grid.n)).all(1)
    np.testing.assert_array_equal(grid.contains(xy)[clear], inside[clear])


@settings(max_examples=20, deadline=None)
@given(grid=GRIDS)
def test_pixel_centres_map_to_their_own_indices(grid):
    X, Y = grid.pixel_centers(torch.float64)
    ij = grid.world_to_pixel(torch.stack([X, Y], -1))
    i, j = torch.meshgrid(torch.arange(grid.n), torch.arange(grid.n), indexing="ij")
    torch.testing.assert_close(ij, torch.stack([i, j], -1).double() + 0.5)
    # a box round one pixel centre, narrower than a pixel, selects exactly that pixel
    k = grid.n // 3
    box = grid.box_mask(
        (float(X[k, grid.n - 1 - k]), float(Y[k, grid.n - 1 - k])), (0.1 * grid.resolution,) * 2
    )
    assert box.sum() == 1 and box[k, grid.n - 1 - k]


# -- rectangles -------------------------------------------------------------------------------

RECT = Grid(size=(0.5, 1.0), n=(80, 160), center=(0.5, 0.0))


def test_rectangle_shape_resolution_and_extent():
    assert RECT.shape == (80, 160) and not RECT.is_square
    assert RECT.resolution == pytest.approx(0.00625)
    assert (RECT.size_x, RECT.size_y) == RECT.sides == (0.5, 1.0)
    assert RECT.extent == pytest.approx((0.25, 0.75, -0.5, 0.5))
    X, Y = RECT.pixel_centers(torch.float64)
    assert X.shape == Y.shape == (80, 160)
    # rows run along x, columns along y, both one resolution apart
    assert X[1, 0] - X[0, 0] == pytest.approx(RECT.resolution) and X[0, 1] == X[0, 0]
    assert Y[0, 1] - Y[0, 0] == pytest.approx(RECT.resolution) and Y[1, 0] == Y[0, 0]
    assert float(X[-1, 0]) == pytest.approx(0.75 - 0.003125)
    assert float(Y[0, -1]) == pytest.approx(0.5 - 0.003125)
    assert RECT.box_mask((0.5, 0.4), (0.01, 0.01)).shape == (80, 160)
    RECT.check_field(torch.zeros(2, 80, 160))
    with pytest.raises(ValueError, match="grid shape"):
        RECT.check_field(torch.zeros(160, 80))  # the transpose is not this grid's field


def test_rect_constructor_and_equal_forms():
    assert Grid.rect(0.5, 1.0, 0.00625) == RECT
    assert Grid().with_sides(0.5, 1.0) == RECT  # the training grid's pixels and centre
    assert Grid().with_sides(0.4, 0.4) == Grid()
    with pytest.raises(ValueError, match="whole number"):
        Grid().with_sides(0.5, 0.51)
    # a square built from pairs is the plain square: equal, same hash, same dict
    sq = Grid(size=(0.4, 0.4), n=(64, 64))
    assert sq == Grid() and hash(sq) == hash(Grid()) and sq.is_square
    assert sq.to_dict() == Grid().to_dict() == {"size": 0.4, "n": 64, "center": [0.5, 0.0]}
    assert Grid.rect(0.6, 0.6, 0.00625) == Grid(size=0.6, n=96)
    assert Grid.rect(0.6, 0.6, 0.00625).shape == (96, 96)


def test_rectangle_dicts_round_trip_and_old_square_dicts_load():
    d = RECT.to_dict()
    assert d == {"size": [0.5, 1.0], "n": [80, 160], "center": [0.5, 0.0]}
    assert Grid.from_dict(d) == RECT
    import json

    assert Grid.from_dict(json.loads(json.dumps(d))) == RECT  # as records store it
    old = {"size": 0.4, "n": 64, "center": [0.5, 0.0]}  # checkpoints, trial records, reports
    assert Grid.from_dict(old) == Grid() and Grid.from_dict(old).to_dict() == old


def test_rectangle_world_pixel_round_trip_and_contains():
    rng = np.random.default_rng(0)
    xy = rng.uniform([0.25, -0.5], [0.75, 0.5], (50, 2))
    ij = RECT.world_to_pixel(xy)
    assert ij[:, 0].max() <= 80 and ij[:, 1].max() <= 160 and ij[:, 1].max() > 80
    np.testing.assert_allclose(RECT.pixel_to_world(ij), xy, atol=1e-12)
    assert RECT.world_to_pixel(np.array([0.5, 0.0])) == pytest.approx([40.0, 80.0])
    assert RECT.contains(xy).all()
    # inside the long side but outside the training square, and outside the short side
    assert bool(RECT.contains(np.array([0.5, 0.45])))
    assert not bool(Grid().contains(np.array([0.5, 0.45])))
    assert not bool(RECT.contains(np.array([0.8, 0.0])))
    assert not bool(RECT.contains(np.array([0.5, 0.45]), margin=0.06))


@pytest.mark.parametrize(
    "kwargs,message",
    [
        ({"size": (0.5, 1.0), "n": (80, 80)}, "pixels must be square"),
        ({"size": 0.4, "n": (64, 32)}, "pixels must be square"),
        ({"size": (0.5, 1.0, 2.0), "n": 64}, "pair"),
        ({"size": (0.5, -1.0), "n": (80, 160)}, "size"),
        ({"size": (0.5, 1.0), "n": (80, 1)}, "n must be"),
    ],
)
def test_bad_rectangles_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Grid(**kwargs)


def test_rect_rejects_sides_that_are_not_whole_pixels():
    with pytest.raises(ValueError, match="size_y 1.001 m is not a whole number"):
        Grid.rect(0.5, 1.001, 0.00625)
    with pytest.raises(ValueError, match="resolution"):
        Grid.rect(0.5, 1.0, 0.0)
    with pytest.raises(ValueError, match="size_x"):
        Grid.rect(-0.5, 1.0, 0.00625)


RECTS = st.builds(
    Grid.rect,
    size_x=st.integers(2, 96).map(lambda k: k * 0.005),
    size_y=st.integers(2, 96).map(lambda k: k * 0.005),
    resolution=st.just(0.005),
    center=st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0)),
)


@settings(max_examples=25, deadline=None)
@given(grid=RECTS)
def test_rectangle_pixel_centres_map_to_their_own_indices(grid):
    h, w = grid.shape
    assert (h, w) == (round(grid.size_x / 0.005), round(grid.size_y / 0.005))
    X, Y = grid.pixel_centers(torch.float64)
    ij = grid.world_to_pixel(torch.stack([X, Y], -1))
    i, j = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    torch.testing.assert_close(ij, torch.stack([i, j], -1).double() + 0.5)
    assert bool(grid.contains(torch.stack([X, Y], -1)).all())
    corner = (float(X[h - 1, 0]), float(Y[h - 1, 0]))
    box = grid.box_mask(corner, (0.1 * grid.resolution,) * 2)
    assert box.sum() == 1 and box[h - 1, 0]
    assert Grid.from_dict(grid.to_dict()) == grid
