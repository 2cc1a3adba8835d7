"""Mass transport: the Taichi kernel against a numpy loop and the torch reference, float64
gradcheck, and the transport-head model's mass conservation on recorded fields."""

import math
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from nfd_taichi import Grid
from nfd_taichi.fields.transport import transport, transport_reference
from nfd_taichi.models import ModelConfig, NFDModel

HELDOUT = Path(__file__).parent / "data" / "heldout_small.h5"


def transport_numpy(s: np.ndarray, shift: np.ndarray, blocked: np.ndarray) -> np.ndarray:
    """The module's definition, one source pixel and one corner at a time."""
    bsz, h, w = s.shape
    out = np.zeros_like(s)
    for b in range(bsz):
        for i in range(h):
            for j in range(w):
                m = s[b, i, j]
                out[b, i, j] += m * blocked[b, i, j]
                move = m * (1 - blocked[b, i, j])
                pi, pj = i + shift[b, 0, i, j], j + shift[b, 1, i, j]
                i0, j0 = math.floor(pi), math.floor(pj)
                fi, fj = pi - i0, pj - j0
                for a in (0, 1):
                    for c in (0, 1):
                        wgt = (fi if a else 1 - fi) * (fj if c else 1 - fj)
                        ti, tj = i0 + a, j0 + c
                        o = 1 - blocked[b, ti, tj] if 0 <= ti < h and 0 <= tj < w else 0.0
                        if o > 0:
                            out[b, ti, tj] += move * wgt * o
                        out[b, i, j] += move * wgt * (1 - o)
    return out


def random_case(seed: int, b: int, h: int, w: int, reach: float, dtype=torch.float64):
    gen = torch.Generator().manual_seed(seed)
    s = torch.rand(b, h, w, generator=gen, dtype=dtype) * (torch.rand(b, h, w, generator=gen) > 0.3)
    shift = (torch.rand(b, 2, h, w, generator=gen, dtype=dtype) * 2 - 1) * reach
    blocked = torch.rand(b, h, w, generator=gen, dtype=dtype)
    blocked = torch.where(blocked > 0.75, blocked, torch.zeros_like(blocked))
    blocked[:, :2, :2] = 1.0  # fully blocked pixels too
    return s, shift, blocked


@settings(max_examples=12, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    b=st.integers(1, 3),
    h=st.integers(1, 9),
    w=st.integers(1, 9),
    reach=st.floats(0.0, 12.0),
)
def test_kernel_matches_numpy_and_torch_references(seed, b, h, w, reach):
    s, shift, blocked = random_case(seed, b, h, w, reach)
    out = transport(s, shift, blocked)
    want = transport_numpy(s.numpy(), shift.numpy(), blocked.numpy())
    np.testing.assert_allclose(out.numpy(), want, rtol=0, atol=1e-12)
    torch.testing.assert_close(transport_reference(s, shift, blocked), out, rtol=0, atol=1e-12)
    # conserved, never negative, and no mass into or out of a fully blocked pixel
    torch.testing.assert_close(out.sum((1, 2)), s.sum((1, 2)), rtol=1e-12, atol=1e-12)
    assert out.min() >= 0
    full = blocked == 1
    assert torch.equal(out[full], s[full])


def maps_case(seed: int, b: int, hb: int, wb: int, stem: int, n: int, max_shift: float):
    """A field, its maps in the stem-block layout and the same move as pixel-order shifts."""
    gen = torch.Generator().manual_seed(seed)
    h, w = hb * stem, wb * stem
    s = torch.rand(b, h, w, generator=gen, dtype=torch.float64)
    s = s * (torch.rand(b, h, w, generator=gen) > 0.3)
    maps = torch.rand(b, hb, wb, stem * stem * n, generator=gen, dtype=torch.float64)
    per_pixel = torch.empty(b, n, h, w, dtype=torch.float64)
    for i in range(stem):
        for j in range(stem):
            for a in range(n):
                per_pixel[:, a, i::stem, j::stem] = maps[..., (i * stem + j) * n + a]
    shift = max_shift * (2 * per_pixel[:, :2] - 1)
    share = per_pixel[:, 2] if n == 3 else torch.ones_like(s)
    return s, maps, shift, share


