import math

import pytest
import torch

from nfd_taichi import Grid
from nfd_taichi.fields.rasterize import render_pusher_dense
from nfd_taichi.models.nfd import ModelConfig, NFDModel

SMALL = Grid(size=0.1, n=8, center=(0.5, 0.0))


def classic(channels=(6, 12, 24), head: str = "gated") -> ModelConfig:
    """The classic U-Net: every level at its full resolution, concatenated skips."""
    return ModelConfig(channels, head, stem=1, skip="concat")


CLASSIC = classic()


def _poses(batch: int, steps: int, grid: Grid, seed: int = 0) -> torch.Tensor:
    """Straight pushes of ``steps`` segments inside ``grid``, ``[B, steps + 1, 3]``."""
    g = torch.Generator().manual_seed(seed)
    start = torch.tensor(grid.center) + (torch.rand(batch, 2, generator=g) - 0.5) * grid.size * 0.4
    yaw = (torch.rand(batch, generator=g) - 0.5) * 2 * math.pi
    direction = torch.stack([torch.cos(yaw), torch.sin(yaw)], -1)
    t = torch.linspace(0, grid.size * 0.2, steps + 1)
    xy = start[:, None] + t[None, :, None] * direction[:, None]
    return torch.cat([xy, yaw[:, None, None].expand(batch, steps + 1, 1)], -1)


def _fields(batch: int, grid: Grid, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(batch, *grid.shape, generator=g) < 0.3).float()


@pytest.mark.parametrize("head", ["gated", "absolute"])
def test_shapes_range_and_batching(head):
    torch.manual_seed(0)
    model = NFDModel(config=classic(head=head)).eval()
    grid = model.grid
    s = _fields(5, grid)
    poses = _poses(5, 3, grid)
    with torch.no_grad():
        out = model.rollout(s, poses)
        assert out.shape == (5, 3, *grid.shape)
        assert out.min() >= 0 and out.max() <= 1
        one = model.step(s[2:3], poses[2:3, 0], poses[2:3, 1])
        assert one.shape == (1, *grid.shape)
        torch.testing.assert_close(one[0], out[2, 0], atol=1e-6, rtol=1e-5)
        # extreme inputs stay in range: the head clamps differentiably (sigmoid / convex mix)
        big = model(s, s * 50, -s * 50)  # (the gated head keeps s in [0, 1] in range)
        assert big.min() >= 0 and big.max() <= 1


def test_fully_convolutional_any_size():
    torch.manual_seed(0)
    model = NFDModel(config=CLASSIC).eval()
    for h, w in [(16, 16), (30, 42), (64, 64)]:
        x = torch.rand(2, h, w)
        assert model(x, x, x).shape == (2, h, w)


def test_step_and_rollout_match_forward_on_the_reference_rendering():
    torch.manual_seed(1)
    model = NFDModel(config=CLASSIC).eval()
    grid = model.grid
    s, poses = _fields(3, grid), _poses(3, 2, grid)
    r = render_pusher_dense(poses, grid, model.pusher_length, model.pusher_thickness)
    with torch.no_grad():
        s1 = model(s, r[:, 0], r[:, 1])
        s2 = model(s1, r[:, 1], r[:, 2])
        torch.testing.assert_close(model.step(s, poses[:, 0], poses[:, 1]), s1)
        torch.testing.assert_close(model.rollout(s, poses), torch.stack([s1, s2], 1))


def test_drift_is_the_rollout_with_empty_pusher_fields():
    torch.manual_seed(2)
    model = NFDModel(config=CLASSIC).eval()
    s = _fields(2, model.grid)
    zero = torch.zeros_like(s)
    with torch.no_grad():
        d = model.drift(s, 3)
        s1 = model(s, zero, zero)
        s3 = model(model(s1, zero, zero), zero, zero)
    assert d.shape == (2, 3, *model.grid.shape)
    torch.testing.assert_close(d[:, 0], s1 - s)
    torch.testing.assert_close(d[:, 2], s3 - s)
    with pytest.raises(ValueError, match="steps"):
        model.drift(s, 0)


