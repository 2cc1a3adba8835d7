"""Multi-push lookahead: the horizon of one is the one-push planner, pushes chain through the
rollouts, and the joint objective's gradient is the finite differences'."""

import base64
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from nfd_taichi.grid import Grid
from nfd_taichi.models import load_model
from nfd_taichi.planning import PlannerConfig, Task, Weights, config_for_model, plan_push
from nfd_taichi.scene import obstacle_mask

GRID = Grid()
PLANS = Path(__file__).parent / "data" / "single_push_plans.json"


def _fixture_scenes():
    data = json.loads(PLANS.read_text())
    scenes = []
    for sc in data["scenes"]:
        field_ = np.frombuffer(base64.b64decode(sc["field_float32_b64"]), np.float32)
        mask = obstacle_mask(sc["obstacles"], GRID) if sc["obstacles"] else None
        task = Task(sc["kind"], GRID, sc["goals"], mask, Weights(spread_side_weight=0.0))
        scenes.append((field_.reshape(GRID.shape).copy(), task))
    return data, scenes


def test_a_horizon_of_one_gives_the_recorded_one_push_plans(model):
    """The plans of the one-push planner on four env scenes (every task, every planner,
    cropped and whole-field rollouts; the paper's objective, spread's side term off),
    recorded by tests/data/make_single_push_plans.py: a horizon of 1 reproduces them."""
    data, scenes = _fixture_scenes()
    for rec in data["plans"]:
        field_, task = scenes[rec["scene"]]
        cfg = config_for_model(model, planner=rec["planner"], crop=rec["crop"], **data["budget"])
        plan = plan_push(model, field_, task, cfg, seed=rec["scene"])
        assert cfg.horizon == 1 and plan.later == []
        expected = torch.tensor(rec["waypoints"], dtype=plan.waypoints.dtype)
        # float32 sums differ in their last digits from one CPU to another: the same plan
        # to a tenth of a millimetre and milliradian, its cost to 1e-5
        torch.testing.assert_close(plan.waypoints, expected, rtol=0, atol=1e-4,
                                   msg=lambda m, r=rec: f"{(r['scene'], r['planner'])}: {m}")  # fmt: skip
        assert plan.predicted_cost == pytest.approx(rec["predicted_cost"], rel=1e-5)


class Carry(torch.nn.Module):
    """A one-object dynamics model with known physics, for scenes where the best sequence
    is known: the field is a Gaussian blob at the object's centre; a step carries the object
    when the blade sweeps over it (to just ahead of the blade, keeping its offset along the
    blade) unless that position lies on the obstacle, where it stops. Forward only."""

    def __init__(self, blocked: torch.Tensor, sigma: float = 0.006):
        super().__init__()
        self.grid, self.blocked, self.sigma = GRID, blocked, sigma
        self.pusher_length, self.pusher_thickness = 0.05, 0.01
        self.training_info = {"waypoint_spacing": 0.03}

    def blob(self, p: torch.Tensor) -> torch.Tensor:  # [B, 2] -> [B, H, W]
        X, Y = self.grid.pixel_centers(p.dtype)
        d2 = (X - p[:, 0, None, None]) ** 2 + (Y - p[:, 1, None, None]) ** 2
        return 0.8 * torch.exp(-d2 / (2 * self.sigma**2))

    def render(self, poses: torch.Tensor) -> torch.Tensor:
        from nfd_taichi.fields.rasterize import render_pusher

        return render_pusher(poses, self.grid, self.pusher_length, self.pusher_thickness)

    def rollout(self, s0, poses, pusher=None, crop=None, crop_margin=0):
        X, Y = self.grid.pixel_centers(s0.dtype)
        m = s0.sum((-2, -1)).clamp(min=1e-9)
        p = torch.stack([(s0 * X).sum((-2, -1)) / m, (s0 * Y).sum((-2, -1)) / m], -1)
        out, half = [], self.pusher_length / 2
        for t in range(poses.shape[1] - 1):
            a, b = poses[:, t], poses[:, t + 1]
            n = torch.stack([a[:, 2].cos(), a[:, 2].sin()], -1)
            side = torch.stack([-n[:, 1], n[:, 0]], -1)
            rel = p - a[:, :2]
            ahead, along = (rel * n).sum(-1), (rel * side).sum(-1)
            reach = (b[:, :2] - a[:, :2]).norm(dim=-1) + 0.01
            swept = (along.abs() <= half) & (ahead >= -0.005) & (ahead <= reach)
            n1 = torch.stack([b[:, 2].cos(), b[:, 2].sin()], -1)
            side1 = torch.stack([-n1[:, 1], n1[:, 0]], -1)
            moved = b[:, :2] + 0.011 * n1 + along[:, None] * side1
            # blocked where any point of the way there lies on the obstacle
            way = p[:, None] + torch.linspace(0, 1, 9)[None, :, None] * (moved - p)[:, None]
            ij = self.grid.world_to_pixel(way).floor().long().clamp(0, self.grid.n - 1)
            free = ~self.blocked[ij[..., 0], ij[..., 1]].any(1)
            p = torch.where((swept & free)[:, None], moved, p)
            out.append(self.blob(p))
        return torch.stack(out, 1)


