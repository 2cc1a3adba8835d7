"""The space-to-depth stem, additive skips, the receptive-field bound and cropped rollouts."""

import math

import pytest
import torch

from nfd_taichi import Grid
from nfd_taichi.models.nfd import ModelConfig, NFDModel

STEM = ModelConfig((8, 16), stem=2, skip="add")
CLASSIC = ModelConfig((6, 12, 24), stem=1, skip="concat")
CONFIGS = [
    STEM,
    ModelConfig((4, 8, 16), stem=2, skip="add"),
    ModelConfig((4, 6, 8), stem=1, skip="concat"),
    CLASSIC,
]


def _random_model(config: ModelConfig, grid: Grid | None = None, seed: int = 0) -> NFDModel:
    """An untrained model whose every pixel responds (large random weights, open gates)."""
    torch.manual_seed(seed)
    model = NFDModel(grid, config).double().eval()
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, 0.5)
    return model


def _pile(batch: int, grid: Grid, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(batch, *grid.shape, generator=g, dtype=torch.float64) < 0.3).double()


def _pushes(grid: Grid, centres, steps: int = 3, length: float = 0.03) -> torch.Tensor:
    """Straight pushes from each centre ``(x, y, yaw)``, ``[B, steps + 1, 3]`` (float64)."""
    out = []
    for x, y, yaw in centres:
        t = torch.linspace(0, length, steps + 1, dtype=torch.float64)
        out.append(torch.stack([x + t * math.cos(yaw), y + t * math.sin(yaw),
                                torch.full_like(t, yaw)], -1))  # fmt: skip
    return torch.stack(out)


@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: f"{c.channels}-stem{c.stem}-{c.skip}")
def test_shapes_range_any_size_and_padding(config):
    model = NFDModel(config=config).eval()
    assert model.alignment == config.stem * 2 ** (len(config.channels) - 1)
    g = torch.Generator().manual_seed(1)
    for h, w in [(64, 64), (30, 42), (33, 29)]:
        s, r0, r1 = (torch.rand(2, h, w, generator=g) for _ in range(3))
        with torch.no_grad():
            out = model(s, r0, r1)
            ph, pw = (-h) % model.alignment, (-w) % model.alignment
            ref = model(*[torch.nn.functional.pad(x, (0, pw, 0, ph)) for x in (s, r0, r1)])
        assert out.shape == (2, h, w) and 0 <= float(out.min()) and float(out.max()) <= 1
        torch.testing.assert_close(out, ref[:, :h, :w], atol=1e-6, rtol=0)


def test_stem_gated_head_starts_near_the_identity():
    """Every sub-pixel's gate starts nearly closed, not only the first one's."""
    torch.manual_seed(0)
    model = NFDModel(config=STEM).eval()
    s = _pile(2, model.grid).float()
    r = model.render(_pushes(model.grid, [(0.5, 0.0, 0.0), (0.45, 0.05, 1.0)], 1).float())
    with torch.no_grad():
        out = model(s, r[:, 0], r[:, 1])
    assert float((out - s).abs().max()) < 0.1


@pytest.mark.parametrize("config", CONFIGS[:3], ids=lambda c: f"{c.channels}-stem{c.stem}")
def test_receptive_radius_bounds_the_influence_of_an_input_pixel(config):
    grid = Grid(size=0.6, n=96, center=(0.5, 0.0))
    torch.manual_seed(1)
    model = NFDModel(grid, config).double().eval()
    with torch.no_grad():
        model.out.bias.zero_()  # open gates: the output depends on the net everywhere
    radius = model.receptive_radius()
    g = torch.Generator().manual_seed(2)
    x = torch.rand(1, 3, *grid.shape, generator=g, dtype=torch.float64).requires_grad_()
    out = model(x[:, 0], x[:, 1], x[:, 2])
    i = j = 48
    (grad,) = torch.autograd.grad(out[0, i, j], x)
    reach = grad.abs().sum((0, 1)) > 0
    rows, cols = torch.nonzero(reach, as_tuple=True)
    assert int((rows - i).abs().max()) <= radius and int((cols - j).abs().max()) <= radius
    # and the bound is not loose by more than a few blocks
    assert int((rows - i).abs().max()) >= radius - 2 * model.alignment


