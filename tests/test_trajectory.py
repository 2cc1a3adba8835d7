import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from nfd_taichi.planning.trajectory import (
    bezier_basis,
    bspline_basis,
    clamped_knots,
    num_waypoints,
    path_length,
    straight_push,
    tangent_yaw,
    waypoint_spacing,
)


def de_casteljau(ctrl: np.ndarray, u: float) -> np.ndarray:
    """Direct evaluation by repeated linear interpolation (the reference)."""
    pts = np.array(ctrl, dtype=np.float64)
    while len(pts) > 1:
        pts = (1 - u) * pts[:-1] + u * pts[1:]
    return pts[0]


def cox_de_boor(knots: np.ndarray, i: int, k: int, u: float) -> float:
    """Textbook recursion for the B-spline basis N_{i,k}(u), right end closed."""
    if k == 0:
        last = knots[i + 1] == knots[-1] and u == knots[-1] and knots[i] < knots[i + 1]
        return 1.0 if (knots[i] <= u < knots[i + 1]) or last else 0.0
    out = 0.0
    if knots[i + k] > knots[i]:
        out += (u - knots[i]) / (knots[i + k] - knots[i]) * cox_de_boor(knots, i, k - 1, u)
    if knots[i + k + 1] > knots[i + 1]:
        out += (
            (knots[i + k + 1] - u)
            / (knots[i + k + 1] - knots[i + 1])
            * cox_de_boor(knots, i + 1, k - 1, u)
        )
    return out


@pytest.mark.parametrize("degree", [1, 2, 3, 5])
def test_bezier_matches_de_casteljau(degree):
    rng = np.random.default_rng(degree)
    ctrl = rng.normal(size=(4, degree + 1, 2))
    basis = bezier_basis(degree, 17, torch.float64)
    pts = basis.points(torch.from_numpy(ctrl)).numpy()
    for b in range(4):
        for t, u in enumerate(basis.u.numpy()):
            np.testing.assert_allclose(pts[b, t], de_casteljau(ctrl[b], u), atol=1e-12)


@pytest.mark.parametrize("num_ctrl,degree", [(4, 3), (6, 3), (5, 2), (7, 4)])
def test_bspline_matches_cox_de_boor(num_ctrl, degree):
    basis = bspline_basis(num_ctrl, degree, 13, torch.float64)
    knots = clamped_knots(num_ctrl, degree)
    ref = np.array(
        [[cox_de_boor(knots, m, degree, u) for m in range(num_ctrl)] for u in basis.u.numpy()]
    )
    np.testing.assert_allclose(basis.position.numpy(), ref, atol=1e-12)
    np.testing.assert_allclose(basis.position.sum(1).numpy(), 1.0, atol=1e-12)


def test_clamped_bspline_with_degree_plus_one_points_is_bezier():
    a = bspline_basis(4, 3, 9, torch.float64)
    b = bezier_basis(3, 9, torch.float64)
    torch.testing.assert_close(a.position, b.position)
    torch.testing.assert_close(a.velocity, b.velocity)


@pytest.mark.parametrize(
    "make",
    [lambda: bezier_basis(3, 21, torch.float64), lambda: bspline_basis(6, 3, 21, torch.float64)],
)
def test_tangent_matches_finite_difference_and_yaw_follows_it(make):
    basis = make()
    ctrl = torch.randn(
        3, basis.num_ctrl, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0)
    )
    poses = basis.poses(ctrl)
    tan = basis.tangents(ctrl)
    # central differences of the same curve sampled 100x finer
    fine = (
        bezier_basis(3, 2001, torch.float64)
        if basis.kind == "bezier"
        else bspline_basis(6, 3, 2001, torch.float64)
    )
    pf = fine.points(ctrl)
    for t in range(1, basis.num_points - 1):
        k = t * 100
        fd = (pf[:, k + 1] - pf[:, k - 1]) / (2 * (fine.u[1] - fine.u[0]))
        torch.testing.assert_close(tan[:, t], fd, atol=1e-4, rtol=1e-4)
        # blade normal (cos yaw, sin yaw) is parallel to the direction of motion
        direction = tan[:, t] / tan[:, t].norm(dim=-1, keepdim=True)
        normal = torch.stack([poses[:, t, 2].cos(), poses[:, t, 2].sin()], -1)
        torch.testing.assert_close(normal, direction, atol=1e-5, rtol=0)