def _object_in(p: torch.Tensor, goal: dict) -> bool:
    (cx, cy), (hx, hy) = goal["center"], goal["half_size"]
    return abs(float(p[0]) - cx) <= hx and abs(float(p[1]) - cy) <= hy


def test_two_pushes_round_a_rail_that_the_greedy_push_runs_into():
    """An object opposite the goal behind a rail that objects cannot cross (the blade passes
    over it): every single push that gets round the rail's end lands farther from the goal
    (≥ 4.6 cm) than the rail's front (3 cm), so the greedy push runs the object into the rail,
    and from there it stays. Round the end first and then into the goal takes two pushes:
    with a horizon of 2 the object is in the goal after them, with the one-push planner it is
    not."""
    goal = {"center": (0.62, 0.0), "half_size": (0.04, 0.04)}
    model = Carry(GRID.box_mask((0.56, 0.0), (0.01, 0.07)))
    task = Task("gather", GRID, [goal], None, Weights(goal_inset=0.0))
    start = torch.tensor([[0.42, 0.0]])
    X, Y = GRID.pixel_centers()
    for horizon in (1, 2):
        cfg = replace(
            config_for_model(model, planner="rs", samples=512, refine=512, short_points=0),
            crop=None, drift_correction=False, horizon=horizon, seed=1,
        )  # fmt: skip
        field_ = model.blob(start)[0]
        for k in range(2):
            plan = plan_push(model, field_, task, cfg, seed=k)
            assert plan.feasible and len(plan.later) <= horizon - 1
            with torch.no_grad():
                field_ = model.rollout(field_[None], plan.waypoints[None])[0, -1]
            if k == 0 and horizon == 2:  # the first push sets up the second, which is planned
                assert len(plan.later) == 1
        m = field_.sum()
        reached = torch.stack([(field_ * X).sum() / m, (field_ * Y).sum() / m])
        assert _object_in(reached, goal) == (horizon == 2), (horizon, reached)


def test_the_joint_objective_of_two_pushes_has_the_finite_differences_gradient(model):
    """The gradient of a two-push sequence's cost with respect to both pushes' control
    points, through the chained cropped rollouts of the shipped net (float64), matches
    finite differences; the second push starts where the first left the field."""
    from nfd_taichi.planning.config import curve_basis
    from nfd_taichi.planning.search import _evaluate, _pushes, _scene

    net = load_model().double()
    s = GRID.disk_mask((0.45, -0.06), 0.03).to(torch.float64) * 0.8
    goal = {"center": (0.58, 0.08), "half_size": (0.06, 0.06)}
    task = Task("gather", GRID, [goal], GRID.disk_mask((0.5, 0.12), 0.015))
    cfg = config_for_model(
        net, planner="opt", horizon=2, horizon_weight=0.5, num_points=4, short_points=0
    )
    scene = _scene(net, s.float(), task, cfg, cfg.num_points - 1)
    scene.s0, scene.movable = s[None], scene.movable.double()
    basis = curve_basis(cfg)
    x = torch.tensor(
        [[[[0.40, -0.10], [0.48, -0.04]], [[0.44, -0.07], [0.52, 0.0]]]], dtype=torch.float64
    ).requires_grad_(True)

    def cost(x):
        return _evaluate(net, scene, _pushes(basis, x), cfg)[0]

    assert torch.autograd.gradcheck(cost, (x,), eps=1e-6, atol=1e-4, rtol=1e-3)
    # both pushes matter: the gradient reaches the second push's control points too
    (grad,) = torch.autograd.grad(cost(x).sum(), x)
    assert float(grad[0, 1].abs().sum()) > 0 and float(grad[0, 0].abs().sum()) > 0


def test_horizon_options_are_checked():
    with pytest.raises(ValueError, match="horizon"):
        PlannerConfig(horizon=0)
    with pytest.raises(ValueError, match="horizon_weight"):
        PlannerConfig(horizon_weight=-1.0)
    with pytest.raises(ValueError, match="horizon_draws"):
        PlannerConfig(horizon_draws=0)
    assert math.isclose(PlannerConfig().horizon_weight, 0.0) and PlannerConfig().horizon == 1