@pytest.mark.parametrize("config", CONFIGS[:3], ids=lambda c: f"{c.channels}-stem{c.stem}")
def test_crop_rollout_equals_full_rollout_where_the_crop_covers_the_receptive_field(config):
    grid = Grid(size=0.8, n=128, center=(0.5, 0.0))  # 6.25 mm pixels, room for interior windows
    model = _random_model(config, grid, seed=3)
    margin = model.receptive_radius()
    crop = math.ceil((2 * margin + 16) / model.alignment) * model.alignment
    s0 = _pile(3, grid, seed=4)
    # one push in the middle, one at a corner (the window meets the field's border), one between
    poses = _pushes(grid, [(0.5, 0.0, 0.3), (0.14, -0.36, 2.0), (0.7, 0.15, -1.2)], steps=1)
    with torch.no_grad():
        full = model.rollout(s0, poses)[:, 0]
        part = model.rollout(s0, poses, crop=crop, crop_margin=margin)[:, 0]
    origin = model.crop_windows(poses, crop)[:, 0]
    n = grid.n
    for b in range(3):
        i0, j0 = origin[b].tolist()
        lo_i, hi_i = (i0 + margin if i0 > 0 else 0), (i0 + crop - margin if i0 + crop < n else n)
        lo_j, hi_j = (j0 + margin if j0 > 0 else 0), (j0 + crop - margin if j0 + crop < n else n)
        written = torch.zeros(n, n, dtype=torch.bool)
        written[lo_i:hi_i, lo_j:hi_j] = True
        assert written.sum() >= 16 * 16
        torch.testing.assert_close(part[b][written], full[b][written], atol=1e-10, rtol=0)
        assert torch.equal(part[b][~written], s0[b][~written])  # the rest stays as it was
        assert float((full[b] - s0[b])[written].abs().max()) > 1e-2  # and the net does act there
    assert origin[1].tolist() == [0, 0]


def test_crop_rollout_follows_the_blade_over_several_steps_and_is_differentiable():
    grid = Grid(size=0.4, n=64, center=(0.5, 0.0))
    model = _random_model(STEM, grid, seed=5)
    s0 = _pile(2, grid, seed=6).requires_grad_()
    poses = _pushes(grid, [(0.42, -0.1, 0.5), (0.55, 0.1, -2.5)], steps=6, length=0.12)
    poses = poses.clone().requires_grad_()
    out = model.rollout(s0, poses, crop=24, crop_margin=4)
    assert out.shape == (2, 6, 64, 64)
    windows = model.crop_windows(poses, 24)
    assert (windows[:, 0] != windows[:, -1]).any(-1).all()  # the window moved with the blade
    (out[:, -1] * grid.pixel_centers(torch.float64)[0]).sum().backward()
    assert torch.isfinite(poses.grad).all() and poses.grad[:, :, :2].abs().sum() > 0
    assert torch.isfinite(s0.grad).all()


def test_crop_rollout_gradcheck_float64():
    grid = Grid(size=0.2, n=32, center=(0.5, 0.0))
    torch.manual_seed(7)
    model = NFDModel(grid, ModelConfig((2, 3), stem=2, skip="add")).double().eval()
    s0 = _pile(1, grid, seed=8).requires_grad_()
    poses = _pushes(grid, [(0.48, -0.01, 0.4)], steps=2, length=0.012).requires_grad_()
    assert torch.autograd.gradcheck(
        lambda p, x: model.rollout(x, p, crop=16, crop_margin=2), (poses, s0), atol=1e-6,
        fast_mode=True,
    )  # fmt: skip


