"""The Transporter-style push policy and its expert data: heatmap shapes, the rotation
symmetry the architecture guarantees, augmentation that turns inputs and labels together,
imitation that overfits one batch, deterministic and resumable expert files, checkpoints
that fail loudly (none named: the shipped one, under the same run keys), plans inside the expert's constraints, NFD seeded by its proposals with
run keys unchanged without it, and one-trial runs of both from the command line."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from nfd_taichi.data.expert import ExpertDataConfig, ExpertDataset, generate_expert_dataset
from nfd_taichi.evaluation.rollout import budget_label, run_key
from nfd_taichi.models.checkpoint import DEFAULT_CHECKPOINT
from nfd_taichi.planning import PlannerConfig, Task, config_for_model, plan_push
from nfd_taichi.planning.config import planning_margin
from nfd_taichi.planning.sampling import initial_controls, proposal_groups, seeded
from nfd_taichi.policies import (
    ExpertPlanner,
    ModelPlanner,
    Observation,
    TransporterPlanner,
    check_task,
    make_planner,
)
from nfd_taichi.policies.transporter import (
    PolicyTrainConfig,
    TransporterConfig,
    TransporterNet,
    checkpoint_tag,
    load_policy,
    losses,
    num_parameters,
    rotate_batch,
    shipped_policy_path,
    train_transporter,
)
from nfd_taichi.scene import sample_scene
from nfd_taichi.sim.env import EnvConfig, PileEnv

TINY = TransporterConfig(rotations=8, crop=5, width=4, features=4)
SMALL_ENV = EnvConfig(num_objects=8)
SMALL_DATA = ExpertDataConfig(pushes_per_episode=3)


@pytest.fixture(scope="module")
def expert_file(tmp_path_factory):
    """Two tiny scenes of expert pushes (the second with an obstacle)."""
    path = str(tmp_path_factory.mktemp("expert") / "expert.h5")
    generate_expert_dataset(path, 4, env_cfg=SMALL_ENV, data_cfg=SMALL_DATA, progress=False)
    return path


@pytest.fixture(scope="module")
def checkpoint(expert_file, tmp_path_factory):
    path = str(tmp_path_factory.mktemp("policy") / "policy.pt")
    train = PolicyTrainConfig(epochs=2, batch_size=4, seed=0)
    train_transporter(ExpertDataset(expert_file), train, TINY, path)
    return path


def _batch(b=4, n=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(b, 3, n, n, generator=g)
    x[:, 1:] = (x[:, 1:] > 0.7).float()
    start = torch.rand(b, 2, generator=g) * n
    end = torch.rand(b, 2, generator=g) * n
    heading = torch.rand(b, generator=g) * 2 * math.pi
    return x, start, end, heading


def test_heatmap_shapes_and_size():
    net = TransporterNet()
    assert 100_000 <= num_parameters(net) <= 500_000
    x, start, _, _ = _batch(2, 64)
    with torch.no_grad():
        assert net.attention(x).shape == (2, 64, 64)
        assert net.transport(x, start).shape == (2, net.config.rotations, 64, 64)
        many = net.transport_many(x[:1], torch.rand(5, 2) * 64)
        assert many.shape == (5, net.config.rotations, 64, 64)
        # one scene's starts one at a time give the same logits as all at once
        one = net.transport(x[:1].expand(2, -1, -1, -1), start)
        torch.testing.assert_close(net.transport_many(x[:1], start), one, atol=1e-4, rtol=1e-4)


def test_symmetric_attention_turns_with_the_input():
    """With ``symmetric`` the start heatmap of the input rotated by 90° is the heatmap
    rotated by 90°, exactly (up to float rounding); the default net promises nothing."""
    torch.manual_seed(0)
    net = TransporterNet(TransporterConfig(width=4, features=4, symmetric=True))
    x, _, _, _ = _batch(2, 32)
    with torch.no_grad():
        a = net.attention(x)
        for k in (1, 2, 3):
            turned = net.attention(torch.rot90(x, k, (-2, -1)))
            torch.testing.assert_close(turned, torch.rot90(a, k, (-2, -1)), atol=1e-5, rtol=0)


def test_rotation_augmentation_turns_inputs_and_labels_together():
    x, start, end, heading = _batch(3, 32)
    quarter = torch.full((3,), math.pi / 2)
    xr, sr, er, hr = rotate_batch(x, start, end, heading, quarter)
    torch.testing.assert_close(xr, torch.rot90(x, 1, (-2, -1)), atol=1e-4, rtol=0)
    torch.testing.assert_close(hr, heading + math.pi / 2)
    # a single bright pixel lands on its rotated label's pixel at any angle
    z = torch.zeros(1, 3, 32, 32)
    z[0, 0, 5, 20] = 1.0
    p = torch.tensor([[5.5, 20.5]])
    for angle in (0.4, 2.0, -1.1):
        zr, pr, _, _ = rotate_batch(z, p, p, torch.zeros(1), torch.tensor([angle]))
        i, j = divmod(int(zr[0, 0].flatten().argmax()), 32)
        assert (i, j) == tuple(int(v) for v in pr[0].floor())
        # the direction to it from the centre turned by the angle
        d0, d1 = p[0] - 16, pr[0] - 16
        turn = math.atan2(d1[1], d1[0]) - math.atan2(d0[1], d0[0])
        assert math.isclose(math.remainder(turn - angle, 2 * math.pi), 0, abs_tol=1e-5)


def test_imitation_overfits_one_batch():
    torch.manual_seed(0)
    net = TransporterNet(TransporterConfig(rotations=4, crop=5, width=8, features=4))
    x, start, end, heading = _batch(4, 32, seed=1)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    history = []
    for _ in range(200):
        la, lt = losses(net, x, start, end, heading)
        loss = la + lt
        history.append(loss.item())
        opt.zero_grad()
        loss.backward()
        opt.step()
    # Adam near zero loss spikes for a step or two (where depends on the CPU's kernels)
    assert min(history[-20:]) < 0.1 * history[0], (history[0], history[-20:])


def test_expert_data_fields_determinism_and_resumption(expert_file, tmp_path):
    ds = ExpertDataset(expert_file)
    n = len(ds)
    assert n >= 4 and ds.field.shape == (n, 64, 64) and ds.field.dtype == np.float32
    assert ds.goal_mask.shape == ds.obstacle_mask.shape == (n, 64, 64)
    assert ds.start.shape == ds.end.shape == (n, 3) and ds.vertices.shape == (n, 4, 2)
    np.testing.assert_allclose(ds.vertices[:, 0], ds.start[:, :2], atol=1e-6)
    np.testing.assert_allclose(ds.vertices[:, -1], ds.end[:, :2], atol=1e-6)
    assert ds.goal_mask.any((1, 2)).all()
    # scene seeds from 2**31, an obstacle on the odd episodes only
    assert (ds.seed == 2**31 + ds.episode).all()
    assert (ds.obstacle_mask.any((1, 2)) == (ds.episode % 2 == 1)).all()
    assert ds.meta["kind"] == "expert" and ds.stats["pushes"] == n
    # the same settings give the same bytes
    again = str(tmp_path / "again.h5")
    generate_expert_dataset(again, 4, env_cfg=SMALL_ENV, data_cfg=SMALL_DATA, progress=False)
    assert open(again, "rb").read() == open(expert_file, "rb").read()
    # a run cut after its first scene, resumed, holds the same arrays
    cut = str(tmp_path / "cut.h5")
    generate_expert_dataset(
        cut, 4, env_cfg=SMALL_ENV, data_cfg=SMALL_DATA, progress=False, max_episodes=1
    )
    assert len(ExpertDataset(cut)) < n
    generate_expert_dataset(
        cut, 4, env_cfg=SMALL_ENV, data_cfg=SMALL_DATA, progress=False, resume=True
    )
    resumed = ExpertDataset(cut)
    for name, a in ds.arrays.items():
        np.testing.assert_array_equal(resumed.arrays[name], a, err_msg=name)
    with pytest.raises(ValueError, match="exists"):
        generate_expert_dataset(cut, 4, env_cfg=SMALL_ENV, data_cfg=SMALL_DATA, progress=False)
    with pytest.raises(ValueError, match="different settings"):
        generate_expert_dataset(cut, 9, env_cfg=SMALL_ENV, resume=True, progress=False)
    with pytest.raises(ValueError, match="overlap the 'dev' split"):
        ExpertDataConfig(first_seed=500)


def test_checkpoint_record_training_determinism_and_loud_failures(
    expert_file, checkpoint, tmp_path, model
):
    net, record = load_policy(checkpoint)
    assert record["net"]["rotations"] == TINY.rotations and len(record["history"]) >= 1
    assert {"train_loss", "val_loss", "val_start_error_px", "val_end_error_px"} <= set(
        record["history"][0]
    )
    again = str(tmp_path / "again.pt")
    train_transporter(
        ExpertDataset(expert_file), PolicyTrainConfig(epochs=2, batch_size=4), TINY, again
    )
    other, _ = load_policy(again)
    for k, v in net.state_dict().items():
        torch.testing.assert_close(other.state_dict()[k], v, rtol=0, atol=0)
    # a run stopped after one epoch and resumed for the second ends where the straight one does
    resumed = str(tmp_path / "resumed.pt")
    ds = ExpertDataset(expert_file)
    train_transporter(ds, PolicyTrainConfig(epochs=1, batch_size=4), TINY, resumed)
    _, rec = train_transporter(ds, PolicyTrainConfig(epochs=2, batch_size=4), TINY, resumed,
                               resume=True)  # fmt: skip
    assert [e["epoch"] for e in rec["history"]] == [0, 1]
    back, _ = load_policy(resumed)
    for k, v in net.state_dict().items():
        torch.testing.assert_close(back.state_dict()[k], v, rtol=0, atol=0)
    with pytest.raises(ValueError, match="another run"):
        train_transporter(ds, PolicyTrainConfig(epochs=2, batch_size=8), TINY, resumed,
                          resume=True)  # fmt: skip
    with pytest.raises(ValueError, match="no .* to continue from"):
        train_transporter(ds, PolicyTrainConfig(epochs=2), TINY, str(tmp_path / "x.pt"),
                          resume=True)  # fmt: skip
    with pytest.raises(ValueError, match="does not exist"):
        load_policy(tmp_path / "none.pt")
    broken = tmp_path / "broken.pt"
    broken.write_bytes(open(checkpoint, "rb").read()[:300])
    with pytest.raises(ValueError, match="damaged"):
        load_policy(broken)
    with pytest.raises(ValueError, match="not a transporter policy"):
        load_policy(DEFAULT_CHECKPOINT)  # the shipped NFD model's
    PlannerConfig(planner="expert", init="transporter")  # policies ignore init
    cfg = config_for_model(model, planner="transporter", policy_checkpoint=str(tmp_path / "x"))
    with pytest.raises(ValueError, match="does not exist"):
        make_planner("transporter", model, cfg)
    with pytest.raises(ValueError, match="gather"):
        check_task("transporter", "spread")


def test_no_policy_checkpoint_means_the_shipped_policy_with_the_same_keys(model):
    """None loads the shipped 1k policy, and a run without a checkpoint has the keys of one
    naming the shipped file: stores keep their trials whichever way it was asked for."""
    shipped = shipped_policy_path()
    assert shipped.name == "transporter_1k.pt" and shipped.is_file()
    net, record = load_policy(None)
    named, named_record = load_policy(shipped)
    for k, v in named.state_dict().items():
        torch.testing.assert_close(net.state_dict()[k], v, rtol=0, atol=0)
    assert record == named_record and checkpoint_tag(None) == checkpoint_tag(shipped)
    for planner, extra in (("transporter", {}), ("opt", {"init": "transporter"})):
        default = config_for_model(model, planner=planner, **extra)
        assert default.policy_checkpoint is None and default.uses_policy
        given = config_for_model(model, planner=planner, policy_checkpoint=str(shipped), **extra)
        assert run_key("dev", "gather", planner, default, 0) == run_key(
            "dev", "gather", planner, given, 0
        )
        assert budget_label(planner, default) == budget_label(planner, given)
    planner = make_planner("transporter", model, config_for_model(model, planner="transporter"))
    assert planner.record == named_record


def test_policy_training_flushes_denormals_to_zero(expert_file, tmp_path):
    torch.set_flush_denormal(False)  # as a process starts (a Taichi kernel flushes them too)
    tiny = torch.tensor([1e-40])  # a float32 denormal
    assert float(tiny * 1.0) > 0.0
    inside = []
    train_transporter(ExpertDataset(expert_file), PolicyTrainConfig(epochs=1, batch_size=4),
                      TINY, str(tmp_path / "p.pt"),
                      log=lambda _: inside.append(float(tiny * 1.0)))  # fmt: skip
    assert inside == [0.0]


def _scene(obstacle: bool, seed: int = 3):
    env = PileEnv(EnvConfig(num_objects=8))
    scene = sample_scene("gather", np.random.default_rng(seed), env.grid, obstacle)
    obs, info = env.reset(seed=seed, options=scene)
    env.close()
    return Observation(obs, info["object_poses"]), Task.from_info("gather", info, env.grid)


@pytest.mark.parametrize("obstacle", [False, True])
def test_policy_pushes_keep_the_expert_constraints(checkpoint, model, obstacle):
    cfg = config_for_model(model, planner="transporter", policy_checkpoint=checkpoint)
    planner = make_planner("transporter", model, cfg)
    assert isinstance(planner, TransporterPlanner)
    obs, task = _scene(obstacle)
    plan = planner.plan(obs, task, cfg, seed=0)
    again = planner.plan(obs, task, cfg, seed=5)
    torch.testing.assert_close(plan.waypoints, again.waypoints)  # deterministic
    w = plan.waypoints.numpy().astype(np.float64)
    g, m = task.grid, planning_margin(model, cfg)
    assert plan.feasible
    assert (w[:, 0] >= g.x_min + m - 1e-6).all() and (w[:, 0] <= g.x_max - m + 1e-6).all()
    assert (w[:, 1] >= g.y_min + m - 1e-6).all() and (w[:, 1] <= g.y_max - m + 1e-6).all()
    step = np.hypot(*np.diff(w[:, :2], axis=0).T)
    lo, hi = cfg.spacing_range
    assert (step >= lo - 1e-6).all() and (step <= hi + 1e-6).all()
    heading = np.arctan2(*np.diff(w[:, :2], axis=0).T[::-1])
    assert np.allclose(np.cos(w[:-1, 2] - heading), 1.0, atol=1e-5)
    expert = ExpertPlanner(model.pusher_length, model.pusher_thickness)
    if task.obstacle_mask is not None:
        X, Y = (a.numpy() for a in g.pixel_centers(torch.float64))
        o = task.obstacle_mask.numpy()
        pixels = np.stack([X[o], Y[o]], 1)
        assert not expert.blade_hits(expert.swept(w), pixels, expert.clearance).any()
    proposals = planner.proposals(obs, task, cfg, 4)
    assert proposals.shape[1:] == (2, 2) and 1 <= len(proposals) <= 4
    # a task it never saw: split, the two zones in its goal channel
    split = planner.plan(obs, Task("split", g, [*task.goals, _other_goal(task)]), cfg)
    assert split.waypoints.shape[1] == 3
    with pytest.raises(ValueError, match="gather, split only"):
        planner.plan(obs, Task("spread", g, []), cfg)


def test_where_the_best_pushes_fail_the_checks_the_scored_set_widens(
    checkpoint, model, monkeypatch
):
    """The policy executes its best push among those that pass: where every push of the
    first starts × ends fails (a straight push across an obstacle), more are scored."""
    import dataclasses

    from nfd_taichi.policies.transporter import WIDENING

    cfg = config_for_model(model, planner="transporter", policy_checkpoint=checkpoint)
    planner = dataclasses.replace(make_planner("transporter", model, cfg), starts=1, ends=2)
    obs, task = _scene(False)
    first, _ = planner.candidates(obs, task, cfg)
    blocked = {(*s.tolist(), *e.tolist()) for _, s, e in first}
    real = TransporterPlanner._straight

    def checks(self, scene, start, end, cfg):
        if (*start.tolist(), *end.tolist()) in blocked:
            return None
        return real(self, scene, start, end, cfg)

    monkeypatch.setattr(TransporterPlanner, "_straight", checks)
    plan = planner.plan(obs, task, cfg)
    assert plan.feasible
    wider, scene = planner.candidates(obs, task, cfg, WIDENING[1], 2 * WIDENING[1])
    best = next(p for _, s, e in wider if (p := checks(planner, scene, s, e, cfg)) is not None)
    torch.testing.assert_close(plan.waypoints, torch.as_tensor(best[1], dtype=torch.float32))
    # nothing passes anywhere: the fallback push, marked infeasible
    monkeypatch.setattr(TransporterPlanner, "_straight", lambda *a: None)
    assert not planner.plan(obs, task, cfg).feasible


def _other_goal(task):
    cx, cy = task.grid.center
    c = task.goals[0]["center"]
    far = (2 * cx - c[0], 2 * cy - c[1])
    return {"center": far, "half_size": task.goals[0]["half_size"]}


def test_seeded_search_keeps_its_budget_and_keys(checkpoint, model):
    obs, task = _scene(False)
    cfg = config_for_model(model, planner="opt", samples=8, refine=2, iters=1)
    g = torch.Generator().manual_seed(0)
    margin = planning_margin(model, cfg)
    draws = initial_controls(torch.as_tensor(obs.field), task, cfg, model, margin, g)
    p = torch.tensor([[[0.45, -0.05], [0.6, -0.05]], [[0.4, 0.0], [0.4, 0.15]]])
    out = seeded(draws, p, task, cfg, margin)
    assert out.shape == draws.shape
    torch.testing.assert_close(out[:-2], draws[:-2])
    torch.testing.assert_close(out[-2:], p)
    short, long_ = proposal_groups(
        torch.tensor([[[0.4, 0.0], [0.45, 0.0]]]), [cfg, cfg.short_group()]
    )[::-1]
    assert len(short) == 1 and len(long_) == 0
    # no init: the planner and the key are those of before
    plain = ModelPlanner(model).plan(obs, task, cfg, seed=1)
    torch.testing.assert_close(plain.waypoints, plan_push(model, obs.field, task, cfg, 1).waypoints)
    assert run_key("test", "gather", "opt", cfg, 0) == (
        "test/gather/opt/s8r2i1p9c32m4+short4+edge0.008/trial0"
    )
    seeded_cfg = config_for_model(
        model, planner="opt", samples=8, refine=2, iters=1, init="transporter",
        init_proposals=4, policy_checkpoint=checkpoint,
    )  # fmt: skip
    key = run_key("test", "gather", "opt", seeded_cfg, 0)
    assert "+inittransporter4tp" in key and key != run_key("test", "gather", "opt", cfg, 0)
    assert "4 draws from transporter" in budget_label("opt", seeded_cfg)
    policy_cfg = config_for_model(model, planner="transporter", policy_checkpoint=checkpoint)
    label = budget_label("transporter", policy_cfg)
    assert label.startswith("no search") and ", policy " in label and "none" not in label
    planner = make_planner("opt", model, seeded_cfg)
    assert planner.init is not None
    plan = planner.plan(obs, task, seeded_cfg, seed=1)
    assert plan.waypoints.shape[1] == 3 and plan.initial_cost is not None


def test_compute_benchmark_times_seeded_against_unseeded_search(checkpoint, capsys):
    from nfd_taichi.benchmarks import models
    from nfd_taichi.cli import benchmark

    result = models.run(quick=True, policy_checkpoint=checkpoint)
    by = {(r["model"], r["planner"]): r for r in result["rows"]}
    for p in ("opt", "curve"):
        seeded, plain = by[(models.SEEDED, p)], by[("NFD (shipped)", p)]
        assert seeded["time_vs_shipped_nfd"] == pytest.approx(
            seeded["median_s"] / plain["median_s"]
        )
        assert (
            seeded["label"].endswith("seeded by the policy") and seeded["params"] == plain["params"]
        )
    assert ("DPI", "opt") in by and "seeded by the policy" in models.report_body(result)
    step = result["policy_step"]
    assert step["batch"] == 4 and step["kept_s"] > 0 and step["flushed_s"] > 0
    assert "denormals kept" in models.report_body(result)
    missing = ["--only", "models", "--quick", "--policy-checkpoint", "no/such/policy.pt"]
    assert benchmark.main(missing) == 2
    assert benchmark.main(["--only", "kernels", "--policy-checkpoint", checkpoint]) == 2
    assert "add --only models" in capsys.readouterr().err


def test_one_trial_of_each_from_the_command_line(checkpoint, tmp_path):
    from nfd_taichi.cli import evaluate, plan

    small = ["--pushes", "1", "--num-objects", "6", "--policy-checkpoint", checkpoint]
    out = tmp_path / "p"
    assert plan.main([*small, "--planner", "transporter", "--out", str(out)]) == 0
    (episode,) = json.loads((out / "episodes.json").read_text())["episodes"]
    assert episode["planner"]["planner"] == "transporter" and len(episode["pushes"]) == 1
    assert (
        plan.main([*small, "--planner", "transporter", "--task", "spread", "--out", str(out)]) == 2
    )
    argv = ["rollout", "--split", "dev", "--trials", "1", "--settings", "gather", "--planners"]
    argv += ["opt,transporter", "--samples", "4", "--refine", "1", "--iters", "1"]
    argv += ["--short-points", "0", "--init", "transporter", "--init-proposals", "2"]
    assert evaluate.main([*argv, *small, "--out", str(tmp_path / "r")]) == 0
    trials = [json.loads(line) for line in (tmp_path / "r" / "trials.jsonl").open()]
    keys = sorted(t["key"] for t in trials)
    assert len(keys) == 2 and "+inittransporter2tp" in keys[0] and "/transporter/p9+tp" in keys[1]
    report = tmp_path / "t4"
    argv = ["summarize", str(tmp_path / "r"), "--report", str(report), "--policies", checkpoint]
    assert evaluate.main(argv) == 0
    (cost,) = json.loads(report.with_suffix(".json").read_text())["policies"]
    _, record = load_policy(checkpoint)
    assert cost["train_pushes"] == record["train_pushes"] and cost["epochs"] == len(
        record["history"]
    )
    assert "what they cost" in report.with_suffix(".md").read_text()
    # spread (no goal for the policy) with init is refused before anything runs
    bad = ["rollout", "--trials", "1", "--settings", "spread", "--other-planners", "opt"]
    bad += ["--init", "transporter", *small, "--out", str(tmp_path / "bad")]
    assert evaluate.main(bad) == 2
    missing = ["rollout", "--trials", "1", "--settings", "gather", "--planners", "transporter"]
    missing += ["--policy-checkpoint", str(tmp_path / "none.pt"), "--out", str(tmp_path / "bad")]
    assert evaluate.main(missing) == 2
    assert not (tmp_path / "bad").exists()
