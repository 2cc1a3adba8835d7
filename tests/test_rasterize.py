"""Sparse Taichi pusher rasterizer against the dense torch reference of the same formula."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from nfd_taichi import Grid, render_pusher, render_pusher_dense

GRID = Grid()


def random_poses(seed: int, shape: tuple[int, ...], dtype=torch.float64, spill: float = 0.05):
    """Poses over the workspace and a little beyond it (partly clipped footprints)."""
    gen = torch.Generator().manual_seed(seed)
    u = torch.rand(*shape, 3, generator=gen, dtype=dtype)
    lo = torch.tensor([GRID.x_min - spill, GRID.y_min - spill, -math.pi], dtype=dtype)
    span = torch.tensor([GRID.size + 2 * spill, GRID.size + 2 * spill, 2 * math.pi], dtype=dtype)
    return lo + u * span


@settings(max_examples=15, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 12),
    length=st.floats(0.01, 0.1),
    thickness=st.floats(0.003, 0.03),
    soft_px=st.floats(0.2, 2.0),
)
def test_sparse_matches_dense_float64(seed, n, length, thickness, soft_px):
    poses = random_poses(seed, (n,))
    tau = soft_px * GRID.resolution
    sparse = render_pusher(poses, GRID, length, thickness, tau)
    dense = render_pusher_dense(poses, GRID, length, thickness, tau)
    assert sparse.shape == (n, 64, 64) and sparse.dtype == torch.float64
    torch.testing.assert_close(sparse, dense, rtol=0, atol=1e-12)
    # truncated to exactly zero at the same pixels
    assert torch.equal(sparse == 0, dense == 0)


@settings(max_examples=5, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_sparse_matches_dense_float32_any_batch_shape(seed):
    poses = random_poses(seed, (2, 3, 4), dtype=torch.float32)
    sparse = render_pusher(poses, GRID)
    dense = render_pusher_dense(poses, GRID)
    assert sparse.shape == (2, 3, 4, 64, 64) and sparse.dtype == torch.float32
    # f32 reference rounding can flip a pixel on the truncation boundary (value < 4e-4)
    torch.testing.assert_close(sparse, dense, rtol=0, atol=5e-4)
    assert float((sparse - dense).abs().mean()) < 1e-6


@pytest.mark.parametrize("yaw", [0.0, 1e-12, math.pi / 2, math.pi, -math.pi / 2, 3 * math.pi / 4])
def test_axis_aligned_and_diagonal_yaws_match_dense(yaw):
    # the scanline bounds have a separate branch when the blade is axis-aligned
    xs = torch.linspace(GRID.x_min - 0.02, GRID.x_max + 0.02, 9, dtype=torch.float64)
    poses = torch.stack([xs, xs - 0.5, torch.full_like(xs, yaw)], -1)
    sparse, dense = render_pusher(poses, GRID), render_pusher_dense(poses, GRID)
    torch.testing.assert_close(sparse, dense, rtol=0, atol=1e-12)
    assert torch.equal(sparse == 0, dense == 0)


def test_occupancy_is_the_blade_rectangle_facing_yaw():
    # yaw = 0: the blade faces +x, so it is thin along x (rows) and long along y (columns)
    img = render_pusher(torch.tensor([0.5, 0.0, 0.0], dtype=torch.float64), GRID)
    assert img.shape == (64, 64)
    assert float(img.max()) <= 1.0 and float(img.min()) >= 0.0
    solid = (img > 0.25).numpy()
    rows, cols = np.nonzero(solid)
    assert np.ptp(rows) + 1 == pytest.approx(0.01 / GRID.resolution, abs=1.01)
    assert np.ptp(cols) + 1 == pytest.approx(0.05 / GRID.resolution, abs=1.01)
    # covered area ≈ L·T in pixels
    assert float(img.sum()) == pytest.approx(0.05 * 0.01 / GRID.resolution**2, rel=0.05)
    # yaw = π/2 swaps the axes
    turned = render_pusher(torch.tensor([0.5, 0.0, math.pi / 2], dtype=torch.float64), GRID)
    torch.testing.assert_close(turned, img.T, rtol=0, atol=1e-9)


def test_gradients_reach_pixels_off_the_blade():
    pose = torch.tensor([0.5, 0.0, 0.0], dtype=torch.float64, requires_grad=True)
    img = render_pusher(pose, GRID)
    # a pixel two pixels beyond the blade's face (thin side along +x)
    i = int(round((0.5 + 0.005 - GRID.x_min) / GRID.resolution + 2))
    img[i, 32].backward()
    assert abs(float(pose.grad[0])) > 1e-3


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gradcheck_float64_xy_yaw(seed):
    poses = random_poses(seed, (3,), spill=0.0).requires_grad_()
    # every image pixel, with torch's random-projection check
    assert torch.autograd.gradcheck(
        lambda p: render_pusher(p, GRID), (poses,), eps=1e-7, atol=1e-6, fast_mode=True
    )
    # full Jacobian of a few weighted sums of the image (d/dx, d/dy, d/dyaw of each pose)
    w = torch.randn(
        4, 1, 64, 64, dtype=torch.float64, generator=torch.Generator().manual_seed(seed)
    )
    assert torch.autograd.gradcheck(
        lambda p: (render_pusher(p, GRID) * w).sum((-2, -1)), (poses,), eps=1e-7, atol=1e-6
    )


def test_gradient_equals_dense_and_is_not_doubled_by_repeated_backward():
    poses = random_poses(7, (64,))
    weights = torch.randn(
        64, 64, 64, dtype=torch.float64, generator=torch.Generator().manual_seed(3)
    )

    def grad_of(render):
        leaf = poses.clone().requires_grad_()
        (render(leaf, GRID) * weights).sum().backward()
        return leaf.grad

    sparse, dense = grad_of(render_pusher), grad_of(render_pusher_dense)
    torch.testing.assert_close(sparse, dense, rtol=1e-9, atol=1e-9)
    assert float(dense.abs().max()) > 1.0  # the comparison is not of zeros
    # two backward passes over fresh graphs accumulate exactly twice, not more
    leaf = poses.clone().requires_grad_()
    for _ in range(2):
        (render_pusher(leaf, GRID) * weights).sum().backward()
    torch.testing.assert_close(leaf.grad, 2 * dense, rtol=1e-9, atol=1e-9)
    # retain_graph: the same graph backpropagated twice, also exactly twice
    leaf = poses.clone().requires_grad_()
    loss = (render_pusher(leaf, GRID) * weights).sum()
    loss.backward(retain_graph=True)
    loss.backward()
    torch.testing.assert_close(leaf.grad, 2 * dense, rtol=1e-9, atol=1e-9)


def test_deterministic_and_far_poses_render_empty():
    poses = random_poses(11, (50,))
    a, b = render_pusher(poses, GRID), render_pusher(poses, GRID)
    assert torch.equal(a, b)
    far = torch.tensor([[1e9, -1e9, 0.3], [0.5, 5.0, 0.0]], dtype=torch.float64)
    assert float(render_pusher(far, GRID).abs().sum()) == 0.0
    assert render_pusher(torch.zeros(0, 3), GRID).shape == (0, 64, 64)


@pytest.mark.parametrize(
    "poses, match",
    [
        (torch.tensor([0.5, float("nan"), 0.0]), "NaN or inf"),
        (torch.tensor([[0.5, 0.0, float("inf")]]), "NaN or inf"),
        (torch.zeros(4, 2), "trailing shape 3"),
        (torch.zeros(4, 3, dtype=torch.int64), "float32 or float64"),
        (np.zeros((4, 3)), "torch.Tensor"),
    ],
)
def test_bad_poses_raise(poses, match):
    with pytest.raises(ValueError, match=match):
        render_pusher(poses, GRID)


@pytest.mark.parametrize(
    "kw",
    [
        {"length": 0.0},
        {"thickness": -0.01},
        {"softness": 0.0},
        {"length": math.inf},
        {"softness": math.nan},
    ],
)
def test_bad_pusher_shape_raises(kw):
    with pytest.raises(ValueError, match="must be positive"):
        render_pusher(torch.zeros(3, dtype=torch.float64), GRID, **kw)


def test_kernels_benchmark_quick_run_reports_every_section(capsys):
    from nfd_taichi.benchmarks import kernels

    result = kernels.run(quick=True)
    out = capsys.readouterr().out
    assert "render_pusher fwd+bwd" in out and "distance_field" in out
    rast, dist = result["rasterizer"], result["distance_field"]
    assert rast["poses"] == 256 and dist["masks"] == 32
    assert rast["max_abs_diff"] < 1e-3  # float32; the f64 agreement is tested above
    assert dist["max_abs_diff_m"] < 1e-12
    geo = result["geodesic"]
    assert "geodesic_distance_field" in out and geo["max_abs_diff_px"] < 1e-9


def test_kernel_benchmark_times_functions_that_compute_the_same_thing():
    from scipy.sparse.csgraph import dijkstra

    from nfd_taichi.benchmarks import kernels
    from nfd_taichi.fields.distance import geodesic_distance_field, geodesic_graph

    # the rasterizer race: forward + backward of the same poses and upstream gradient
    poses = kernels.benchmark_poses(64, GRID)
    assert GRID.contains(poses[:, :2]).all()
    upstream = torch.randn(64, 64, 64, generator=torch.Generator().manual_seed(1))
    grads = []
    for render in (render_pusher, render_pusher_dense):
        leaf = poses.clone().requires_grad_()
        render(leaf, GRID).backward(upstream)
        grads.append(leaf.grad)
    scale = float(grads[1].abs().max())
    assert scale > 1.0
    torch.testing.assert_close(grads[0], grads[1], rtol=0, atol=1e-5 * scale)  # float32
    # the geodesic race: Dijkstra on the prebuilt graph gives the Taichi distances
    goal = GRID.box_mask((0.58, -0.08), (0.06, 0.06))
    obstacle = GRID.disk_mask((0.5, 0.0), 0.02)
    ref = dijkstra(
        geodesic_graph(goal.numpy(), obstacle.numpy()),
        indices=np.flatnonzero(goal.numpy()),
        min_only=True,
    ).reshape(64, 64)
    got = geodesic_distance_field(goal, obstacle, GRID).numpy() / GRID.resolution
    reached = np.isfinite(ref)
    assert reached.sum() == 64 * 64 - obstacle.sum()
    np.testing.assert_allclose(got[reached], ref[reached], rtol=0, atol=1e-9)


def test_benchmark_medians_interleave_and_warm_up():
    from nfd_taichi.benchmarks import kernels

    calls: list[str] = []
    medians = kernels.median_seconds(
        {"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}, repeats=3
    )
    assert calls == ["a", "b"] * 4  # one untimed warm-up each, then alternating rounds
    assert set(medians) == {"a", "b"}


# ---- rectangular grids --------------------------------------------------------------------

# the training square's pixels are this rectangle's first 64 columns: same x rows, same y_min
WIDE = Grid.rect(0.4, 0.8, GRID.resolution, center=(0.5, 0.2))


def test_rectangle_rendering_equals_the_square_where_they_overlap():
    assert WIDE.shape == (64, 128) and WIDE.y_min == pytest.approx(GRID.y_min)
    poses = random_poses(3, (40,), spill=0.0)  # over the square, some across its y_max side
    poses.requires_grad_(True)
    square = render_pusher(poses, GRID)
    wide = render_pusher(poses, WIDE)
    assert wide.shape == (40, 64, 128)
    torch.testing.assert_close(wide[..., :64], square, rtol=0, atol=1e-12)
    # the rest of the rectangle is the blade beyond the square's side: the dense formula
    torch.testing.assert_close(wide, render_pusher_dense(poses, WIDE), rtol=0, atol=1e-12)
    weight = torch.rand(64, 128, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    (g_wide,) = torch.autograd.grad((wide * weight).sum(), poses)
    (g_dense,) = torch.autograd.grad((render_pusher_dense(poses, WIDE) * weight).sum(), poses)
    torch.testing.assert_close(g_wide, g_dense, rtol=1e-9, atol=1e-9)


def test_rectangle_rendering_is_translation_consistent():
    # a blade moved by whole pixels along each axis moves its image by as many pixels
    tall = Grid.rect(0.8, 0.4, GRID.resolution, center=(0.6, 0.0))
    pose = torch.tensor([0.45, -0.05, 0.7], dtype=torch.float64)
    shift = torch.tensor([37 * GRID.resolution, 0.0, 0.0], dtype=torch.float64)
    a = render_pusher(pose, tall)
    b = render_pusher(pose + shift, tall)
    assert a.shape == (128, 64) and a.sum() > 1
    torch.testing.assert_close(b[37:], a[:-37], rtol=0, atol=1e-12)
    side = torch.tensor([0.0, 11 * GRID.resolution, 0.0], dtype=torch.float64)
    c = render_pusher(pose + side, tall)
    torch.testing.assert_close(c[:, 11:], a[:, :-11], rtol=0, atol=1e-12)