def test_windowed_rollout_terms_equal_the_whole_field_ones():
    """The planner's terms from the windows — the last field, ⟨w, s_t⟩ from the changes,
    ⟨w, r(x_i)⟩ from the blade in the windows — equal those of the frames and of the
    whole-field rendering, and carry the same gradient."""
    grid = Grid(size=0.4, n=64, center=(0.5, 0.0))
    model = _random_model(STEM, grid, seed=11)
    s0 = _pile(3, grid, seed=12)
    poses = _pushes(grid, [(0.42, -0.1, 0.5), (0.55, 0.1, -2.5), (0.34, -0.17, 0.0)], steps=5,
                    length=0.1).requires_grad_()  # fmt: skip
    weight = torch.rand(
        grid.shape, generator=torch.Generator().manual_seed(13), dtype=torch.float64
    )
    roll = model.rollout_windows(s0, poses, crop=24, crop_margin=4)
    frames = model.rollout(s0, poses, crop=24, crop_margin=4)
    torch.testing.assert_close(roll.frames(s0), frames, atol=1e-12, rtol=0)
    torch.testing.assert_close(roll.final, frames[:, -1], atol=1e-12, rtol=0)
    dense_state = frames.flatten(2) @ weight.flatten()
    torch.testing.assert_close(roll.state_dots(s0, weight), dense_state, atol=1e-9, rtol=0)
    dense_blade = model.render(poses).flatten(2) @ weight.flatten()
    torch.testing.assert_close(roll.pusher_dots(weight), dense_blade, atol=1e-9, rtol=0)
    torch.testing.assert_close(roll.start_dot(weight), dense_blade[:, 0], atol=1e-9, rtol=0)
    torch.testing.assert_close(
        roll.state_dots(s0[:1], weight)[:1], dense_state[:1], atol=1e-9, rtol=0
    )
    assert float(dense_blade.min()) > 0.1  # the blade does cover weighted pixels
    (g_win,) = torch.autograd.grad(
        (roll.state_dots(s0, weight) + roll.pusher_dots(weight)[:, 1:]).sum(), poses
    )
    (g_full,) = torch.autograd.grad((dense_state + dense_blade[:, 1:]).sum(), poses)
    torch.testing.assert_close(g_win, g_full, atol=1e-8, rtol=1e-6)
    assert float(g_full[:, :, :2].abs().sum()) > 0


def test_crop_as_large_as_the_field_is_the_full_rollout_and_bad_crops_are_refused():
    model = _random_model(STEM)
    s0 = _pile(1, model.grid)
    poses = _pushes(model.grid, [(0.5, 0.0, 0.0)], steps=2)
    torch.testing.assert_close(model.rollout(s0, poses, crop=64), model.rollout(s0, poses))
    with pytest.raises(ValueError, match="multiple of the net's alignment 4"):
        model.rollout(s0, poses, crop=30)
    with pytest.raises(ValueError, match="crop_margin"):
        model.rollout(s0, poses, crop=32, crop_margin=16)


def test_variant_round_trips_and_old_checkpoints_read_as_the_classic_unet(tmp_path):
    torch.manual_seed(9)
    model = NFDModel(config=STEM)
    model.save(tmp_path / "m.pt")
    back = NFDModel.load(tmp_path / "m.pt")
    assert back.config == STEM and back.label == "NFD 8/16 stem2 add"
    ckpt = NFDModel(config=CLASSIC).checkpoint_dict()
    del ckpt["config"]["stem"], ckpt["config"]["skip"]  # written before these options existed
    assert NFDModel.from_checkpoint(ckpt).config == CLASSIC
    with pytest.raises(ValueError, match="stem"):
        ModelConfig(stem=0)
    with pytest.raises(ValueError, match="skip"):
        ModelConfig(skip="sum")


def test_stem_cuts_the_work_a_prediction():
    """FlopCounterMode counts 2 per multiply-add; the stem runs every convolution at 1/2."""
    classic = NFDModel(config=ModelConfig((8, 16), stem=1, skip="add")).flops_per_prediction()
    stem = NFDModel(config=STEM).flops_per_prediction()
    assert 3.0 < classic / stem < 4.5
    assert stem <= 7.36e6  # the paper's budget a prediction