@pytest.mark.parametrize("shift", [(4, 0), (0, 8), (-4, 4)])
def test_translation_equivariance(shift):
    """Shift field and poses by whole pixels (multiples of the net's total stride 4)."""
    torch.manual_seed(2)
    model = NFDModel(config=CLASSIC).eval()
    big = Grid(size=0.8, n=128, center=(0.5, 0.0))  # same 6.25 mm pixels; room for the RF
    assert big.resolution == model.grid.resolution
    s = torch.zeros(1, 128, 128)
    s[:, 52:76, 50:80] = (
        torch.rand(1, 24, 30, generator=torch.Generator().manual_seed(0)) < 0.4
    ).float()
    p = torch.tensor([[[0.47, -0.01, 0.4], [0.49, 0.0, 0.4]]])
    di, dj = shift
    ps = p.clone()
    ps[..., 0] += di * big.resolution
    ps[..., 1] += dj * big.resolution
    r, rs = render_pusher_dense(p, big), render_pusher_dense(ps, big)
    with torch.no_grad():
        out = model(s, r[:, 0], r[:, 1])
        out_s = model(s.roll((di, dj), (-2, -1)), rs[:, 0], rs[:, 1])
    m = 36  # > receptive-field radius + shift: no zero padding seen by either
    torch.testing.assert_close(
        out_s[:, m:-m, m:-m], out.roll((di, dj), (-2, -1))[:, m:-m, m:-m], atol=1e-5, rtol=1e-4
    )
    # and the prediction is not trivially constant there
    assert out[:, m:-m, m:-m].std() > 1e-3


def test_gradients_reach_poses_through_rollout():
    torch.manual_seed(3)
    model = NFDModel(config=CLASSIC).eval()
    grid = model.grid
    s = torch.zeros(2, *grid.shape)
    s[:, 28:36, 28:36] = 1.0
    poses = torch.tensor([[0.46, 0.0, 0.0], [0.48, 0.0, 0.0], [0.50, 0.0, 0.0], [0.52, 0.0, 0.0]])
    poses = poses.expand(2, 4, 3).clone().requires_grad_()
    out = model.rollout(s, poses)
    (out[:, -1] * grid.pixel_centers()[0]).sum().backward()
    assert torch.isfinite(poses.grad).all()
    assert (poses.grad[:, :, :2].abs().sum(-1) > 0).all()  # every waypoint moves the result


def test_rollout_gradcheck_float64():
    torch.manual_seed(4)
    model = NFDModel(SMALL, classic((2, 3, 4))).double().eval()
    s = _fields(1, SMALL).double()
    poses = _poses(1, 2, SMALL).double().requires_grad_()
    s0 = s.clone().requires_grad_()
    assert torch.autograd.gradcheck(
        lambda p, x: model.rollout(x, p), (poses, s0), atol=1e-6, fast_mode=True
    )


def test_parameters_and_flops_per_prediction():
    model = NFDModel(config=CLASSIC)
    assert 1.2e4 < model.num_parameters() < 2.0e4  # the paper's net has 1.53e4
    # FlopCounterMode counts 2 FLOPs per multiply-add of every convolution
    n = model.grid.n
    macs = 0
    for name, conv in model.named_modules():
        if isinstance(conv, torch.nn.Conv2d):
            level = 2 if name.startswith("mid") else 1 if name.startswith(("enc1", "dec1")) else 0
            pixels = (n // 2**level) ** 2
            macs += conv.in_channels * conv.out_channels * conv.kernel_size[0] ** 2 * pixels
    assert model.flops_per_prediction() == 2 * macs


def test_save_load_round_trip(tmp_path):
    torch.manual_seed(5)
    model = NFDModel(config=classic((4, 8, 8), head="absolute"), pusher_length=0.06)
    model.training_info = {"val_mse": 1e-3}
    path = tmp_path / "m.pt"
    model.save(path)
    loaded = NFDModel.load(path)
    assert loaded.config == model.config and loaded.grid == model.grid
    assert loaded.pusher_length == 0.06 and loaded.training_info == {"val_mse": 1e-3}
    s, poses = _fields(2, model.grid), _poses(2, 2, model.grid)
    with torch.no_grad():
        torch.testing.assert_close(loaded.rollout(s, poses), model.eval().rollout(s, poses))
    assert not list(tmp_path.glob(".*tmp"))  # the atomic write left no temp file


def test_bad_checkpoints_raise_value_error(tmp_path):
    model = NFDModel(config=CLASSIC)
    path = tmp_path / "m.pt"
    model.save(path)
    with pytest.raises(ValueError, match="trained for"):
        NFDModel.load(path, grid=Grid(n=32))
    truncated = tmp_path / "t.pt"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ValueError, match="damaged"):
        NFDModel.load(truncated)
    with pytest.raises(ValueError, match="does not exist"):
        NFDModel.load(tmp_path / "missing.pt")
    other = tmp_path / "o.pt"
    torch.save({"format": "something else"}, other)
    with pytest.raises(ValueError, match="not an NFDModel"):
        NFDModel.load(other)
    ckpt = model.checkpoint_dict()
    ckpt["config"]["channels"] = [3, 3, 3]
    with pytest.raises(ValueError, match="do not fit"):
        NFDModel.from_checkpoint(ckpt)


