import numpy as np
import pytest
import torch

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
