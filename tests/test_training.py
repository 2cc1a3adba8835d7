import json
import math
import os
from dataclasses import replace

import numpy as np
import pytest
import torch

from nfd_taichi import Grid
from nfd_taichi.fields.rasterize import render_pusher_dense
from nfd_taichi.models.nfd import ModelConfig, NFDModel
from nfd_taichi.training.augment import augment_batch, d4_fields, d4_poses
from nfd_taichi.training.data import load_transitions, subset_by_episode
from nfd_taichi.training.loop import TrainConfig, single_step_mse, train_dynamics, train_model


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    """A real pybullet dataset on a 32² grid: 8 cubes, short pushes (~85 transitions, ~5 s)."""
    from nfd_taichi.data.generate import PushConfig, generate_dataset
    from nfd_taichi.sim.env import EnvConfig

    path = str(tmp_path_factory.mktemp("data") / "tiny.h5")
    generate_dataset(
        path,
        transitions=80,
        seed=3,
        env_cfg=EnvConfig(grid=Grid(size=0.2, n=32), num_objects=8, settle_time=0.3),
        push_cfg=PushConfig(
            pushes_per_episode=3, pile_center_margin=0.06, length_range=(0.04, 0.1)
        ),
        progress=False,
    )
    return path


def _random_poses(n: int, grid: Grid, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xy = (
        torch.tensor(grid.center) + (torch.rand(n, 2, generator=g, dtype=torch.float64) - 0.5) * 0.3
    )
    yaw = (torch.rand(n, 1, generator=g, dtype=torch.float64) - 0.5) * 2 * math.pi
    return torch.cat([xy, yaw], -1)


@pytest.mark.parametrize("k", range(8))
def test_d4_pose_transform_matches_rerendering(k):
    grid = Grid()
    poses = _random_poses(6, grid, k)
    transformed_image = d4_fields(render_pusher_dense(poses, grid), k)
    rerendered = render_pusher_dense(d4_poses(poses, k, grid), grid)
    torch.testing.assert_close(rerendered, transformed_image, atol=1e-9, rtol=0)
    assert d4_poses(poses, k, grid)[:, 2].abs().max() <= math.pi


def test_d4_is_the_group_of_the_square():
    f = torch.arange(16.0).reshape(4, 4)
    images = {tuple(d4_fields(f, k).flatten().tolist()) for k in range(8)}
    assert len(images) == 8  # eight distinct symmetries
    rot = torch.rot90(f, 1, (-2, -1))
    assert any(torch.equal(d4_fields(f, k), rot) for k in range(8))
    with pytest.raises(ValueError, match="0..7"):
        d4_fields(f, 8)
    with pytest.raises(ValueError, match="square"):
        d4_fields(torch.zeros(4, 5), 1)


def test_augment_batch_moves_fields_and_poses_together():
    grid = Grid()
    poses = _random_poses(16, grid, 0).float()
    poses1 = poses + torch.tensor([0.01, 0.0, 0.0])
    s = render_pusher_dense(poses, grid)  # fields that encode their pose: checkable
    s1 = render_pusher_dense(poses1, grid)
    a, a1, p, p1 = augment_batch(s, s1, poses, poses1, grid, torch.Generator().manual_seed(1))
    torch.testing.assert_close(render_pusher_dense(p, grid), a, atol=1e-5, rtol=0)
    torch.testing.assert_close(render_pusher_dense(p1, grid), a1, atol=1e-5, rtol=0)
    assert not torch.allclose(a, s)  # something was transformed


class _PusherPhysics(torch.nn.Module):
    """A D4-equivariant step (the pusher render is): what makes a consistent window checkable."""

    def __init__(self, grid):
        super().__init__()
        self.grid = grid

    def step(self, s, x, x1):
        return (
            0.5 * s + render_pusher_dense(x1, self.grid) - 0.25 * render_pusher_dense(x, self.grid)
        )


def test_unrolled_windows_turn_as_one_push_under_each_symmetry():
    from nfd_taichi.training.augment import d4_fields_each
    from nfd_taichi.training.data import Transitions
    from nfd_taichi.training.loop import unrolled_loss

    grid = Grid()
    physics = _PusherPhysics(grid)
    poses = _random_poses(7, grid, 3).float()  # one push of 6 steps: rows 0..5
    s = [render_pusher_dense(poses[:1], grid)[0] * 0.3]
    for t in range(6):
        s.append(physics.step(s[-1][None], poses[t : t + 1], poses[t + 1 : t + 2])[0])
    s = torch.stack(s)
    ids = (np.zeros(6, int), np.zeros(6, int), np.arange(6))
    data = Transitions(s[:-1], s[1:], poses[:-1], poses[1:], *ids)
    starts = torch.tensor([0, 1, 2, 0, 1, 2, 0, 1])
    assert float(unrolled_loss(physics, data, starts, 4)) < 1e-10  # the data is its own physics
    assert float(unrolled_loss(physics, data, starts, 4, (torch.arange(8), grid))) < 1e-10
    # fields turned but poses not: no longer a push this physics makes
    ks = torch.full((6,), 5)
    half = Transitions(d4_fields_each(s[:-1], ks), d4_fields_each(s[1:], ks), poses[:-1],
                       poses[1:], *ids)  # fmt: skip
    assert float(unrolled_loss(physics, half, starts, 4)) > 1e-2 * float((s**2).mean())


def test_train_config_rejects_bad_values():
    with pytest.raises(ValueError, match="lr"):
        TrainConfig(lr=0)
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig(batch_size=0)
    with pytest.raises(ValueError, match="val_fraction"):
        TrainConfig(val_fraction=1.0)


def test_subsets_are_whole_nested_episodes(tiny_data):
    from nfd_taichi.data.dataset import TransitionDataset

    ds = TransitionDataset(tiny_data)
    train_idx, _ = ds.split_by_episode(0.25, 0)
    small = subset_by_episode(ds, train_idx, 20, seed=0)
    large = subset_by_episode(ds, train_idx, 45, seed=0)
    assert len(small) == 20 and len(large) == 45
    assert set(small) <= set(large)
    # episodes come whole, except one that contributes a prefix of its rows
    partial = 0
    for ep in np.unique(ds.episode[small]):
        rows = np.intersect1d(np.flatnonzero(ds.episode == ep), train_idx)
        taken = np.intersect1d(rows, small)
        assert np.array_equal(taken, rows[: len(taken)])
        partial += len(taken) < len(rows)
    assert partial <= 1


def test_tiny_training_on_real_data_lowers_the_loss_and_is_deterministic(tiny_data, tmp_path):
    from nfd_taichi.data.dataset import TransitionDataset

    cfg = TrainConfig(epochs=8, batch_size=4, lr=3e-3, seed=0, val_fraction=0.25)
    ds = TransitionDataset(tiny_data)
    train = load_transitions(ds, ds.split_by_episode(0.25, 0)[0])
    identity = float(((train.s_t - train.s_t1) ** 2).mean())  # "nothing moves"
    torch.manual_seed(0)  # the initial weights train_dynamics will draw
    initial = single_step_mse(NFDModel(ds.grid), train)
    assert initial == pytest.approx(identity, rel=0.05)  # the gated head starts near identity
    model, result = train_dynamics(tiny_data, cfg, out_dir=tmp_path / "a", progress=False)
    hist = result["history"]
    assert len(hist) == 8
    assert hist[-1]["train_loss"] < 0.7 * hist[0]["train_loss"]
    assert single_step_mse(model, train) < 0.7 * identity  # it learned how the cubes move
    best = NFDModel.load(tmp_path / "a" / "best.pt")
    assert best.training_info["val_mse"] == pytest.approx(result["best_val_mse"])
    assert best.training_info["config"]["lr"] == 3e-3 and best.grid == ds.grid
    assert set(best.training_info["train_episodes"]) == set(np.unique(train.episode).tolist())
    assert (
        best.training_info["data_pusher"]["waypoint_spacing"]
        == ds.meta["pusher"]["waypoint_spacing"]
    )
    # same seed → the same weights
    model2, _ = train_dynamics(tiny_data, cfg, progress=False)
    for a, b in zip(model.state_dict().values(), model2.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, atol=0, rtol=0)


def test_resume_after_interruption_repeats_the_uninterrupted_run(tiny_data, tmp_path):
    from nfd_taichi.data.dataset import TransitionDataset

    ds = TransitionDataset(tiny_data)
    tr, va = ds.split_by_episode(0.25, 0)
    train, val = load_transitions(ds, tr), load_transitions(ds, va)
    cfg = TrainConfig(epochs=3, batch_size=16, lr=3e-3, seed=1, augment=True)

    def fresh():
        torch.manual_seed(1)
        return NFDModel(ds.grid, ModelConfig(channels=(4, 8, 8)))

    full = fresh()
    train_model(full, train, val, cfg, tmp_path / "full", progress=False)

    class Stop(Exception):
        pass

    def stop_after_one(record):
        if record["epoch"] == 1:
            raise Stop

    part = fresh()
    with pytest.raises(Stop):
        train_model(
            part, train, val, cfg, tmp_path / "part", progress=False, on_epoch=stop_after_one
        )
    resumed = fresh()
    out = train_model(resumed, train, val, cfg, tmp_path / "part", resume=True, progress=False)
    assert [h["epoch"] for h in out["history"]] == [1, 2, 3]
    for a, b in zip(full.state_dict().values(), resumed.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, atol=0, rtol=0)
    assert single_step_mse(resumed, val) == pytest.approx(single_step_mse(full, val))
    with pytest.raises(ValueError, match="differs"):
        train_model(
            fresh(), train, val, TrainConfig(epochs=3, lr=1e-2), tmp_path / "part", resume=True
        )


class Crash(Exception):
    pass


def test_crash_during_a_checkpoint_write_resumes_from_the_last_whole_one(
    tiny_data, tmp_path, monkeypatch
):
    from nfd_taichi.data.dataset import TransitionDataset
    from nfd_taichi.models.checkpoint import read_checkpoint

    ds = TransitionDataset(tiny_data)
    tr, va = ds.split_by_episode(0.25, 0)
    train, val = load_transitions(ds, tr), load_transitions(ds, va)
    cfg = TrainConfig(epochs=3, batch_size=16, lr=3e-3, seed=2)

    def fresh():
        torch.manual_seed(2)
        return NFDModel(ds.grid, ModelConfig(channels=(4, 8, 8)))

    full = fresh()
    train_model(full, train, val, cfg, tmp_path / "full", progress=False)
    real_save = torch.save

    def dies_writing_epoch_2(obj, f, *args, **kwargs):
        real_save(obj, f, *args, **kwargs)
        if isinstance(obj, dict) and obj.get("epoch") == 2 and "optimizer" in obj:
            with open(f, "r+b") as fh:  # the process dies with half of last.pt on disk
                fh.truncate(fh.seek(0, 2) // 2)
            raise Crash

    out = tmp_path / "crashed"
    with monkeypatch.context() as m:
        m.setattr(torch, "save", dies_writing_epoch_2)
        with pytest.raises(Crash):
            train_model(fresh(), train, val, cfg, out, progress=False)
    assert read_checkpoint(out / "last.pt")["epoch"] == 1  # the last whole checkpoint
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == []
    resumed = fresh()
    result = train_model(resumed, train, val, cfg, out, resume=True, progress=False)
    assert [h["epoch"] for h in result["history"]] == [1, 2, 3]
    for a, b in zip(full.state_dict().values(), resumed.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, atol=0, rtol=0)


def test_resume_rejects_a_checkpoint_of_another_grid_or_pusher(tiny_data, tmp_path):
    from nfd_taichi.data.dataset import TransitionDataset

    ds = TransitionDataset(tiny_data)
    train = load_transitions(ds, np.arange(16))
    cfg = TrainConfig(epochs=1, batch_size=16, seed=0)
    small = ModelConfig(channels=(2, 2, 2))
    train_model(NFDModel(ds.grid, small), train, None, cfg, tmp_path, progress=False)
    cfg2 = TrainConfig(epochs=2, batch_size=16, seed=0)
    other_grid = Grid(size=0.4, n=ds.grid.n)  # as many pixels: the weights would load
    with pytest.raises(ValueError, match="another grid"):
        train_model(NFDModel(other_grid, small), train, None, cfg2, tmp_path, resume=True)
    longer = NFDModel(ds.grid, small, pusher_length=0.07)
    with pytest.raises(ValueError, match="another pusher"):
        train_model(longer, train, None, cfg2, tmp_path, resume=True)
    out = train_model(NFDModel(ds.grid, small), train, None, cfg2, tmp_path, resume=True)
    assert [h["epoch"] for h in out["history"]] == [1, 2]


def test_resume_rejects_a_checkpoint_trained_on_other_transitions(tiny_data, tmp_path):
    """A run resumed on regenerated data (the same seed on another CPU's physics gives other
    bytes) or on other rows fails loudly instead of mixing two datasets in one run."""
    from dataclasses import replace

    from nfd_taichi.data.dataset import TransitionDataset
    from nfd_taichi.training.data import digest

    ds = TransitionDataset(tiny_data)
    train, val = load_transitions(ds, np.arange(32)), load_transitions(ds, np.arange(32, 48))
    assert digest(train) == digest(load_transitions(ds, np.arange(32)))
    cfg = TrainConfig(epochs=1, batch_size=16, seed=0)
    small = ModelConfig(channels=(2, 2, 2))
    first = NFDModel(ds.grid, small)
    train_model(first, train, val, cfg, tmp_path, progress=False)
    assert first.training_info["data_digest"] == {"train": digest(train), "val": digest(val)}
    cfg2 = TrainConfig(epochs=2, batch_size=16, seed=0)
    nudged = replace(train, x_t=train.x_t + 1e-4)  # one pose component a row off by 0.1 mm
    for other_train, other_val in ((nudged, val), (train, load_transitions(ds, np.arange(32, 47)))):
        with pytest.raises(ValueError, match="other transitions"):
            train_model(NFDModel(ds.grid, small), other_train, other_val, cfg2, tmp_path,
                        resume=True, progress=False)  # fmt: skip
    out = train_model(NFDModel(ds.grid, small), train, val, cfg2, tmp_path, resume=True,
                      progress=False)  # fmt: skip
    assert [h["epoch"] for h in out["history"]] == [1, 2]


def test_evaluating_a_checkpoint_on_data_of_another_grid_or_pusher_raises(tiny_data):
    from nfd_taichi.data.dataset import TransitionDataset
    from nfd_taichi.evaluation.prediction import evaluate_checkpoint

    ds = TransitionDataset(tiny_data)
    small = ModelConfig(channels=(2, 2, 2))
    with pytest.raises(ValueError, match="0.07 x 0.01 m pusher"):
        evaluate_checkpoint(NFDModel(ds.grid, small, pusher_length=0.07), ds)
    with pytest.raises(ValueError, match="the model is for"):
        evaluate_checkpoint(NFDModel(Grid(size=0.4, n=32), small), ds)
    res = evaluate_checkpoint(NFDModel(ds.grid, small).eval(), ds, val_fraction=0.25)
    assert res["seq_mse"] > 0 and res["held_out"]["pushes"] > 0
    # the push-end mass over the start's: a transport model keeps it, the simulator nearly
    conserving = NFDModel(ds.grid, ModelConfig(channels=(2, 2, 2), head="transport"))
    with torch.no_grad():
        torch.nn.init.normal_(conserving.out.weight, std=1.0)
    kept = evaluate_checkpoint(conserving.eval(), ds, val_fraction=0.25)["mass_ratio"]
    assert abs(kept["min"] - 1) < 1e-5 and abs(kept["max"] - 1) < 1e-5
    assert 0.9 < res["identity"]["true_mass_ratio"]["mean"] < 1.1


def test_dvf_baselines_shapes_and_bad_input():
    from nfd_taichi.models.dvf import DVFModel

    grid = Grid()
    torch.manual_seed(0)
    s = (torch.rand(3, 64, 64) < 0.2).float()
    poses = torch.stack([_random_poses(3, grid, 1), _random_poses(3, grid, 2)], 1).float()
    for action in ("vector", "field"):
        m = DVFModel(grid, action).eval()
        with torch.no_grad():
            out = m.rollout(s, poses)
            assert out.shape == (3, 1, 64, 64)
            torch.testing.assert_close(out[:, 0], m.step(s, poses[:, 0], poses[:, 1]))
    with pytest.raises(ValueError, match="action"):
        DVFModel(grid, "image")
    with pytest.raises(ValueError, match="multiple of 8"):
        DVFModel(Grid(n=36))


def test_dvf_push_vector_is_the_step_scaled_to_the_workspace():
    from nfd_taichi.models.dvf import DVFModel

    grid = Grid()
    start = torch.tensor([[grid.x_min, grid.y_max, 0.3], [0.5, 0.0, 1.0]])
    end = torch.tensor([[grid.x_max, grid.y_min, -2.0], [0.55, 0.05, 1.0]])
    vec = DVFModel(grid, "vector").push_vector(start, end)
    torch.testing.assert_close(vec, torch.tensor([[-1.0, 1.0, 1.0, -1.0], [0.0, 0.0, 0.25, 0.25]]))


@pytest.mark.parametrize("action", ["vector", "field"])
def test_dvf_learns_a_tiny_batch_and_uses_its_action(tiny_data, action):
    from nfd_taichi.data.dataset import TransitionDataset
    from nfd_taichi.models.dvf import DVFModel

    ds = TransitionDataset(tiny_data)
    batch = load_transitions(ds, np.arange(8))
    torch.manual_seed(0)
    model = DVFModel(ds.grid, action)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(100):
        loss = ((model.step(batch.s_t, batch.x_t, batch.x_t1) - batch.s_t1) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.6 * losses[0]  # measured: 0.0128 -> 0.0060 for both
    model.eval()
    with torch.no_grad():
        out = model.step(batch.s_t, batch.x_t, batch.x_t1)
        other_action = model.step(batch.s_t, batch.x_t.roll(1, 0), batch.x_t1.roll(1, 0))
        other_field = model.step(batch.s_t.roll(1, 0), batch.x_t, batch.x_t1)
    assert 0 <= out.min() and out.max() <= 1
    # the action moves the prediction by a good fraction of what another field does
    action_effect = float((out - other_action).abs().mean())
    assert action_effect > 0.1 * float((out - other_field).abs().mean())


@pytest.mark.parametrize("action", ["vector", "field"])
def test_dvf_output_stays_in_range_for_large_logits(action):
    from nfd_taichi.models.dvf import DVFModel

    grid = Grid(size=0.2, n=32)
    torch.manual_seed(1)
    model = DVFModel(grid, action).eval()
    s = (torch.rand(4, 32, 32) < 0.3).float()
    p0 = torch.tensor(grid.center).expand(4, 2) + 0.05 * (torch.rand(4, 2) - 0.5)
    p0 = torch.cat([p0, torch.zeros(4, 1)], -1)
    p1 = p0 + torch.tensor([0.01, 0.0, 0.0])
    last = model.decoder[-1]
    logits = []
    hook = last.register_forward_hook(lambda mod, inp, out: logits.append(out))
    with torch.no_grad():
        model.step(s, p0, p1)
        hook.remove()
        last.bias.sub_(logits[0].median())  # logits centred on 0, then scaled to tens of units
        last.weight.mul_(1e4)
        last.bias.mul_(1e4)
        out = model.step(s, p0, p1)
    assert out.min() >= 0 and out.max() <= 1
    assert (out < 1e-3).any() and (out > 1 - 1e-3).any()


def test_sequential_mse_matches_a_plain_loop(tiny_data):
    from nfd_taichi.data.dataset import TransitionDataset
    from nfd_taichi.evaluation.prediction import identity_baseline, sequential_mse

    ds = TransitionDataset(tiny_data)
    _, va = ds.split_by_episode(0.25, 0)
    torch.manual_seed(0)
    model = NFDModel(ds.grid, ModelConfig(channels=(4, 8, 8))).eval()
    got = sequential_mse(model, ds, va, max_batch=2)
    total, corrected, drift_l1, count = 0.0, 0.0, 0.0, 0
    empty = torch.zeros(1, *ds.grid.shape)
    with torch.no_grad():
        for push in ds.pushes(va):
            s0 = torch.from_numpy(ds.s_t[push[:1]])
            s, null = s0, s0
            for row in push:  # feed each prediction back by hand
                s = model.step(s, torch.from_numpy(ds.x_t[[row]]), torch.from_numpy(ds.x_t1[[row]]))
                null = model(null, empty, empty)  # the same rollout with no pusher
                target = torch.from_numpy(ds.s_t1[row])
                total += float(((s[0] - target) ** 2).sum())
                corrected += float(((s[0] - (null[0] - s0[0]) - target) ** 2).sum())
                count += s[0].numel()
            drift_l1 += float((null - s0).abs().sum())
    assert got["seq_mse"] == pytest.approx(total / count, rel=1e-5)
    assert got["seq_mse_drift_corrected"] == pytest.approx(corrected / count, rel=1e-5)
    assert got["drift_l1"] == pytest.approx(drift_l1 / got["pushes"], rel=1e-5)
    assert got["pushes"] == len(ds.pushes(va)) and got["fields"] == len(va)
    ident = identity_baseline(ds, va, load_transitions(ds, va))
    assert ident["seq_mse"] > 0 and ident["single_mse"] > 0


def test_particle_models_are_scored_on_the_fields_the_planner_scores(tiny_data, tmp_path):
    """OC and the particle GNN in the prediction table: each push predicted from its recorded
    objects exactly as a planner predicts from an observation (``observe`` then
    ``rollout``), every held-out row scored, and the recorded objects rendered as the floor."""
    from nfd_taichi.data.dataset import TransitionDataset
    from nfd_taichi.evaluation.prediction import evaluate_checkpoint, prediction_model
    from nfd_taichi.models import DPIConfig
    from nfd_taichi.sim.bodies import footprint_radius

    ds = TransitionDataset(tiny_data)
    kind, size = ds.meta["objects"]["kind"], ds.meta["objects"]["size"]
    radius = footprint_radius(kind, size)
    cfg = TrainConfig(epochs=1, batch_size=16, seed=0, stride=2)
    train_dynamics(tiny_data, cfg, DPIConfig(hidden=8, steps=1), tmp_path, progress=False,
                   model_name="dpi")  # fmt: skip
    for spec in ("oc", str(tmp_path / "best.pt")):
        model = prediction_model(spec, ds)
        res = evaluate_checkpoint(model, ds, all_rows=True)
        k = 1 if spec == "oc" else 2
        assert res["stride"] == k and res["held_out"]["transitions"] == len(ds)
        total, count, floor = 0.0, 0, 0.0
        with torch.no_grad():
            for push in ds.pushes():
                push = push[: len(push) // k * k]
                if len(push) == 0:
                    continue
                model.observe(ds.s_t[push[0]], ds.objects_t[push[0]], radius, kind)
                poses = np.concatenate([ds.x_t[push[:1]], ds.x_t1[push[k - 1 :: k]]])
                pred = model.rollout(torch.from_numpy(ds.s_t[push[:1]]),
                                     torch.from_numpy(poses)[None])[0]  # fmt: skip
                target = torch.from_numpy(ds.s_t1[push[k - 1 :: k]])
                total += float(((pred - target) ** 2).sum())
                count += target.numel()
                obj = torch.from_numpy(ds.objects_t1[push[k - 1 :: k]].astype(np.float64))
                floor += float(((model.render_objects(obj[..., :2], obj[..., 2]).float()
                                 - target) ** 2).sum())  # fmt: skip
        assert res["seq_mse"] == pytest.approx(total / count, rel=1e-4)
        assert res["seq_mse_render_floor"] == pytest.approx(floor / count, rel=1e-4)
        single, n = 0.0, 0  # one prediction from every row that has k steps of its push ahead
        with torch.no_grad():
            for push in ds.pushes():
                for a in range(len(push) - k + 1):
                    i, j = push[a], push[a + k - 1]
                    model.observe(ds.s_t[i], ds.objects_t[i], radius, kind)
                    pred = model.step(torch.from_numpy(ds.s_t[[i]]), torch.from_numpy(ds.x_t[[i]]),
                                      torch.from_numpy(ds.x_t1[[j]]))  # fmt: skip
                    single += float(((pred[0] - torch.from_numpy(ds.s_t1[j])) ** 2).sum())
                    n += pred[0].numel()
        assert res["single_mse"] == pytest.approx(single / n, rel=1e-4)
        # the camera-equivalent footprints reproduce the recorded fields far closer than
        # any prediction of them
        assert res["seq_mse_render_floor"] < 0.05 * res["identity"]["seq_mse"]
        assert np.isfinite([res["single_mse"], res["end_mse"]]).all()
    assert res["params"] > 0 and res["flops_per_prediction"] > 0


def test_unroll_starts_stay_inside_one_push_and_the_loss_feeds_predictions_back(tiny_data):
    from nfd_taichi.data.dataset import TransitionDataset
    from nfd_taichi.training.loop import unroll_starts, unrolled_loss

    ds = TransitionDataset(tiny_data)
    data = load_transitions(ds, np.arange(len(ds)))
    starts = unroll_starts(data, 3)
    assert 0 < len(starts) < len(data)
    for i in starts.tolist():
        assert len({(data.episode[i + j], data.push[i + j]) for j in range(3)}) == 1
        assert [data.step[i + j] - data.step[i] for j in range(3)] == [0, 1, 2]
        # the pose chain continues: each step starts where the last one ended
        torch.testing.assert_close(data.x_t[i + 1], data.x_t1[i])
    # a start whose third row is another push's first is left out
    ends = [i for i in range(len(data) - 2) if data.push[i + 2] != data.push[i]]
    assert ends and not set(ends) & set(starts.tolist())
    assert torch.equal(unroll_starts(data, 1), torch.arange(len(data)))
    torch.manual_seed(0)
    model = NFDModel(ds.grid, ModelConfig((4, 8), stem=2, skip="add")).eval()
    pick = starts[:5]
    with torch.no_grad():
        got = float(unrolled_loss(model, data, pick, 3))
        s, want = data.s_t[pick], 0.0
        for j in range(3):
            s = model.step(s, data.x_t[pick + j], data.x_t1[pick + j])
            want += float(((s - data.s_t1[pick + j]) ** 2).mean()) / 3
    assert got == pytest.approx(want, rel=1e-6)


def test_unrolled_fine_tuning_from_init_lowers_the_unrolled_error(tiny_data, tmp_path):
    base = TrainConfig(epochs=4, batch_size=4, lr=3e-3, seed=0, val_fraction=0.25)
    config = ModelConfig((4, 8), stem=2, skip="add")
    _, first = train_dynamics(tiny_data, base, config, tmp_path / "a", progress=False)
    tuned_cfg = TrainConfig(epochs=3, batch_size=4, lr=1e-3, seed=0, val_fraction=0.25,
                            unroll=3, init=str(tmp_path / "a" / "best.pt"),
                            lr_schedule="cosine")  # fmt: skip
    model, tuned = train_dynamics(tiny_data, tuned_cfg, config, tmp_path / "b", progress=False)
    hist = tuned["history"]
    assert all("val_unrolled_mse" in h for h in hist)
    best = NFDModel.load(tmp_path / "b" / "best.pt")
    assert best.training_info["val_unrolled_mse"] == pytest.approx(tuned["best_val_mse"])
    assert best.training_info["config"]["unroll"] == 3
    # the start is the first run's best model: its unrolled error is where tuning begins
    from nfd_taichi.data.dataset import TransitionDataset
    from nfd_taichi.training.loop import unrolled_mse

    ds = TransitionDataset(tiny_data)
    val = load_transitions(ds, ds.split_by_episode(0.25, 0)[1])
    before = unrolled_mse(NFDModel.load(tmp_path / "a" / "best.pt"), val, 3)
    assert tuned["best_val_mse"] <= before + 1e-9
    with pytest.raises(ValueError, match="another architecture"):
        train_dynamics(
            tiny_data, replace(tuned_cfg, epochs=1), ModelConfig((4, 8), stem=1), progress=False
        )


def test_strided_transitions_span_k_steps_of_one_push_in_consecutive_chains(tiny_data):
    from nfd_taichi.data.dataset import TransitionDataset
    from nfd_taichi.training.data import strided
    from nfd_taichi.training.loop import unroll_starts

    ds = TransitionDataset(tiny_data)
    data = load_transitions(ds, np.arange(len(ds)))
    assert strided(data, 1) is data
    two = strided(data, 2)
    row = {
        (e, p, s): i
        for i, (e, p, s) in enumerate(zip(data.episode, data.push, data.step, strict=True))
    }
    # one pair for every step with a next step in its push
    assert len(two) == sum((e, p, s + 1) in row for e, p, s in row)
    for i in range(len(two)):
        push, t = two.push[i] // 2, 2 * two.step[i] + two.push[i] % 2
        a, b = row[(two.episode[i], push, t)], row[(two.episode[i], push, t + 1)]
        assert torch.equal(two.s_t[i], data.s_t[a]) and torch.equal(two.x_t[i], data.x_t[a])
        assert torch.equal(two.s_t1[i], data.s_t1[b]) and torch.equal(two.x_t1[i], data.x_t1[b])
    starts = unroll_starts(two, 2)
    assert len(starts) > 0
    for i in starts.tolist():  # chains continue: each pair starts where the last one ended
        torch.testing.assert_close(two.x_t[i + 1], two.x_t1[i])
        torch.testing.assert_close(two.s_t[i + 1], two.s_t1[i])
    with pytest.raises(ValueError, match="stride"):
        strided(data, 0)
    with pytest.raises(ValueError, match="consecutive steps"):
        strided(data, 100)


def test_a_stride_two_model_plans_with_half_the_waypoints_and_is_scored_on_every_second_field(
    tiny_data, tmp_path
):
    from nfd_taichi.data.dataset import TransitionDataset
    from nfd_taichi.evaluation.prediction import model_stride, sequential_mse
    from nfd_taichi.planning import PlannerConfig, config_for_model

    cfg = TrainConfig(epochs=1, batch_size=8, lr=1e-3, seed=0, val_fraction=0.25, stride=2)
    model, _ = train_dynamics(tiny_data, cfg, ModelConfig((4, 8), stem=2, skip="add"), tmp_path,
                         progress=False)  # fmt: skip
    ds = TransitionDataset(tiny_data)
    model = NFDModel.load(tmp_path / "best.pt")
    assert model_stride(model) == 2 and model.label == "NFD 4/8 stem2 add stride2"
    assert model.training_info["waypoint_spacing"] == pytest.approx(
        2 * ds.pusher["waypoint_spacing"]
    )
    planner = config_for_model(model)
    spacing = 2 * ds.pusher["waypoint_spacing"]
    assert planner.num_points - 1 == math.ceil((PlannerConfig.num_points - 1) / 2)
    assert planner.short_points - 1 == math.ceil((PlannerConfig.short_points - 1) / 2)
    assert planner.max_length == pytest.approx((planner.num_points - 1) * spacing)
    assert config_for_model(model, num_points=5).num_points == 5
    _, va = ds.split_by_episode(0.25, 0)
    got = sequential_mse(model, ds, va, every=2)
    total, count = 0.0, 0
    with torch.no_grad():
        for push in ds.pushes(va):
            push = push[: len(push) // 2 * 2]
            if len(push) == 0:
                continue
            s = torch.from_numpy(ds.s_t[push[:1]])
            for a, b in zip(push[0::2], push[1::2], strict=True):  # one prediction, two steps
                s = model.step(s, torch.from_numpy(ds.x_t[[a]]), torch.from_numpy(ds.x_t1[[b]]))
                total += float(((s[0] - torch.from_numpy(ds.s_t1[b])) ** 2).sum())
                count += s[0].numel()
    assert got["seq_mse"] == pytest.approx(total / count, rel=1e-5)
    with pytest.raises(ValueError, match="multiple of the model's stride 2"):
        sequential_mse(model, ds, va, every=1)


@pytest.mark.parametrize("span", ["whole", "stride2"])
def test_push_end_mse_rolls_each_push_to_its_last_recorded_field(tiny_data, tmp_path, span):
    from nfd_taichi.data.dataset import TransitionDataset
    from nfd_taichi.evaluation.prediction import evaluate_checkpoint, push_end_mse
    from nfd_taichi.evaluation.render import checkpoint_table

    extra = {"whole_push": True} if span == "whole" else {"stride": 2}
    cfg = TrainConfig(epochs=1, batch_size=8, lr=1e-3, seed=0, val_fraction=0.25, **extra)
    train_dynamics(tiny_data, cfg, ModelConfig((4, 8)), tmp_path, progress=False)
    model = NFDModel.load(tmp_path / "best.pt")
    ds = TransitionDataset(tiny_data)
    _, va = ds.split_by_episode(0.25, 0)
    pushes = ds.pushes(va)
    assert span == "whole" or any(len(p) % 2 for p in pushes)  # a push ends on a short step
    got = push_end_mse(model, ds, va, max_batch=2)
    errs = []
    with torch.no_grad():
        for push in pushes:
            ends = [push[-1]] if span == "whole" else [*push[1::2], *push[len(push) // 2 * 2 :]]
            poses = [ds.x_t[push[0]], *(ds.x_t1[r] for r in ends)]
            s = torch.from_numpy(ds.s_t[push[:1]])
            for a, b in zip(poses[:-1], poses[1:], strict=True):  # fed back by hand
                s = model.step(s, torch.from_numpy(a[None]), torch.from_numpy(b[None]))
            errs.append(float(((s[0] - torch.from_numpy(ds.s_t1[push[-1]])) ** 2).mean()))
    assert got["pushes"] == len(pushes)
    assert got["end_mse"] == pytest.approx(np.mean(errs), rel=1e-5)
    assert got["end_mse_se"] == pytest.approx(np.std(errs, ddof=1) / np.sqrt(len(errs)), rel=1e-4)
    res = evaluate_checkpoint(model, ds, 0.25, 0, crops=[(32, 4)])
    row = checkpoint_table({"ckpt": res}, [(32, 4)]).splitlines()[2]
    if span == "whole":  # one prediction a push: no steps in between to score
        assert "seq_mse" not in res and "crop32m4" not in res and res["stride"] == "push"
        assert res["single_mse"] == pytest.approx(res["end_mse"], rel=1e-5)
        assert row.split(" | ").count("–") == 2  # seq MSE and its crop
    else:
        assert res["seq_mse"] > 0 and res["stride"] == 2
    assert res["identity"]["end_mse"] > 0


def test_dvf_trains_saves_and_loads_like_nfd(tiny_data, tmp_path):
    from nfd_taichi.models import load_model
    from nfd_taichi.models.dvf import DVFModel

    cfg = TrainConfig(epochs=2, batch_size=16, seed=0)
    model, result = train_dynamics(tiny_data, cfg, {"width": 4, "latent": 16}, tmp_path,
                                   progress=False, model_name="dvf_improved")  # fmt: skip
    assert isinstance(model, DVFModel) and model.action == "field" and model.width == 4
    assert len(result["history"]) == 2
    loaded = load_model(tmp_path / "best.pt")
    assert isinstance(loaded, DVFModel) and loaded.label == "DVF-improved 4/16"
    assert loaded.training_info["train_episodes"] == model.training_info["train_episodes"]
    s = torch.rand(2, *model.grid.shape)
    poses = torch.tensor([[[0.05, 0.0, 0.0], [0.07, 0.0, 0.0]]] * 2)
    best = DVFModel.load(tmp_path / "best.pt")  # the weights of the best validation epoch
    assert torch.allclose(loaded.rollout(s, poses), best.rollout(s, poses))
    # the field action rendered by the caller gives the same rollout
    assert torch.allclose(loaded.rollout(s, poses, pusher=loaded.render(poses)),
                          loaded.rollout(s, poses))  # fmt: skip
    with pytest.raises(ValueError, match="another architecture"):
        train_dynamics(tiny_data, replace(cfg, init=str(tmp_path / "best.pt")),
                       {"width": 8, "latent": 16}, progress=False, model_name="dvf_improved")  # fmt: skip
    # scored like NFD, but without cropped rollouts it has no cropped column
    from nfd_taichi.data.dataset import TransitionDataset
    from nfd_taichi.evaluation.prediction import evaluate_checkpoint

    res = evaluate_checkpoint(loaded, TransitionDataset(tiny_data), 0.25, 0, crops=[(32, 4)])
    assert res["seq_mse"] > 0 and "crop32m4" not in res
    with pytest.raises(ValueError, match="training grid"):
        loaded.on_grid(Grid(size=0.4, n=64))
    # its convolutions hold channels-last weights, trained and loaded, and compute the
    # function of the same weights in torch's default layout
    convs = [
        m for m in loaded.modules() if isinstance(m, torch.nn.Conv2d | torch.nn.ConvTranspose2d)
    ]
    assert convs and all(c.weight.is_contiguous(memory_format=torch.channels_last) for c in convs)
    plain = DVFModel.load(tmp_path / "best.pt").to(memory_format=torch.contiguous_format)
    assert not plain.encoder[2].weight.is_contiguous(memory_format=torch.channels_last)
    assert torch.allclose(plain.rollout(s, poses), loaded.rollout(s, poses), atol=1e-6)


def test_patience_stops_a_run_once_validation_stalls():
    from nfd_taichi.training.loop import _epochs_since_best

    history = [{"val_mse": v} for v in (3.0, 2.0, 2.5, 2.1)]
    assert _epochs_since_best(history) == 2
    assert _epochs_since_best([{"val_mse": 1.0, "val_unrolled_mse": 5.0},
                               {"val_mse": 2.0, "val_unrolled_mse": 4.0}]) == 0  # fmt: skip
    with pytest.raises(ValueError, match="patience"):
        TrainConfig(patience=0)


def test_train_cli_trains_a_dvf_baseline_with_early_stopping(tiny_data, tmp_path):
    import json

    from nfd_taichi.cli.train import main

    out = tmp_path / "run"
    assert main(["--data", tiny_data, "--out", str(out), "--model", "dvf", "--width", "4",
                 "--latent", "8", "--epochs", "50", "--patience", "1", "--lr", "1e-6",
                 "--batch-size", "64", "--no-progress", "--export", str(tmp_path / "e.pt")]) == 0  # fmt: skip
    history = json.loads((out / "history.json").read_text())
    # at a vanishing learning rate the validation stalls within a few epochs: stopped early
    assert 2 <= len(history) < 50
    assert json.loads((out / "config.json").read_text())["model_name"] == "dvf"
    from nfd_taichi.models import load_model

    assert load_model(tmp_path / "e.pt").action == "vector"
    # its learning curve as a report, read back from what the run wrote
    assert main(["curves", str(out), "--report", str(tmp_path / "curves")]) == 0
    report = json.loads((tmp_path / "curves.json").read_text())
    (run,) = report["runs"]
    assert run["status"] == "early-stopped" and run["epochs"] == list(range(1, len(history) + 1))
    assert run["best"] == min(r["val_mse"] for r in history)
    assert (tmp_path / "curves.png").stat().st_size > 0


def test_the_particle_model_trains_on_the_object_centres(tiny_data, tmp_path):
    from nfd_taichi.data.dataset import TransitionDataset
    from nfd_taichi.models import DPIConfig, DPIModel, load_model

    ds = TransitionDataset(tiny_data)
    data = load_transitions(ds, np.arange(len(ds)), objects=True)
    # every step, the first of each push included, with the centres before and after it
    assert len(data) == len(ds)
    assert torch.equal(data.o_t, torch.from_numpy(ds.objects_t[:][..., :2]))
    assert torch.equal(data.o_t1, torch.from_numpy(ds.objects_t1[:][..., :2]))
    cfg = TrainConfig(epochs=2, batch_size=16, seed=0)
    model, result = train_dynamics(tiny_data, cfg, DPIConfig(hidden=8, steps=1), tmp_path,
                                   progress=False, model_name="dpi")  # fmt: skip
    assert isinstance(model, DPIModel) and len(result["history"]) == 2
    assert np.isfinite(result["best_val_mse"])
    assert isinstance(load_model(tmp_path / "best.pt"), DPIModel)
    with pytest.raises(ValueError, match="single steps"):
        train_dynamics(tiny_data, replace(cfg, unroll=2), DPIConfig(hidden=8), progress=False,
                       model_name="dpi")  # fmt: skip


def test_a_single_prediction_model_trains_on_whole_pushes_and_plans_two_waypoints(
    tiny_data, tmp_path
):
    from nfd_taichi.data.dataset import TransitionDataset
    from nfd_taichi.planning import PlannerConfig, Task, config_for_model, plan_push
    from nfd_taichi.training.data import whole_pushes

    ds = TransitionDataset(tiny_data)
    rows = load_transitions(ds, np.arange(len(ds)))
    whole = whole_pushes(rows)
    pushes = {(e, p) for e, p in zip(ds.episode[:], ds.push[:], strict=True)}
    assert len(whole) == len(pushes)
    last = int(
        np.flatnonzero((ds.episode[:] == whole.episode[0]) & (ds.push[:] == whole.push[0]))[-1]
    )
    assert torch.equal(whole.s_t1[0], torch.from_numpy(ds.s_t1[last].astype(np.float32)))
    assert torch.equal(whole.x_t1[0], torch.from_numpy(ds.x_t1[last].astype(np.float32)))
    with pytest.raises(ValueError, match="no unroll, no stride"):
        TrainConfig(whole_push=True, stride=2)
    cfg = TrainConfig(epochs=1, batch_size=4, whole_push=True)
    model, _ = train_dynamics(tiny_data, cfg, ModelConfig((4, 8)), tmp_path, progress=False)
    lo, hi = model.training_info["push_lengths"]
    chords = (whole.x_t1[:, :2] - whole.x_t[:, :2]).norm(dim=-1)
    assert 0 < lo <= hi and lo == pytest.approx(float(chords.min()), abs=0.02)
    assert model.label.endswith(" single")
    plan_cfg = config_for_model(model, samples=4, refine=2, iters=1)
    assert (plan_cfg.num_points, plan_cfg.short_points, plan_cfg.crop) == (2, 0, None)
    assert plan_cfg.spacing_range == pytest.approx((lo, hi))
    s = torch.from_numpy(ds.s_t[0].astype(np.float32))
    goal = {
        "center": (model.grid.center[0] + 0.05, model.grid.center[1]),
        "half_size": (0.02, 0.02),
    }
    plan = plan_push(model.eval(), s, Task("gather", model.grid, [goal]), plan_cfg, seed=0)
    assert plan.waypoints.shape == (2, 3)
    with pytest.raises(ValueError, match="does not fit the model's steps"):
        plan_push(model, s, Task("gather", model.grid, [goal]), PlannerConfig(samples=4, refine=1))


def test_the_prediction_sweep_trains_every_model_at_its_stride_and_rate(tiny_data, tmp_path):
    from nfd_taichi.data.dataset import TransitionDataset
    from nfd_taichi.evaluation.prediction import prediction_sweep

    ds = TransitionDataset(tiny_data)
    cfg = TrainConfig(epochs=1, batch_size=8, max_steps=2, val_fraction=0.25)
    one = prediction_sweep(ds, [40], ["nfd"], cfg, None, log=lambda _: None)
    two = prediction_sweep(ds, [40], ["nfd"], replace(cfg, stride=2), None, log=lambda _: None,
                           lrs={"nfd": 1e-3})  # fmt: skip
    assert "stride" not in one["settings"] and two["settings"]["stride"] == 2
    assert two["settings"]["lrs"] == {"nfd": 1e-3}
    a, b = one["results"], two["results"]
    assert (a["nfd@40"]["lr"], b["nfd@40"]["lr"]) == (cfg.lr, 1e-3)
    assert (a["nfd@40"]["stride"], b["nfd@40"]["stride"]) == (1, 2)
    # a prediction spans two recorded steps: fewer training pairs, and "nothing moves" is
    # scored over the same longer spans, so it errs more
    assert b["nfd@40"]["train_transitions"] < a["nfd@40"]["train_transitions"]
    assert b["identity"]["single_mse"] > a["identity"]["single_mse"]
    assert all(np.isfinite(b["nfd@40"][k]) for k in ("single_mse", "seq_mse", "end_mse"))


def test_the_prediction_sweep_augments_the_models_named_and_scores_a_test_file(tiny_data):
    from nfd_taichi.data.dataset import TransitionDataset
    from nfd_taichi.evaluation.prediction import prediction_sweep
    from nfd_taichi.evaluation.render import prediction_table

    ds = TransitionDataset(tiny_data)
    cfg = TrainConfig(epochs=1, batch_size=8, max_steps=2, val_fraction=0.25)
    archs = {"dvf": {"width": 4, "latent": 8}}
    held = prediction_sweep(ds, [40], ["nfd", "dvf"], cfg, None, log=lambda _: None,
                            architectures=archs, augmented=["dvf"])  # fmt: skip
    assert held["settings"]["augment"] == ["dvf"] and "test_data" not in held["settings"]
    res = held["results"]
    assert (res["nfd@40"]["augment"], res["dvf@40"]["augment"]) == (False, True)
    # every row of the test file is scored: here the training file itself, so more pushes
    # than its held-out quarter, and "nothing moves" over all of them
    test = prediction_sweep(ds, [40], ["nfd"], cfg, None, log=lambda _: None, test=ds)
    assert test["settings"]["test_data"] == os.path.abspath(tiny_data)
    assert test["results"]["nfd@40"]["train_transitions"] == res["nfd@40"]["train_transitions"]
    whole = test["results"]["identity"]["single_mse"]
    assert whole == pytest.approx(float(((ds.s_t[:] - ds.s_t1[:]) ** 2).mean()), rel=1e-5)
    assert whole != res["identity"]["single_mse"]
    table = prediction_table(res, [40], ["nfd", "dvf"])
    assert "| DVF | 40 |" in table and "nothing moves" in table
    with pytest.raises(ValueError, match="augmented models"):
        prediction_sweep(ds, [40], ["nfd"], cfg, None, log=lambda _: None, augmented=["dpi"])


def test_the_prediction_command_sweeps_onto_a_test_file(tiny_data, tmp_path, capsys):
    from nfd_taichi.cli.evaluate import main

    stem = tmp_path / "sizes"
    argv = ["prediction", "--data", tiny_data, "--test-data", tiny_data, "--models", "nfd", "dvf",
            "--augment", "dvf", "--sizes", "40", "--steps", "2", "--batch-size", "8",
            "--dvf-width", "4", "--dvf-latent", "8", "--val-fraction", "0.25", "--out", str(stem)]  # fmt: skip
    assert main(argv) == 0
    report = json.loads(stem.with_suffix(".json").read_text())
    assert report["settings"]["augment"] == ["dvf"]
    assert report["results"]["dvf@40"]["augment"] is True
    assert f"every row of {tiny_data}" in stem.with_suffix(".md").read_text()
    bad = ["prediction", "--data", tiny_data, "--test-data", tiny_data, "--checkpoint", "oc",
           "--out", str(tmp_path / "bad")]  # fmt: skip
    assert main(bad) == 2 and "--test-data" in capsys.readouterr().err


def test_the_prediction_sweep_trains_each_model_to_convergence_and_resumes(tiny_data, tmp_path):
    from nfd_taichi.data.dataset import TransitionDataset
    from nfd_taichi.evaluation.prediction import prediction_sweep

    ds = TransitionDataset(tiny_data)
    cfg = TrainConfig(epochs=4, batch_size=8, patience=1, val_fraction=0.25)
    archs = {"dvf": {"width": 4, "latent": 8}}
    state = tmp_path / "sweep.json"
    out = prediction_sweep(ds, [40], ["nfd", "dvf"], cfg, state, log=lambda _: None,
                           architectures=archs)  # fmt: skip
    res = out["results"]
    assert {"identity", "nfd@40", "dvf@40"} <= set(res)
    for key in ("nfd@40", "dvf@40"):
        curve = res[key]["learning_curve"]
        assert 1 <= len(curve) <= 4 and all(np.isfinite(r["val_mse"]) for r in curve)
    assert res["dvf@40"]["params"] < 20000  # the small architecture asked for
    assert out["settings"]["patience"] == 1
    seen = []
    again = prediction_sweep(ds, [40], ["nfd", "dvf"], cfg, state, log=seen.append,
                             architectures=archs)  # fmt: skip
    assert again["results"] == json.loads(json.dumps(res)) and "resuming" in seen[0]
    # a training cut off after its first epoch continues from its run folder: the curve is
    # the uninterrupted one
    cut = tmp_path / "cut.json"
    runs = tmp_path / "runs"
    prediction_sweep(ds, [40], ["nfd"], replace(cfg, epochs=1), cut, lambda _: None, runs=runs)
    assert (runs / "nfd@40" / "last.pt").exists() and (tmp_path / "sweep_runs").is_dir()
    whole = prediction_sweep(ds, [40], ["nfd"], cfg, cut, lambda _: None, runs=runs)["results"]

    def losses(r):
        return [(e["epoch"], e["train_loss"], e["val_mse"]) for e in r["nfd@40"]["learning_curve"]]

    assert len(losses(whole)) > 1 and losses(whole) == losses(res)
    assert whole["nfd@40"]["seq_mse"] == res["nfd@40"]["seq_mse"]


def test_each_model_of_the_sweep_plans_in_closed_loop_and_the_table_shows_it(
    tiny_data, tmp_path, capsys
):
    from nfd_taichi.cli.evaluate import main
    from nfd_taichi.data.dataset import TransitionDataset
    from nfd_taichi.evaluation.prediction import prediction_sweep
    from nfd_taichi.evaluation.render import prediction_table
    from nfd_taichi.evaluation.rollout import RolloutConfig, rollout_checkpoints

    ds = TransitionDataset(tiny_data)
    cfg = TrainConfig(epochs=2, batch_size=8, patience=1, val_fraction=0.25)
    runs = tmp_path / "runs"
    out = prediction_sweep(ds, [40], ["nfd", "dvf"], cfg, None, lambda _: None, runs=runs,
                           architectures={"dvf": {"width": 4, "latent": 8}})  # fmt: skip
    # a table twice the tiny one's side at its resolution, room for a pile and a goal (the
    # fully convolutional NFD runs on it; the DVF's dense bottleneck is for its own grid)
    config = RolloutConfig(settings=("gather",), planners=("rs",), split="dev", trials=1,
                           pushes=1, planner={"samples": 4, "refine": 1, "iters": 0},
                           scene={"num_objects": 6, "workspace": [0.4, 0.4]})  # fmt: skip
    seen = []
    rows = rollout_checkpoints({"nfd@40": runs / "nfd@40"}, config, "cmd",
                               on_row=lambda k, r: seen.append(k))  # fmt: skip
    assert seen == ["nfd@40"] and rows["nfd@40"]["model"].startswith("NFD")
    lines = (runs / "nfd@40" / "rollout" / "trials.jsonl").read_text().splitlines()
    assert len(lines) == 1 and json.loads(lines[0])["model_weights"]  # its own trials
    assert rows["nfd@40"]["trials"] == 1 and 0.0 <= rows["nfd@40"]["mean_success"] <= 1.0
    again = rollout_checkpoints({"nfd@40": runs / "nfd@40"}, config, "cmd")  # resumed: no rerun
    assert json.dumps(again["nfd@40"]) == json.dumps(rows["nfd@40"])  # NaN s.e. of one trial
    assert len((runs / "nfd@40" / "rollout" / "trials.jsonl").read_text().splitlines()) == 1
    res = out["results"]
    res["nfd@40"]["rollout"] = rows["nfd@40"]
    table = prediction_table(res, [40], ["nfd", "dvf"]).splitlines()
    assert table[0].endswith(
        "| trials | rollout cost ± s.e. | rollout success ± s.e. | paper seq MSE / rollout loss |"
    )
    nfd, dvf = table[2].split(" | "), table[3].split(" | ")
    assert nfd[-4] == "1" and nfd[-3].startswith(f"{rows['nfd@40']['mean_normalized_cost']:.4f}")
    assert dvf[-4:] == ["–", "–", "–", "– |"]  # not planned, and no paper number at 40
    # at the paper's sizes its appendix numbers stand beside the row
    res["nfd@2000"] = res["nfd@40"]
    paper = prediction_table(res, [2000], ["nfd"]).splitlines()[2]
    assert paper.endswith("| 6.97e-04 / 0.1348 |")
    with pytest.raises(ValueError, match="one setting and one planner"):
        rollout_checkpoints({}, RolloutConfig(settings=("gather",), planners=("rs", "opt")), "c")
    bad = ["prediction", "--data", tiny_data, "--rollout-trials", "2", "--out", str(tmp_path / "b")]
    assert main(bad) == 2 and "--patience" in capsys.readouterr().err
    assert not (tmp_path / "b.json").exists()


def test_extra_data_joins_the_split_with_its_own_ids(tmp_path):
    from nfd_taichi.data.generate import PushConfig, generate_dataset
    from nfd_taichi.sim.env import EnvConfig
    from nfd_taichi.training.data import EXTRA_ID_OFFSET
    from nfd_taichi.training.loop import TrainConfig, train_dynamics

    small = EnvConfig(num_objects=6, pile_spread=0.025)
    a, b = str(tmp_path / "a.h5"), str(tmp_path / "b.h5")
    generate_dataset(a, 30, seed=1, env_cfg=small, push_cfg=PushConfig(pushes_per_episode=2), progress=False)
    generate_dataset(b, 30, seed=2, env_cfg=small, progress=False,
                     push_cfg=PushConfig(pushes_per_episode=2, endgame=True, stragglers=(1, 2)))  # fmt: skip
    cfg = TrainConfig(epochs=1, batch_size=16, val_fraction=0.3, extra_data=(b,))
    model, _ = train_dynamics(a, cfg, progress=False)
    seen = np.array(model.training_info["train_episodes"])
    assert (seen < EXTRA_ID_OFFSET).any() and (seen >= EXTRA_ID_OFFSET).any()
    assert model.training_info["extra_datasets"] == [b]
    from nfd_taichi.data.dataset import TransitionDataset
    from nfd_taichi.evaluation.prediction import held_out_rows

    for k, path in enumerate((a, b)):  # each file's held-out rows: its episodes not trained on
        ds = TransitionDataset(path)
        trained = seen[(seen >= k * EXTRA_ID_OFFSET) & (seen < (k + 1) * EXTRA_ID_OFFSET)] - k * EXTRA_ID_OFFSET
        held = held_out_rows(ds, model, 0.3, 0)
        assert len(held) and not np.isin(ds.episode[held], trained).any()
        assert np.isin(np.setdiff1d(np.unique(ds.episode), trained), ds.episode[held]).all()
    other = str(tmp_path / "c.h5")
    generate_dataset(other, 10, seed=2, env_cfg=EnvConfig(num_objects=6, pusher_length=0.04),
                     push_cfg=PushConfig(pushes_per_episode=2), progress=False)  # fmt: skip
    with pytest.raises(ValueError, match="pusher"):
        train_dynamics(a, TrainConfig(epochs=1, extra_data=(other,)), progress=False)


def test_a_model_that_sees_obstacles_trains_on_obstacle_data(tmp_path):
    from nfd_taichi.data.dataset import TransitionDataset
    from nfd_taichi.data.generate import PushConfig, generate_dataset
    from nfd_taichi.sim.env import EnvConfig
    from nfd_taichi.training.data import concat_transitions
    from nfd_taichi.training.loop import obstacle_of

    path = str(tmp_path / "walls.h5")
    generate_dataset(
        path, transitions=40, seed=4,
        env_cfg=EnvConfig(grid=Grid(size=0.2, n=32), num_objects=8, settle_time=0.3,
                          pile_spread=0.02),
        push_cfg=PushConfig(pushes_per_episode=2, pile_center_margin=0.07,
                            length_range=(0.04, 0.1), obstacle_fraction=1.0,
                            obstacle_size=(0.01, 0.015), obstacle_gap=(0.0, 0.02)),
        progress=False,
    )  # fmt: skip
    ds = TransitionDataset(path)
    data = load_transitions(ds, np.arange(len(ds)))
    assert data.obstacle is not None and data.obstacle.shape == data.s_t.shape
    seeing = NFDModel(ds.grid, ModelConfig(obstacle_input=True))
    assert obstacle_of(seeing, data, np.arange(3)) is not None
    assert obstacle_of(NFDModel(ds.grid), data, np.arange(3)) is None  # it takes no mask
    mixed = concat_transitions([data, replace(data, obstacle=None)])  # a file without: no walls
    assert mixed.obstacle[len(data):].sum() == 0 and torch.equal(mixed.obstacle[: len(data)],
                                                                  data.obstacle)  # fmt: skip
    for unroll in (1, 2):
        cfg = TrainConfig(epochs=2, batch_size=8, lr=3e-3, seed=0, val_fraction=0.25,
                          augment=True, unroll=unroll)  # fmt: skip
        model, result = train_dynamics(
            path, cfg, ModelConfig(obstacle_input=True), out_dir=tmp_path / f"u{unroll}",
            progress=False,
        )  # fmt: skip
        assert model.sees_obstacles and np.isfinite(result["best_val_mse"])
        assert NFDModel.load(tmp_path / f"u{unroll}" / "best.pt").config.obstacle_input


def test_a_model_widened_to_see_obstacles_starts_as_the_one_it_starts_from():
    from nfd_taichi.training.loop import with_obstacle_input

    grid = Grid()
    for config in (ModelConfig(head="transport", stay_gate=True), ModelConfig(stem=1)):
        torch.manual_seed(0)
        base = NFDModel(grid, config).eval()
        with torch.no_grad():
            for p in base.parameters():
                p.normal_(0.0, 0.3)
        wide = NFDModel(grid, replace(config, obstacle_input=True)).eval()
        wide.load_state_dict(with_obstacle_input(base.state_dict(), config.stem))
        g = torch.Generator().manual_seed(1)
        s, r0, r1 = (torch.rand(2, 64, 64, generator=g) for _ in range(3))
        o = (torch.rand(2, 64, 64, generator=g) < 0.2).float()
        with torch.no_grad():
            torch.testing.assert_close(wide(s, r0, r1, o, o), base(s, r0, r1, o), atol=0, rtol=0)
        # the new channel's weights are zero, the others as they were
        w, w0 = wide.enc0[0].weight, base.enc0[0].weight
        k2 = config.stem**2
        assert torch.equal(w[:, 3::4], torch.zeros_like(w[:, 3::4])) and w.shape[1] == 4 * k2
        assert torch.equal(w[:, [c for c in range(4 * k2) if c % 4 != 3]], w0)