def test_bad_inputs_raise_value_error():
    model = NFDModel(config=CLASSIC)
    s = torch.zeros(2, 64, 64)
    with pytest.raises(ValueError, match="grid shape"):
        model.rollout(torch.zeros(2, 32, 32), torch.zeros(2, 3, 3))
    with pytest.raises(ValueError, match=r"\[B, T\+1, 3\]"):
        model.rollout(s, torch.zeros(3, 3, 3))
    with pytest.raises(ValueError, match="at least 2"):
        model.rollout(s, torch.zeros(2, 1, 3))
    with pytest.raises(ValueError, match="head"):
        ModelConfig(head="residual-ish")


def test_pretrained_checkpoint_loads_for_the_default_grid():
    model = NFDModel.pretrained()
    assert model.grid == Grid()
    assert "val_mse" in model.training_info
    with pytest.raises(ValueError, match="trained for"):
        NFDModel.pretrained(grid=Grid(n=48))


@pytest.mark.parametrize("head", ["gated", "absolute"])
def test_heads_stay_in_range_for_large_logits(head):
    torch.manual_seed(6)
    model = NFDModel(config=classic(head=head)).eval()
    s = _fields(4, model.grid)
    r = model.render(_poses(4, 1, model.grid))
    logits = []
    hook = model.out.register_forward_hook(lambda mod, inp, out: logits.append(out))
    with torch.no_grad():
        model(s, r[:, 0], r[:, 1])
        hook.remove()
        # centre each output channel's logits on 0, then scale them to tens of units
        model.out.bias.sub_(logits[0].transpose(0, 1).flatten(1).median(1).values)
        model.out.weight.mul_(1e3)
        model.out.bias.mul_(1e3)
        out = model(s, r[:, 0], r[:, 1])
    assert out.min() >= 0 and out.max() <= 1
    if head == "absolute":  # the logits reach both ends of the range
        assert (out < 1e-3).any() and (out > 1 - 1e-3).any()
    else:  # the gate opens somewhere and the value saturates there
        assert ((out - s).abs() > 0.5).any()


@pytest.mark.parametrize("head", ["gated", "absolute"])
@pytest.mark.parametrize("h, w", [(30, 42), (33, 29), (62, 64)])
def test_odd_sides_equal_the_zero_padded_input_cropped(head, h, w):
    torch.manual_seed(7)
    model = NFDModel(config=classic(head=head)).eval()
    with torch.no_grad():
        model.out.bias.zero_()  # an open gate: the output depends on the net, not only on s
    g = torch.Generator().manual_seed(h * w)
    s, r0, r1 = (torch.rand(2, h, w, generator=g) for _ in range(3))
    ph, pw = (-h) % 4, (-w) % 4
    padded = [torch.nn.functional.pad(x, (0, pw, 0, ph)) for x in (s, r0, r1)]
    with torch.no_grad():
        out = model(s, r0, r1)
        ref = model(*padded)[:, :h, :w]
    assert out.shape == (2, h, w)
    torch.testing.assert_close(out, ref, atol=1e-6, rtol=0)
    # the pad is on the far sides: padding the near sides instead gives another answer
    with torch.no_grad():
        near = [torch.nn.functional.pad(x, (pw, 0, ph, 0)) for x in (s, r0, r1)]
        other = model(*near)[:, ph:, pw:]
    assert (other - out).abs().max() > 1e-4