def _textbook_forward(model: NFDModel, s, r_t, r_t1):
    """The same net written with F.pixel_unshuffle / F.pixel_shuffle and explicit gating;
    the model orders the stem's channels sub-pixel first, pixel_unshuffle input first."""
    import torch.nn.functional as F

    k, c = model.config.stem, model.config
    x = torch.stack([s, r_t, r_t1], 1)
    ph, pw = (-s.shape[-2]) % model.alignment, (-s.shape[-1]) % model.alignment
    x = F.pixel_unshuffle(F.pad(x, (0, pw, 0, ph)), k)  # channel c·k² + p, p = i·k + j
    x = x[:, [ch * k * k + p for p in range(k * k) for ch in range(3)]]  # → p·3 + c
    skips = []
    for level in range(model.levels):
        x = getattr(model, f"enc{level}")(x if level == 0 else F.max_pool2d(x, 2))
        skips.append(x)
    d = model.mid(F.max_pool2d(x, 2))
    for level in reversed(range(model.levels)):
        if c.skip == "concat":
            up = F.interpolate(d, scale_factor=2.0, mode="nearest")
            d = getattr(model, f"dec{level}")(torch.cat([up, skips[level]], 1))
        else:
            up = F.interpolate(getattr(model, f"up{level}")(d), scale_factor=2.0, mode="nearest")
            d = getattr(model, f"dec{level}")(skips[level] + up)
    z = model.out(d)  # channel p·heads + head
    heads = z.shape[1] // (k * k)
    z = z[:, [p * heads + hd for hd in range(heads) for p in range(k * k)]]  # → head·k² + p
    z = F.pixel_shuffle(z, k)[..., : s.shape[-2], : s.shape[-1]]
    if c.head == "absolute":
        return torch.sigmoid(z[:, 0])
    gate, value = torch.sigmoid(z[:, 0]), torch.sigmoid(z[:, 1])
    return (1 - gate) * s + gate * value


@pytest.mark.parametrize("config", CONFIGS + [ModelConfig((4, 8), "absolute", stem=4, skip="add")],
                         ids=lambda c: f"{c.channels}-stem{c.stem}-{c.skip}-{c.head}")  # fmt: skip
def test_forward_equals_the_textbook_pixel_shuffle_net(config):
    model = _random_model(config, seed=10)
    g = torch.Generator().manual_seed(3)
    for h, w in [(64, 64), (30, 42)]:
        s, r0, r1 = (torch.rand(2, h, w, generator=g, dtype=torch.float64) for _ in range(3))
        with torch.no_grad():
            torch.testing.assert_close(model(s, r0, r1), _textbook_forward(model, s, r0, r1))


@pytest.mark.parametrize("head", ["gated", "transport"])
def test_a_model_that_sees_obstacles_takes_the_mask_whole_and_windowed(head, tmp_path):
    grid = Grid(size=0.8, n=128, center=(0.5, 0.0))
    config = ModelConfig((8, 16), head=head, obstacle_input=True)
    model = _random_model(config, grid, seed=5)
    assert model.sees_obstacles and model.inputs == 4 and model.label.endswith(" obstacles")
    assert not NFDModel(grid, STEM).sees_obstacles
    margin = model.receptive_radius()
    crop = math.ceil((2 * margin + 16) / model.alignment) * model.alignment
    obstacle = grid.disk_mask((0.5, 0.02), 0.03).double()
    s0 = _pile(2, grid, seed=6) * (1 - obstacle)
    poses = _pushes(grid, [(0.45, 0.0, 0.0), (0.55, 0.1, 1.0)], steps=2)
    with torch.no_grad():
        seen = model.rollout(s0, poses, blocked=obstacle)
        unseen = model.rollout(s0, poses)
        windowed = model.rollout(s0, poses, crop=crop, crop_margin=margin, blocked=obstacle)
        # the mask as a fourth input: the same as a batch of masks, and it changes the step
        batch = model.rollout(s0, poses, blocked=obstacle.expand(2, -1, -1))
        step = model.step(s0, poses[:, 0], poses[:, 1], obstacle)
    torch.testing.assert_close(batch, seen, atol=1e-12, rtol=0)
    torch.testing.assert_close(step, seen[:, 0], atol=1e-12, rtol=0)
    assert float((seen - unseen).abs().max()) > 1e-3
    if head == "transport":  # walls: none of the mass enters the obstacle, windowed or not
        inside = obstacle.bool()
        for rolled in (seen, windowed):
            assert rolled[:, :, inside].abs().max() == 0
            torch.testing.assert_close(rolled.sum((2, 3)), s0.sum((1, 2))[:, None].expand(2, 2))
        return
    origin = model.crop_windows(poses, crop)
    for b in range(2):  # where the first window writes, it equals the whole-field step
        i0, j0 = origin[b, 0].tolist()
        sl = (slice(i0 + margin, i0 + crop - margin), slice(j0 + margin, j0 + crop - margin))
        torch.testing.assert_close(windowed[b, 0][sl], seen[b, 0][sl], atol=1e-10, rtol=0)
    path = tmp_path / "seeing.pt"
    model.save(path)
    again = NFDModel.load(path, grid).double().eval()
    assert again.config.obstacle_input and again.config == model.config
    for (name, a), b in zip(again.state_dict().items(), model.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b.float().double(), atol=0, rtol=0, msg=name)
    assert "obstacle_input" not in STEM.to_dict()  # older checkpoints read as before


