"""The diffusion push policy: expert routes as Bezier control points (exact on straight
routes, near on routes round an obstacle), rotations that turn scene and push together, a
tiny policy that learns one batch and samples near it, deterministic and resumable
training, checkpoints that fail loudly, plans inside the checks, curved proposals seeding
NFD-Curve as drawn, and an episode from the command line."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from nfd_taichi.data.expert import ExpertDataConfig, ExpertDataset, generate_expert_dataset
from nfd_taichi.evaluation.rollout import budget_label, run_key
from nfd_taichi.planning import PlannerConfig, Task, config_for_model
from nfd_taichi.planning.config import planning_margin
from nfd_taichi.planning.sampling import initial_controls, proposal_groups, seeded
from nfd_taichi.planning.trajectory import bernstein
from nfd_taichi.policies import DiffusionPlanner, ExpertPlanner, Observation, make_planner
from nfd_taichi.policies.diffusion import (
    DiffusionConfig,
    DiffusionNet,
    DiffusionTrainConfig,
    from_action,
    load_policy,
    route_controls,
    sample_actions,
    to_action,
    train_diffusion,
    training_batch,
)
from nfd_taichi.policies.diffusion.labels import dataset_tensors, fit_errors
from nfd_taichi.policies.diffusion.training import loss, train_scheduler
from nfd_taichi.policies.learned import policy_costs, policy_kind
from nfd_taichi.scene import sample_scene
from nfd_taichi.sim.env import EnvConfig, PileEnv

TINY = DiffusionConfig(width=4, embed=32, hidden=32, blocks=1, train_steps=20, sample_steps=5,
                       samples=8)  # fmt: skip


@pytest.fixture(scope="module")
def expert_file(tmp_path_factory):
    """Two tiny scenes of expert pushes (the second with an obstacle)."""
    path = str(tmp_path_factory.mktemp("expert") / "expert.h5")
    generate_expert_dataset(path, 4, env_cfg=EnvConfig(num_objects=8),
                            data_cfg=ExpertDataConfig(pushes_per_episode=3), progress=False)  # fmt: skip
    return path


@pytest.fixture(scope="module")
def checkpoint(expert_file, tmp_path_factory):
    path = str(tmp_path_factory.mktemp("policy") / "diffusion.pt")
    train_diffusion(ExpertDataset(expert_file), DiffusionTrainConfig(epochs=2, batch_size=4),
                    TINY, path)  # fmt: skip
    return path


def test_routes_become_curves_through_their_ends():
    straight = np.array([[[0.4, 0.0], [0.6, 0.1], [0.6, 0.1], [0.6, 0.1]]])
    c = route_controls(straight)[0]
    np.testing.assert_allclose(c, np.linspace([0.4, 0.0], [0.6, 0.1], 4), atol=1e-12)
    # round a sharp corner 5 cm off the chord: the ends kept, the curve within 1.5 cm of it
    corner = np.array([[[0.4, 0.0], [0.5, 0.05], [0.6, 0.0], [0.6, 0.0]]])
    c = route_controls(corner)
    np.testing.assert_allclose(c[0, [0, -1]], corner[0, [0, 2]])
    err = fit_errors(corner, c)[0]
    assert 0 < err < 0.015
    pts = bernstein(3, np.linspace(0, 1, 101)) @ c[0]
    assert pts[:, 1].max() > 0.025  # it bends towards the corner, not along the chord
    # a degenerate route: every control point at the start
    np.testing.assert_allclose(route_controls(np.full((1, 4, 2), 0.5))[0], 0.5)


def test_policy_coordinates_and_rotation_turn_scene_and_push_together(expert_file):
    ds = ExpertDataset(expert_file)
    xy = torch.tensor([[0.3, -0.2], [0.7, 0.2], [0.5, 0.0]], dtype=torch.float64)
    torch.testing.assert_close(to_action(ds.grid, xy)[-1], torch.zeros(2, dtype=torch.float64))
    torch.testing.assert_close(from_action(ds.grid, to_action(ds.grid, xy)), xy)
    data = dataset_tensors(ds)
    # a field holding one hot pixel under each push's start: the turned start stays on it
    rows = torch.arange(len(ds))
    h, w = ds.grid.shape
    half = torch.tensor([h / 2, w / 2])
    pix = ((data["action"][rows, 0] + 1) * half).floor().long()
    data = {**data, "field": torch.zeros(len(ds), h, w)}
    data["field"][rows, pix[:, 0], pix[:, 1]] = 1.0
    x, a = training_batch(data, rows, torch.Generator().manual_seed(3))
    start = ((a[:, 0] + 1) * half).floor().long().clamp(0, h - 1)
    hot = x[:, 0].flatten(1).argmax(1)
    dist = torch.hypot((hot // w - start[:, 0]).float(), (hot % w - start[:, 1]).float())
    assert (dist <= 1.5).all()  # bilinear resampling moves the peak by a pixel at most
    assert not torch.allclose(a, dataset_tensors(ds)["action"])  # it did turn


def test_a_tiny_policy_learns_one_batch_and_samples_near_it(expert_file):
    torch.manual_seed(0)
    ds = ExpertDataset(expert_file)
    data = dataset_tensors(ds)
    rows = torch.arange(min(4, len(ds)))
    x, a = training_batch(data, rows)
    net = DiffusionNet(TINY, ds.grid.shape)
    sched = train_scheduler(TINY)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    fixed = torch.randn(len(rows) * 8, TINY.ctrl, 2, generator=g)
    levels = torch.randint(0, TINY.train_steps, (len(rows) * 8,), generator=g)
    before = float(loss(net, sched, x, a, fixed, levels))
    for _ in range(300):
        noise = torch.randn(len(rows) * 8, TINY.ctrl, 2, generator=g)
        t = torch.randint(0, TINY.train_steps, (len(rows) * 8,), generator=g)
        value = loss(net, sched, x, a, noise, t)
        opt.zero_grad()
        value.backward()
        opt.step()
    net.eval()
    after = float(loss(net, sched, x, a, fixed, levels))
    assert after < 0.3 * before
    s = sample_actions(net, x, 8, torch.Generator().manual_seed(1))
    assert s.shape == (len(rows), 8, TINY.ctrl, 2)
    err = (s - a[:, None]).norm(dim=-1).mean()
    spread = (a[:, None] - a[None]).norm(dim=-1).mean()  # other scenes' pushes
    assert err < 0.5 * spread
    again = sample_actions(net, x, 8, torch.Generator().manual_seed(1))
    torch.testing.assert_close(s, again)  # DDIM from the same noise


def test_training_is_deterministic_resumable_and_fails_loudly(expert_file, tmp_path):
    ds = ExpertDataset(expert_file)
    train = DiffusionTrainConfig(epochs=2, batch_size=4)
    a, rec = train_diffusion(ds, train, TINY, tmp_path / "a.pt")
    b, _ = train_diffusion(ds, train, TINY, tmp_path / "b.pt")
    for (k, v), w in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        torch.testing.assert_close(v, w, msg=k)
    assert len(rec["history"]) == 2 and rec["best_epoch"] in (0, 1)
    assert set(rec["sample_errors"]) == {"2", "5", "10", "25", "100"} - {"25", "100"}
    # stopped after one epoch, resumed to two: the same weights as one run
    one = DiffusionTrainConfig(epochs=1, batch_size=4)
    train_diffusion(ds, one, TINY, tmp_path / "c.pt")
    train_diffusion(ds, DiffusionTrainConfig(epochs=1, batch_size=4, patience=9), TINY,
                    tmp_path / "c.pt", resume=True)  # more patient: the same run  # fmt: skip
    with pytest.raises(ValueError, match="another run"):
        train_diffusion(ds, train, TINY, tmp_path / "c.pt", resume=True)
    net, _ = load_policy(tmp_path / "a.pt")
    assert net.config == TINY and net.shape == ds.grid.shape
    with pytest.raises(ValueError, match="no such|does not exist|not"):
        load_policy(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="diffusion policy"):
        load_policy(tmp_path / "a.pt.last")  # a resume state, not a policy
    assert policy_kind(tmp_path / "a.pt") == "diffusion"
    (cost,) = policy_costs([tmp_path / "a.pt"])
    assert cost["policy"] == "diffusion" and cost["epochs"] == 2 and cost["parameters"] > 0
    first = ExpertDataset(expert_file, first_pushes=1)
    assert 1 <= len(first) < len(ds) and (first.episode == ds.episode[0]).all()
    with pytest.raises(ValueError, match="first_pushes"):
        ExpertDataset(expert_file, first_pushes=len(ds) + 1)


def _scene(obstacle: bool, seed: int = 3):
    env = PileEnv(EnvConfig(num_objects=8))
    scene = sample_scene("gather", np.random.default_rng(seed), env.grid, obstacle)
    obs, info = env.reset(seed=seed, options=scene)
    env.close()
    return Observation(obs, info["object_poses"]), Task.from_info("gather", info, env.grid)


@pytest.mark.parametrize("obstacle", [False, True])
def test_planned_pushes_pass_the_checks_and_seed_the_curve_search(
    checkpoint, model, obstacle
):  # fmt: skip
    cfg = config_for_model(model, planner="diffusion", policy_checkpoint=checkpoint)
    planner = make_planner("diffusion", model, cfg)
    assert isinstance(planner, DiffusionPlanner)
    obs, task = _scene(obstacle)
    plan = planner.plan(obs, task, cfg, seed=0)
    torch.testing.assert_close(plan.waypoints, planner.plan(obs, task, cfg, seed=0).waypoints)
    assert plan.control_points.shape == (TINY.ctrl, 2)
    w = plan.waypoints.numpy().astype(np.float64)
    g, m = task.grid, planning_margin(model, cfg)
    assert plan.feasible
    assert (w[:, 0] >= g.x_min + m - 1e-6).all() and (w[:, 0] <= g.x_max - m + 1e-6).all()
    assert (w[:, 1] >= g.y_min + m - 1e-6).all() and (w[:, 1] <= g.y_max - m + 1e-6).all()
    length = np.hypot(*np.diff(w[:, :2], axis=0).T).sum()
    short = cfg.short_group()
    assert short.min_length - 1e-5 <= length <= cfg.max_length + 1e-5
    expert = ExpertPlanner(model.pusher_length, model.pusher_thickness)
    if task.obstacle_mask is not None:
        X, Y = (a.numpy() for a in g.pixel_centers(torch.float64))
        o = task.obstacle_mask.numpy()
        pixels = np.stack([X[o], Y[o]], 1)
        assert not expert.blade_hits(expert.swept(w), pixels, expert.clearance).any()
    # curved proposals enter NFD-Curve's draws as they are (projected as draws are)
    curve = config_for_model(model, planner="curve", samples=8, refine=2, iters=1,
                             init="diffusion", init_proposals=3, policy_checkpoint=checkpoint)  # fmt: skip
    p = planner.proposals(obs, task, curve, 3)
    assert p.shape[1:] == (TINY.ctrl, 2) and 1 <= len(p) <= 3
    groups = [curve, curve.short_group()]
    for group, part in zip(groups, proposal_groups(p, groups), strict=True):
        gen = torch.Generator().manual_seed(0)
        draws = initial_controls(torch.as_tensor(obs.field), task, group, model, m, gen)
        out = seeded(draws, part, task, group, m)
        assert out.shape == draws.shape
        if len(part):
            torch.testing.assert_close(out[-len(part):], part)  # fmt: skip
    key = run_key("test", "gather", "curve", curve, 0)
    assert "+initdiffusion3dp" in key and "3 draws from diffusion" in budget_label("curve", curve)
    assert "/diffusion/" in run_key("test", "gather", "diffusion", cfg, 0)
    assert "+dp" in run_key("test", "gather", "diffusion", cfg, 0)
    searched = make_planner("curve", model, curve).plan(obs, task, curve, seed=1)
    assert searched.waypoints.shape[1] == 3 and searched.initial_cost is not None
    with pytest.raises(ValueError, match="gather, split only"):
        planner.plan(obs, Task("spread", g, []), cfg)


def test_an_episode_from_the_command_line_and_loud_failures(checkpoint, tmp_path):
    from nfd_taichi.cli import plan, train

    small = ["--pushes", "1", "--num-objects", "6", "--policy-checkpoint", checkpoint]
    out = tmp_path / "p"
    assert plan.main([*small, "--planner", "diffusion", "--out", str(out)]) == 0
    (episode,) = json.loads((out / "episodes.json").read_text())["episodes"]
    assert episode["planner"]["planner"] == "diffusion" and len(episode["pushes"]) == 1
    wrong = ["--pushes", "1", "--planner", "diffusion", "--out", str(out / "x")]
    from nfd_taichi.policies.transporter import shipped_policy_path

    assert plan.main([*wrong, "--policy-checkpoint", str(shipped_policy_path())]) == 2
    assert not (out / "x").exists()
    argv = ["diffusion", "--data", str(tmp_path / "none.h5"), "--out", str(tmp_path / "d.pt")]
    assert train.main(argv) == 2
    assert PlannerConfig(planner="diffusion").learned_policy == "diffusion"
    assert PlannerConfig(planner="curve", init="diffusion").learned_policy == "diffusion"
    assert PlannerConfig(planner="expert", init="diffusion").learned_policy is None


def test_policies_benchmark_counts_a_call_against_nfd_opt(checkpoint, tmp_path):
    from nfd_taichi.benchmarks import policies
    from nfd_taichi.cli.benchmark import main

    result = policies.run(quick=True, policies=[checkpoint])
    ref, row = result["rows"]
    assert ref["planner"] == "opt" and row["planner"] == "diffusion"
    assert row["params"] == sum(p.numel() for p in load_policy(checkpoint)[0].parameters())
    assert 0 < row["gflop_per_call"] and 0 < ref["gflop_per_call"]
    assert row["time_vs_nfd_opt"] == pytest.approx(row["median_s"] / ref["median_s"])
    assert "÷ NFD-Opt's" in policies.report_body(result)
    assert main(["--only", "kernels", "--policy", checkpoint]) == 2
    assert main(["--only", "policies", "--policy", str(tmp_path / "none.pt")]) == 2


def test_the_keypoint_encoder_centres_uniform_maps_and_trains_its_maps():
    from dataclasses import replace

    from nfd_taichi.policies.diffusion.network import HALF, SceneEncoder, coordinate_channels

    enc = SceneEncoder(replace(TINY, encoder="keypoints", keypoints=2), (16, 16))
    with pytest.raises(ValueError, match="encoder"):
        replace(TINY, encoder="resnet")
    with torch.no_grad():  # uniform keypoint maps
        head = enc.keypoints[-1]
        head.weight.zero_()
        head.bias.zero_()
    x = torch.zeros(1, 3, 16, 16)
    x[0, 0, 12, 3] = 1.0
    half = enc.trunk[:HALF](torch.cat([x, enc.coords[None]], 1))
    assert half.shape[-2:] == (8, 8)
    out = enc(x)
    assert out.shape == (1, TINY.embed)
    # uniform maps: every keypoint at the centre of the grid (the mean pixel coordinate)
    attention = torch.softmax(enc.keypoints(half).flatten(2), -1)
    kp = attention @ coordinate_channels(8, 8).flatten(1).T
    torch.testing.assert_close(kp, torch.zeros_like(kp), atol=1e-6, rtol=0)
    out.sum().backward()
    assert enc.keypoints[-1].weight.grad.abs().sum() > 0