def test_the_value_term_charges_each_unit_of_mass_the_pushes_it_still_needs():
    """Hand-worked: one pixel of mass 0.5 at a planning distance d from the goal costs
    value_weight × reach (pixels) × ⌈d / reach⌉ more; none inside the goal; spread has no
    distance to count pushes by."""
    goal = {"center": (0.6, 0.0), "half_size": (0.04, 0.04)}
    base = Task("gather", GRID, [goal])
    weights = Weights(value_weight=0.5, value_reach=0.1)
    task = Task("gather", GRID, [goal], weights=weights)
    reach = 0.1 / GRID.resolution  # 16 pixels
    d = base._task_distance
    for i, j in [(10, 32), (40, 32), (50, 32), (60, 60)]:
        s = torch.zeros(GRID.shape, dtype=torch.float64)
        s[i, j] = 0.5
        extra = float(task.terminal_cost(s[None]) - base.terminal_cost(s[None]))
        expected = 0.5 * 0.5 * reach * math.ceil(float(d[i, j]) / reach - 1e-9)
        assert extra == pytest.approx(expected, rel=1e-9, abs=1e-12), (i, j)
    far, near = (10, 32), (50, 32)
    assert math.ceil(float(d[far]) / reach) >= 2 and float(d[near]) < reach  # both bands seen
    # value_free = 1 charges only the pushes after the next: nothing within one push
    beyond = Task("gather", GRID, [goal], weights=Weights(value_weight=0.5, value_reach=0.1,
                                                          value_free=1.0))  # fmt: skip
    for ij in [(10, 32), (40, 32), (50, 32), (60, 60)]:
        s = torch.zeros(GRID.shape, dtype=torch.float64)
        s[ij] = 0.5
        extra = float(beyond.terminal_cost(s[None]) - base.terminal_cost(s[None]))
        expected = 0.5 * 0.5 * reach * max(math.ceil(float(d[ij]) / reach - 1e-9) - 1, 0)
        assert extra == pytest.approx(expected, rel=1e-9, abs=1e-12), ij
    with pytest.raises(ValueError, match="value_free"):
        Weights(value_free=-1.0)
    with pytest.raises(ValueError, match="value_weight"):
        Task("spread", GRID, [], weights=weights)
    with pytest.raises(ValueError, match="value_weight"):
        Weights(value_weight=-1.0)


def test_horizon_and_value_reach_the_rollout_records(tmp_path):
    """``evaluate.py rollout --horizon 2 --weight value_weight=1``: the options are in the
    run key and the record, and the planned second push is stored with the first."""
    import importlib.util

    from nfd_taichi.evaluation.store import read_records

    script = Path(__file__).resolve().parents[1] / "scripts" / "evaluate.py"
    spec = importlib.util.spec_from_file_location("evaluate_script", script)
    evaluate = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(evaluate)
    out = tmp_path / "h2"
    argv = ["rollout", "--split", "dev", "--trials", "1", "--pushes", "1", "--settings", "gather",
            "--planners", "opt", "--samples", "8", "--refine", "4", "--iters", "1",
            "--num-objects", "6", "--horizon", "2", "--weight", "value_weight=1",
            "--out", str(out)]  # fmt: skip
    assert evaluate.main(argv) == 0
    (rec,) = read_records(out / "trials.jsonl")
    assert "+h2" in rec["key"] and "+value_weight=1" in rec["key"]
    assert rec["planner"]["horizon"] == 2 and rec["weights"]["value_weight"] == 1.0
    (push,) = rec["pushes"]
    assert len(push["later"]) <= 1 and all(np.isfinite(w).all() for w in push["later"])
    bad = ["rollout", "--trials", "1", "--horizon", "0", "--out", str(tmp_path / "bad")]
    with pytest.raises(SystemExit) as e:
        evaluate.main(bad)
    assert e.value.code == 2 and not (tmp_path / "bad").exists()


def test_record_filters_pick_rows_by_dotted_fields_with_defaults_for_newer_fields():
    from nfd_taichi.evaluation.store import record_filter

    old = {"setting": "far", "planner": {"planner": "opt"}, "weights": {}}  # before horizons
    new = {"setting": "far", "planner": {"planner": "opt", "horizon": 2}, "weights": {}}
    gather = {"setting": "gather", "planner": {"planner": "rs", "horizon": 1}, "weights": {}}
    one = record_filter(["planner.horizon=1"])
    assert [one(r) for r in (old, new, gather)] == [True, False, True]
    both = record_filter(["setting=far|gather", "planner.planner=opt"])
    assert [both(r) for r in (old, new, gather)] == [True, True, False]
    assert record_filter(["weights.value_weight=0"])(old)  # the default, 0.0, as a number
    # spread's side term, on by default, is off in a record that predates it, and read
    # from side_weight in one that carries it there
    assert record_filter(["weights.spread_side_weight=0"])(old)
    carried = {**old, "weights": {"side_weight": 0.1}}
    assert record_filter(["weights.spread_side_weight=0.1"])(carried)
    assert not record_filter(["nope.deeper=1"])(old)
    with pytest.raises(ValueError, match="FIELD=VALUE"):
        record_filter(["setting"])