def test_the_planner_hands_the_obstacle_to_a_model_that_sees_it():
    from nfd_taichi.planning import Task, config_for_model
    from nfd_taichi.planning.scoring import _scene

    grid = Grid()
    obstacle = grid.disk_mask((0.5, 0.05), 0.03)
    task = Task("gather", grid, [{"center": (0.58, 0.1), "half_size": (0.06, 0.06)}], obstacle)
    field = grid.disk_mask((0.44, -0.05), 0.04).float() * 0.7
    for config, walled in [(STEM, False), (ModelConfig(obstacle_input=True), True),
                           (ModelConfig(head="transport"), True)]:  # fmt: skip
        model = NFDModel(grid, config)
        model.training_info = {"waypoint_spacing": 0.03}
        cfg = config_for_model(model, planner="opt", samples=4, refine=2, iters=1, seed=0)
        scene = _scene(model, field, task, cfg, 8)
        assert ("blocked" in scene.walls) == walled
        if walled:
            assert torch.equal(scene.walls["blocked"], obstacle.float())


@pytest.mark.parametrize("stay_gate", [False, True])
def test_the_transport_head_is_its_textbook_map_in_float64(stay_gate):
    """Sub-pixel (i, j) of block (y, x) reads channels (i·k + j)·n + a: its shift
    max_shift·tanh along each axis, then its gate σ; the head moves the gated mass by the
    reference transport and leaves the rest in place. Gradients by finite differences."""
    from nfd_taichi.fields.transport import transport_reference
    from nfd_taichi.models.nfd_heads import apply_head

    config = ModelConfig(head="transport", stay_gate=stay_gate)
    b, h, w, k, n = 2, 8, 8, config.stem, 3 if stay_gate else 2
    g = torch.Generator().manual_seed(3)
    s = torch.rand(b, h, w, generator=g, dtype=torch.float64)
    z = torch.randn(b, k * k * n, h // k, w // k, generator=g, dtype=torch.float64)
    wall = torch.zeros(h, w, dtype=torch.float64)
    wall[0] = 1.0
    maps = torch.empty(b, n, h, w, dtype=torch.float64)
    for i in range(k):
        for j in range(k):
            for a in range(n):
                maps[:, a, i::k, j::k] = z[:, (i * k + j) * n + a]
    shift = config.max_shift * torch.tanh(maps[:, :2])
    moving = torch.sigmoid(maps[:, 2]) * s if stay_gate else s
    want = (s - moving) + transport_reference(moving, shift, wall)
    got = apply_head(config, s, z, wall, h, w)
    assert torch.allclose(got, want, rtol=0, atol=1e-12)
    assert torch.autograd.gradcheck(
        lambda s_, z_: apply_head(config, s_, z_, wall, h, w),
        (s.clone().requires_grad_(True), (0.3 * z).requires_grad_(True)),
    )