def _flip_bytes_in_largest_record(src, dst) -> None:
    import zipfile

    data = bytearray(src.read_bytes())
    with zipfile.ZipFile(src) as z:
        info = max(z.infolist(), key=lambda i: i.file_size)
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    for k in range(8):
        data[start + info.file_size // 2 + k] ^= 0xFF
    dst.write_bytes(bytes(data))


def test_load_model_rejects_corrupt_and_foreign_checkpoints(tmp_path):
    from nfd_taichi.models import load_model

    torch.manual_seed(8)
    path = tmp_path / "m.pt"
    NFDModel(config=CLASSIC).save(path)
    assert isinstance(load_model(path), NFDModel)
    corrupt = tmp_path / "corrupt.pt"
    _flip_bytes_in_largest_record(path, corrupt)  # a weight's bytes, not the zip structure
    with pytest.raises(ValueError, match="damaged"):
        load_model(corrupt)
    with pytest.raises(ValueError, match="trained for"):
        load_model(path, grid=Grid(size=0.5))
    truncated = tmp_path / "t.pt"
    truncated.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(ValueError, match="damaged"):
        load_model(truncated)
    other = tmp_path / "o.pt"
    torch.save({"format": "dvf"}, other)
    with pytest.raises(ValueError, match="unknown format"):
        load_model(other)


def test_pretrained_model_beats_nothing_moves_on_held_out_pushes():
    """The shipped model rolled out on pushes of episodes it never trained on (a small set
    stored in tests/data, built by tests/data/make_heldout_small.py)."""
    from pathlib import Path

    import numpy as np

    from nfd_taichi.data.dataset import TransitionDataset
    from nfd_taichi.evaluation.prediction import identity_baseline, sequential_mse
    from nfd_taichi.models import load_model
    from nfd_taichi.training.data import load_transitions

    ds = TransitionDataset(str(Path(__file__).parent / "data" / "heldout_small.h5"))
    model = load_model()
    assert model.grid == ds.grid and model.pusher_length == ds.pusher["length"]
    assert not set(np.unique(ds.episode)) & set(model.training_info["train_episodes"])
    rows = np.arange(len(ds))
    assert len(ds.pushes(rows)) >= 10
    got = sequential_mse(model, ds, rows)
    still = identity_baseline(ds, rows, load_transitions(ds, rows))
    # measured: 3.3e-3 against 1.17e-2 for "nothing moves"
    assert got["seq_mse"] < 0.5 * still["seq_mse"]
    assert got["seq_mse"] < 5e-3


@pytest.mark.parametrize("channels", [(4, 8, 16, 32), (5, 7)])
def test_other_depths_pad_to_their_pooling_multiple_and_round_trip(tmp_path, channels):
    torch.manual_seed(3)
    model = NFDModel(config=classic(channels)).eval()
    with torch.no_grad():
        model.out.bias.zero_()
    multiple = 2 ** (len(channels) - 1)
    g = torch.Generator().manual_seed(11)
    s, r0, r1 = (torch.rand(2, 30, 42, generator=g) for _ in range(3))
    ph, pw = (-30) % multiple, (-42) % multiple
    with torch.no_grad():
        out = model(s, r0, r1)
        ref = model(*[torch.nn.functional.pad(x, (0, pw, 0, ph)) for x in (s, r0, r1)])
    torch.testing.assert_close(out, ref[:, :30, :42], atol=1e-6, rtol=0)
    assert 0 <= float(out.min()) and float(out.max()) <= 1
    model.save(tmp_path / "m.pt")
    back = NFDModel.load(tmp_path / "m.pt")
    assert back.config.channels == channels
    with torch.no_grad():
        torch.testing.assert_close(back(s, r0, r1), out, atol=0, rtol=0)
    with pytest.raises(ValueError, match="two or more"):
        ModelConfig((8,))


def test_every_shipped_checkpoint_loads_and_says_what_a_prediction_spans():
    from nfd_taichi.models import load_model
    from nfd_taichi.models.checkpoint import CHECKPOINT_DIR
    from nfd_taichi.planning import config_for_model
    from nfd_taichi.policies.learned import load_learned, policy_kind

    shipped = sorted(CHECKPOINT_DIR.glob("*.pt"))
    policies = [p for p in shipped if p.name.startswith(("transporter_", "diffusion_"))]
    for p in policies:  # a learned policy ships with the curve that chose its weights
        _, record = load_learned(policy_kind(p), p)
        val = [h["val_loss"] for h in record["history"]]
        # the kept epoch: the least score, but for improvements under the run's threshold
        assert record["best_val_loss"] == val[record["best_epoch"]] <= min(val) + 1e-6
    labels = {p.name: load_model(p).label for p in shipped if p not in policies}
    assert labels["nfd_8_16_gated.pt"].endswith("stride2")
    assert labels["nfd_8_16_single.pt"].endswith(" single")
    conserving = load_model(CHECKPOINT_DIR / "nfd_transport.pt")
    assert conserving.conserves_mass and labels["nfd_transport.pt"].endswith("stay-gate stride2")
    single = load_model(CHECKPOINT_DIR / "nfd_8_16_single.pt")
    cfg = config_for_model(single)
    assert (cfg.num_points, cfg.short_points, cfg.crop) == (2, 0, None)
    lo, hi = single.training_info["push_lengths"]
    assert (cfg.min_length, cfg.max_length) == (lo, hi) and 0 < lo < hi