@pytest.mark.parametrize("stem, n", [(1, 2), (2, 2), (2, 3), (3, 3)])
def test_the_maps_kernel_is_the_gated_transport_of_its_shifts(stem, n):
    from nfd_taichi.fields.transport import transport_maps

    for seed in range(3):
        s, maps, shift, share = maps_case(seed, 2, 3, 4, stem, n, 5.0)
        blocked = torch.rand(s.shape[1:], dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
        blocked = torch.where(blocked > 0.7, blocked, torch.zeros_like(blocked))
        out = transport_maps(s, maps, blocked, stem, 5.0)
        moving = (share * s).numpy()
        want = (s.numpy() - moving) + transport_numpy(
            moving, shift.numpy(), np.broadcast_to(blocked.numpy(), s.shape)
        )
        np.testing.assert_allclose(out.numpy(), want, rtol=0, atol=1e-12)
        torch.testing.assert_close(out.sum((1, 2)), s.sum((1, 2)), rtol=1e-12, atol=1e-12)
        assert out.min() >= 0


@pytest.mark.parametrize("n", [2, 3])
def test_the_maps_kernel_gradcheck_float64(n):
    from nfd_taichi.fields.transport import transport_maps

    s, maps, _, _ = maps_case(5, 2, 3, 3, 2, n, 3.0)
    blocked = torch.zeros(s.shape[1:], dtype=torch.float64)
    blocked[0, :] = 1.0
    blocked[2, 3] = 0.4
    assert torch.autograd.gradcheck(
        lambda a, u: transport_maps(a, u, blocked, 2, 3.0),
        (s.requires_grad_(True), maps.requires_grad_(True)),
    )


def test_the_maps_kernel_refuses_maps_that_do_not_fit():
    from nfd_taichi.fields.transport import transport_maps

    s = torch.rand(2, 4, 4)
    with pytest.raises(ValueError, match="maps must be"):
        transport_maps(s, torch.rand(2, 2, 2, 5), None, 2, 8.0)
    with pytest.raises(ValueError, match="maps must be"):
        transport_maps(s, torch.rand(2, 4, 4, 12), None, 2, 8.0)
    with pytest.raises(ValueError, match="dtype"):
        transport_maps(s, torch.rand(2, 2, 2, 12, dtype=torch.float64), None, 2, 8.0)


def test_gradcheck_float64_against_finite_differences():
    s, shift, blocked = random_case(3, 2, 7, 8, 3.0)
    s.requires_grad_(True)
    shift.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, d: transport(a, d, blocked), (s, shift))
    # and the same gradients as autograd through the torch reference
    g = torch.randn(2, 7, 8, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    got = torch.autograd.grad((transport(s, shift, blocked) * g).sum(), (s, shift))
    ref = torch.autograd.grad((transport_reference(s, shift, blocked) * g).sum(), (s, shift))
    for a, r in zip(got, ref, strict=True):
        torch.testing.assert_close(a, r, rtol=0, atol=1e-12)


def test_float32_broadcast_blocked_and_batch_independence():
    s, shift, _ = random_case(5, 4, 16, 12, 5.0, torch.float32)
    wall = torch.zeros(16, 12)
    wall[6:9, 4:7] = 1.0
    out = transport(s, shift, wall)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out.sum((1, 2)), s.sum((1, 2)), rtol=1e-6, atol=0)
    # a field's result does not depend on the others in its batch (byte for byte)
    assert torch.equal(transport(s[2:3], shift[2:3], wall), out[2:3])
    assert torch.equal(transport(s, shift, wall), out)  # repeatable
    assert torch.equal(out[:, 6:9, 4:7], s[:, 6:9, 4:7])