def test_straight_push_is_evenly_spaced_with_constant_yaw():
    start = torch.tensor([[0.4, -0.05], [0.6, 0.1]], dtype=torch.float64)
    end = torch.tensor([[0.55, 0.05], [0.45, 0.1]], dtype=torch.float64)
    poses = straight_push(start, end, 11)
    assert poses.shape == (2, 11, 3)
    torch.testing.assert_close(poses[:, 0, :2], start)
    torch.testing.assert_close(poses[:, -1, :2], end)
    gaps = waypoint_spacing(poses[..., :2])
    torch.testing.assert_close(gaps, gaps[:, :1].expand_as(gaps))
    torch.testing.assert_close(path_length(poses[..., :2]), (end - start).norm(dim=-1))
    d = end - start
    torch.testing.assert_close(poses[..., 2], torch.atan2(d[:, 1], d[:, 0])[:, None].expand(2, 11))
    assert math.isclose(poses[1, 0, 2].item(), math.pi)


def test_poses_gradcheck_float64():
    basis = bezier_basis(3, 6, torch.float64)
    ctrl = torch.randn(2, 4, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    ctrl.requires_grad_(True)
    assert torch.autograd.gradcheck(basis.poses, (ctrl,))


def test_degenerate_tangent_gives_finite_gradient():
    tan = torch.zeros(3, 2, dtype=torch.float64, requires_grad=True)
    yaw = tangent_yaw(tan)
    yaw.sum().backward()
    assert torch.isfinite(tan.grad).all()
    assert (yaw == 0).all()


def test_num_waypoints_keeps_spacing():
    assert num_waypoints(0.15, 0.015) == 11
    assert num_waypoints(0.16, 0.015) == 12
    with pytest.raises(ValueError, match="positive"):
        num_waypoints(0.0, 0.015)


def test_bad_input_raises():
    with pytest.raises(ValueError, match="degree"):
        bezier_basis(0, 5)
    with pytest.raises(ValueError, match="waypoints"):
        bezier_basis(3, 1)
    with pytest.raises(ValueError, match="control points"):
        bspline_basis(3, 3, 5)
    with pytest.raises(ValueError, match="control points"):
        bezier_basis(3, 5).poses(torch.zeros(2, 3, 2))


def _check_partition_and_ends(basis) -> None:
    pos, vel = basis.position.numpy(), basis.velocity.numpy()
    np.testing.assert_allclose(pos.sum(1), 1.0, atol=1e-12)  # affine: rows sum to 1
    np.testing.assert_allclose(vel.sum(1), 0.0, atol=1e-9)  # so a constant curve stands still
    assert pos.min() >= -1e-12
    # the curve starts at the first control point and ends at the last
    np.testing.assert_allclose(pos[0], np.eye(basis.num_ctrl)[0], atol=1e-12)
    np.testing.assert_allclose(pos[-1], np.eye(basis.num_ctrl)[-1], atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(degree=st.integers(1, 7), num_points=st.integers(2, 40))
def test_bezier_basis_is_a_partition_of_unity_through_the_end_points(degree, num_points):
    _check_partition_and_ends(bezier_basis(degree, num_points, torch.float64))


@settings(max_examples=25, deadline=None)
@given(degree=st.integers(1, 5), extra=st.integers(0, 6), num_points=st.integers(2, 40))
def test_bspline_basis_is_a_partition_of_unity_through_the_end_points(degree, extra, num_points):
    _check_partition_and_ends(bspline_basis(degree + 1 + extra, degree, num_points, torch.float64))


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    angle=st.floats(-math.pi, math.pi),
    shift=st.tuples(st.floats(-1, 1), st.floats(-1, 1)),
    bspline=st.booleans(),
)
def test_poses_move_with_their_control_points(seed, angle, shift, bspline):
    basis = (
        bspline_basis(6, 3, 15, torch.float64) if bspline else bezier_basis(3, 15, torch.float64)
    )
    g = torch.Generator().manual_seed(seed)
    ctrl = torch.randn(basis.num_ctrl, 2, dtype=torch.float64, generator=g)
    ctrl = ctrl + 0.5 * torch.arange(basis.num_ctrl, dtype=torch.float64)[:, None]  # moving
    c, s = math.cos(angle), math.sin(angle)
    rot = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    offset = torch.tensor(shift, dtype=torch.float64)
    poses = basis.poses(ctrl)
    moved = basis.poses(ctrl @ rot.T + offset)
    # positions follow the rigid motion, and every yaw turns by its angle
    torch.testing.assert_close(moved[:, :2], poses[:, :2] @ rot.T + offset)
    turned = torch.remainder(moved[:, 2] - poses[:, 2] - angle + math.pi, 2 * math.pi) - math.pi
    moving = basis.tangents(ctrl).norm(dim=-1) > 1e-6
    assert turned[moving].abs().max() < 1e-9