def test_whole_pixel_shift_moves_mass_exactly():
    s = torch.zeros(1, 5, 5, dtype=torch.float64)
    s[0, 1, 1] = 0.7
    shift = torch.zeros(1, 2, 5, 5, dtype=torch.float64)
    shift[0, :, 1, 1] = torch.tensor([2.0, 1.0])
    out = transport(s, shift)
    assert out[0, 3, 2] == pytest.approx(0.7) and out.sum() == pytest.approx(0.7)
    shift[0, :, 1, 1] = torch.tensor([9.0, 0.0])  # off the image: stays
    assert transport(s, shift)[0, 1, 1] == pytest.approx(0.7)


def test_bad_input_raises():
    s = torch.zeros(2, 4, 4)
    with pytest.raises(ValueError, match="shift must be"):
        transport(s, torch.zeros(2, 4, 4))
    with pytest.raises(ValueError, match="blocked must be"):
        transport(s, torch.zeros(2, 2, 4, 4), torch.zeros(3, 4, 4))
    with pytest.raises(ValueError, match="NaN"):
        transport(s, torch.full((2, 2, 4, 4), float("nan")))


# -- the transport head ------------------------------------------------------------------


def _shaken(model: NFDModel, seed: int) -> NFDModel:
    """The model with large random output weights: shifts of several pixels everywhere."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        model.out.weight.copy_(torch.randn(model.out.weight.shape, generator=gen) * 2.0)
        model.out.bias.copy_(torch.randn(model.out.bias.shape, generator=gen))
    return model


def _pushes(grid: Grid, centre: np.ndarray, gen: np.random.Generator, n: int) -> torch.Tensor:
    """``n`` pushes of 13 waypoints: straight and turning, through, beside and away from
    ``centre``."""
    out = []
    for k in range(n):
        kind = k % 3
        heading = gen.uniform(-math.pi, math.pi)
        d = np.array([math.cos(heading), math.sin(heading)])
        offset = {0: 0.0, 1: 0.06, 2: 0.25}[kind]  # through, beside, away
        start = centre - 0.12 * d + offset * np.array([-d[1], d[0]])
        turn = gen.uniform(-2.6, 2.6) if k % 2 else 0.0
        t = np.linspace(0, 1, 13)
        yaw = heading + turn * t
        xy = (
            start
            + 0.24
            * np.stack([np.cos(heading + turn * t / 2), np.sin(heading + turn * t / 2)], 1)
            * t[:, None]
        )
        xy[:, 0] = np.clip(xy[:, 0], grid.x_min, grid.x_max)
        xy[:, 1] = np.clip(xy[:, 1], grid.y_min, grid.y_max)
        out.append(np.concatenate([xy, yaw[:, None]], 1))
    return torch.tensor(np.stack(out), dtype=torch.float32)


@pytest.mark.parametrize("rect", [False, True])
def test_transport_model_conserves_mass_on_recorded_fields(rect):
    base = Grid()
    with h5py.File(HELDOUT, "r") as f:
        fields = torch.from_numpy(np.asarray(f["s_t"][::17], dtype=np.float32))  # [8, 64, 64]
    model = _shaken(NFDModel(base, ModelConfig(head="transport")), 0)
    grid = Grid.rect(0.5, 1.0, base.resolution) if rect else base
    if rect:  # the recorded piles placed at random in the 80 × 160 field
        gen = torch.Generator().manual_seed(1)
        big = torch.zeros(len(fields), *grid.shape)
        for b, f in enumerate(fields):
            i = int(torch.randint(0, grid.shape[0] - 64 + 1, (1,), generator=gen))
            j = int(torch.randint(0, grid.shape[1] - 64 + 1, (1,), generator=gen))
            big[b, i : i + 64, j : j + 64] = f
        fields = big
        model = model.on_grid(grid)
    gen = np.random.default_rng(2)
    for b in range(len(fields)):
        s0 = fields[b : b + 1].expand(6, -1, -1).contiguous()
        w = s0[0] / s0[0].sum()
        centre = np.array(
            [float((grid.pixel_centers()[0] * w).sum()), float((grid.pixel_centers()[1] * w).sum())]
        )
        poses = _pushes(grid, centre, gen, 6)
        with torch.no_grad():
            for crop in (None, 32):
                frames = model.rollout(s0, poses, crop=crop, crop_margin=4 if crop else 0)
                mass = frames.sum((2, 3)) / s0.sum((1, 2))[:, None]
                assert (mass - 1).abs().max() < 1e-4, (b, crop)
                assert frames.min() >= 0
                moved = (frames[:, -1] - s0).abs().sum((1, 2)) / s0.sum((1, 2))
                assert moved.max() > 1e-2  # the shaken net does move mass


def test_transport_head_starts_at_identity_and_round_trips(tmp_path):
    model = NFDModel(Grid(), ModelConfig(head="transport", max_shift=6.0))
    s = torch.rand(2, 64, 64)
    poses = torch.tensor([[[0.4, 0.0, 0.0], [0.43, 0.0, 0.3]]] * 2)
    assert torch.equal(model.rollout(s, poses)[:, -1], s)
    _shaken(model, 3).save(tmp_path / "m.pt")
    back = NFDModel.load(tmp_path / "m.pt")
    assert back.config.head == "transport" and back.config.max_shift == 6.0
    with torch.no_grad():
        assert torch.equal(back.rollout(s, poses), model.rollout(s, poses))
    with pytest.raises(ValueError, match="max_shift"):
        ModelConfig(head="transport", max_shift=0.0)


def test_transport_rollouts_move_no_mass_into_an_obstacle():
    grid = Grid()
    model = _shaken(NFDModel(grid, ModelConfig(head="transport")), 4)
    assert model.conserves_mass and not NFDModel(grid).conserves_mass
    obstacle = grid.disk_mask((0.5, 0.0), 0.04).float()
    s0 = (grid.disk_mask((0.44, 0.0), 0.05).float() * 0.7 * (1 - obstacle))[None].expand(3, -1, -1)
    poses = torch.tensor(
        [[[0.38, 0.0, 0.0], [0.41, 0.0, 0.0], [0.44, 0.0, 0.0], [0.47, 0.0, 0.0]]] * 3
    )
    with torch.no_grad():
        for crop in (None, 32):
            free = model.rollout(s0, poses, crop=crop, crop_margin=4 if crop else 0)
            walled = model.rollout(
                s0, poses, crop=crop, crop_margin=4 if crop else 0, blocked=obstacle
            )
            inside = obstacle.bool()
            assert free[:, -1][:, inside].sum() > 1.0  # the shaken net does move mass there
            assert walled[:, :, inside].abs().max() == 0  # with the wall, none arrives
            torch.testing.assert_close(walled.sum((2, 3)), s0.sum((1, 2))[:, None].expand(3, 3))


def test_a_transport_model_plans_round_an_obstacle_without_balancing():
    from nfd_taichi.planning import Task, config_for_model, plan_push

    grid = Grid()
    model = _shaken(NFDModel(grid, ModelConfig(head="transport")), 5)
    model.training_info = {"waypoint_spacing": 0.03}
    obstacle = grid.disk_mask((0.5, 0.05), 0.03)
    task = Task("gather", grid, [{"center": (0.58, 0.1), "half_size": (0.06, 0.06)}], obstacle)
    s = grid.disk_mask((0.44, -0.05), 0.04).float() * 0.7
    cfg = config_for_model(model, planner="opt", samples=8, refine=4, iters=2, seed=0)
    plan = plan_push(model, s, task, cfg, seed=0)
    assert np.isfinite(plan.predicted_cost) and plan.still_cost is not None
    # the planner's cost is the task cost of the unscaled prediction (no mass balancing)
    with torch.no_grad():
        pred = model.rollout(
            s[None], plan.waypoints[None], crop=cfg.crop, crop_margin=cfg.crop_margin,
            blocked=obstacle,
        )  # fmt: skip
    assert pred[:, :, obstacle].abs().max() == 0
    torch.testing.assert_close(pred[0, -1].sum(), s.sum())


def test_spill_overflow_conserves_mass_caps_density_and_spares_blocked_pixels():
    from nfd_taichi.fields.transport import spill_overflow

    gen = torch.Generator().manual_seed(0)
    s = torch.rand(2, 12, 12, generator=gen, dtype=torch.float64) * 0.6
    s[:, 4:6, 4:6] = 2.5  # a pile-up of 4 pixels, 6 pixels of excess
    wall = torch.zeros(12, 12, dtype=torch.float64)
    wall[3, :] = 1.0
    out = spill_overflow(s, wall, 4)
    torch.testing.assert_close(out.sum((1, 2)), s.sum((1, 2)), rtol=1e-12, atol=1e-12)
    assert out.max() <= 1 + 1e-12 and out.min() >= 0
    assert torch.equal(out[:, 3], s[:, 3])  # a blocked row receives nothing
    # a numpy loop of one round: each pixel's excess to its ring, by the room there
    one = spill_overflow(s, wall, 1)[0].numpy()
    f, o = s[0].numpy(), 1 - wall.numpy()
    want = f.copy()
    for i in range(12):
        for j in range(12):
            e = max(f[i, j] - 1, 0)
            ring = [(a, b) for a in range(i - 1, i + 2) for b in range(j - 1, j + 2)
                    if (a, b) != (i, j) and 0 <= a < 12 and 0 <= b < 12]  # fmt: skip
            room = {q: max(1 - f[q], 0) * o[q] for q in ring}
            total = sum(room.values())
            if e > 0 and total > 0:
                want[i, j] -= e
                for q, r in room.items():
                    want[q] += e * r / total
    np.testing.assert_allclose(one, want, rtol=0, atol=1e-12)
    s.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a: spill_overflow(a, wall, 2), (s,))


def test_a_spilling_transport_model_keeps_mass_and_density_in_range():
    model = _shaken(NFDModel(Grid(), ModelConfig(head="transport", spill_steps=4)), 6)
    with h5py.File(HELDOUT, "r") as f:
        s0 = torch.from_numpy(np.asarray(f["s_t"][:4], dtype=np.float32))
    poses = torch.tensor([[[0.4, -0.05, 0.3], [0.43, -0.04, 0.5], [0.46, -0.02, 0.7]]] * 4)
    with torch.no_grad():
        plain = _shaken(NFDModel(Grid(), ModelConfig(head="transport")), 6).rollout(s0, poses)
        spilt = model.rollout(s0, poses, crop=32, crop_margin=4)
    assert plain.max() > 1.2  # the shaken net piles mass up
    assert (
        spilt.max() < plain.max() and (spilt > 1.01).float().mean() < (plain > 1.01).float().mean()
    )
    torch.testing.assert_close(spilt.sum((2, 3)), s0.sum((1, 2))[:, None].expand(4, 2))
    assert "spill4" in model.label


def test_a_stay_gated_transport_model_starts_at_identity_and_keeps_mass():
    config = ModelConfig(head="transport", stay_gate=True)
    model = NFDModel(Grid(), config)
    assert model.out.out_channels == 3 * 4 and "stay-gate" in model.label
    s = torch.rand(2, 64, 64)
    poses = torch.tensor([[[0.4, 0.0, 0.0], [0.43, 0.0, 0.3], [0.46, 0.01, 0.5]]] * 2)
    with torch.no_grad():
        torch.testing.assert_close(model.rollout(s, poses)[:, -1], s, rtol=0, atol=1e-6)
        shaken = _shaken(model, 7).rollout(s, poses, crop=32, crop_margin=4)
    torch.testing.assert_close(shaken.sum((2, 3)), s.sum((1, 2))[:, None].expand(2, 2))
    assert shaken.min() >= 0 and (shaken[:, -1] - s).abs().sum() > 1.0
    assert ModelConfig.from_dict(config.to_dict()) == config
