"""The closed loop's own judgement, in the real pybullet scene: predicted against realised
gains, declining to push, stopping at success, and not repeating a push that failed."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from nfd_taichi.evaluation.episode import run_episode
from nfd_taichi.planning import Plan, Task, config_for_model, plan_push
from nfd_taichi.planning.search import AVOID_RADIUS, _near_failed
from nfd_taichi.sim.env import EnvConfig, PileEnv


@pytest.fixture
def env():
    e = PileEnv(EnvConfig(num_objects=12))
    yield e
    e.close()


def test_each_push_records_its_predicted_and_realised_gain(env, model):
    cfg = config_for_model(model, planner="opt", samples=16, refine=4, iters=2, seed=0)
    rec = run_episode(env, model, "gather", cfg, seed=11, pushes=2)
    for p in rec["pushes"]:
        assert p["predicted_gain"] > 0  # the chosen push was predicted to help
        # realised: the still-field plan cost before less the one after, on observed fields
        assert np.isfinite(p["realised_gain"]) and p["realised_gain"] != p["predicted_gain"]
    # the first push of a 12-cube pile moves mass toward the goal in reality too
    assert rec["pushes"][0]["realised_gain"] > 0
    assert rec["pushes"][0]["moved_mass"] > 0  # it moved mass in the true field
    for p in rec["pushes"]:  # what moved as the blade lifted: a little, at the training friction
        assert 0 <= p["settled_mass"] < 0.5 * p["moved_mass"]


def test_a_planner_that_predicts_no_gain_stays_and_the_loop_stops(env, model):
    cfg = config_for_model(model, planner="rs", samples=8, seed=0, min_gain=1e9)
    rec = run_episode(env, model, "gather", cfg, seed=11, pushes=3)
    assert rec["stopped"] == {"push": 0, "why": "stay"}
    (push,) = rec["pushes"]
    assert push["stay"] and push["success"] == rec["initial"]["success"]
    assert push["normalized_cost"] == 1.0 and "reached" not in push  # nothing executed
    # the field is as it was: no push reached the table
    assert np.allclose(rec["final_object_poses"], rec["initial"]["object_poses"], atol=1e-6)


GOAL = {"center": (0.6, 0.1), "half_size": (0.06, 0.06)}


def test_a_given_scene_is_posed_as_given(env, model):
    scene = {"pile_center": (0.42, -0.08), "goals": [GOAL]}
    cfg = config_for_model(model, planner="rs", samples=8, seed=0)
    rec = run_episode(env, model, "gather", cfg, seed=3, pushes=1, scene=scene, keep_frames=True)
    assert rec["scene"] == {**scene, "obstacles": []}
    assert rec["goals"] == [{"center": [0.6, 0.1], "half_size": [0.06, 0.06]}]
    field = torch.as_tensor(rec["frames"][0], dtype=torch.float64)
    X, Y = (a.double() for a in env.grid.pixel_centers())
    centre = np.array([(field * X).sum(), (field * Y).sum()]) / float(field.sum())
    assert np.hypot(*(centre - scene["pile_center"])) < 0.015  # the pile dropped round it


@pytest.mark.parametrize(
    "scene, message",
    [
        ({"pile_center": (0.9, 0.0), "goals": [GOAL]}, "pile centre"),
        ({"pile_center": (0.45, 0.0), "goals": [{**GOAL, "center": (0.68, 0.1)}]}, "goal zone"),
        ({"pile_center": (0.45, 0.0)}, "needs exactly 1 goal"),
        ({"pile_centre": (0.45, 0.0), "goals": [GOAL]}, "unknown keys"),
    ],
)
def test_a_given_scene_off_the_table_is_refused(env, model, scene, message):
    cfg = config_for_model(model, planner="rs", samples=8, seed=0)
    with pytest.raises(ValueError, match=message):
        run_episode(env, model, "gather", cfg, seed=3, pushes=1, scene=scene)


def test_a_given_scene_is_not_also_sampled(env, model):
    cfg = config_for_model(model, planner="rs", samples=8, seed=0)
    scene = {"pile_center": (0.45, 0.0), "goals": [GOAL]}
    with pytest.raises(ValueError, match="a given scene fixes"):
        run_episode(env, model, "gather", cfg, seed=3, scene=scene, obstacle=True)


class _Scripted:
    """A planner that executes the given pushes in turn and records what it was told to
    avoid (the loop's memory of failed pushes)."""

    tasks = ("gather",)

    def __init__(self, pushes, predicted_cost):
        self.pushes, self.predicted_cost, self.avoided = pushes, predicted_cost, []

    def plan(self, obs, task, cfg, seed=None):
        self.avoided.append(None if obs.avoid is None else obs.avoid.copy())
        w = self.pushes[min(len(self.avoided) - 1, len(self.pushes) - 1)]
        return Plan(w, w[[0, -1], :2], predicted_cost=self.predicted_cost, initial_cost=None)


def test_a_push_that_moved_nothing_is_avoided_while_the_field_is_unchanged(env, model):
    # a push along the far side of the table, nowhere near the pile: nothing moves, while
    # the planner claimed a large gain (a cost far below the field's own)
    t = torch.linspace(0, 1, 9)[:, None]
    far = torch.cat([torch.full_like(t, 0.32), -0.15 + 0.1 * t, torch.zeros_like(t)], 1)
    planner = _Scripted([far], predicted_cost=-1e4)
    cfg = config_for_model(model, planner="opt", seed=0)
    rec = run_episode(env, model, "gather", cfg, seed=11, pushes=3, planner=planner)
    first = rec["pushes"][0]
    assert first["predicted_gain"] > 1e3
    assert abs(first["realised_gain"]) < 0.01 * first["predicted_gain"]
    assert planner.avoided[0] is None
    np.testing.assert_allclose(planner.avoided[1], far[[0, -1], :2][None].numpy(), atol=1e-6)
    # failed again on a field that barely changed: still avoided, remembered once
    np.testing.assert_allclose(planner.avoided[2], planner.avoided[1])


def test_the_search_chooses_a_push_near_a_failed_one_last(model):
    from nfd_taichi import Grid

    grid = Grid()
    s = grid.disk_mask((0.45, -0.06), 0.03).float() * 0.8
    task = Task("gather", grid, [{"center": (0.58, 0.08), "half_size": (0.06, 0.06)}])
    cfg = config_for_model(model, planner="rs", samples=32, seed=0)
    plan = plan_push(model, s, task, cfg, seed=1)
    ends = plan.waypoints[[0, -1], :2].numpy()[None]
    again = plan_push(model, s, task, cfg, seed=1, avoid=ends)
    assert not _near_failed(again.waypoints[None], torch.as_tensor(ends))[0]
    assert again.predicted_cost >= plan.predicted_cost  # the best draw is the one avoided
    d = np.hypot(*(again.waypoints[[0, -1], :2].numpy() - ends[0]).T)
    assert (d >= AVOID_RADIUS).any()


def test_the_loop_stops_at_success_unless_told_to_go_on(model):
    env = PileEnv(EnvConfig(num_objects=1))  # one cube: the scripted expert finishes fast
    try:
        cfg = replace(config_for_model(model, planner="expert", seed=0))
        rec = run_episode(env, model, "gather", cfg, seed=5, pushes=6)
        on = run_episode(env, model, "gather", cfg, seed=5, pushes=6, stop_at_success=False)
    finally:
        env.close()
    k = rec["stopped"]["push"]
    assert rec["stopped"]["why"] == "success" and rec["pushes"][-1]["success"] == 1.0
    assert len(rec["pushes"]) == k + 1 < 6
    assert len(on["pushes"]) == 6 and "stopped" not in on
    assert all(p["predicted_gain"] is None for p in rec["pushes"])  # the expert predicts nothing


def _push(k, success, cost, predicted=None, realised=None, ends=((0.4, 0.0), (0.5, 0.0))):
    (a, b), (c, d) = ends
    return {"push": k, "success": success, "cost": cost, "predicted_gain": predicted,
            "realised_gain": realised, "waypoints": [[a, b, 0.0], [c, d, 0.0]]}  # fmt: skip


def test_optimism_statistics_on_hand_made_records():
    from nfd_taichi.evaluation.optimism import (
        gain_stats,
        lost_after_full,
        padded_success,
        repeats_null_push,
        settled_share,
    )

    far = ((0.3, 0.1), (0.3, 0.2))
    a = {"initial": {"cost": 100.0}, "push_budget": 4, "stopped": {"push": 1, "why": "success"},
         "pushes": [_push(0, 0.5, 60.0, 50.0, 40.0), _push(1, 1.0, 20.0, 30.0, 40.0)]}  # fmt: skip
    b = {"initial": {"cost": 100.0}, "push_budget": 4,
         "pushes": [_push(0, 1.0, 10.0, 100.0, 90.0), _push(1, 0.9, 10.05, 20.0, 0.0, far),
                    _push(2, 0.94, 10.0, 20.0, 5.0, far), _push(3, 0.96, 9.0, 5.0, 1.0)]}  # fmt: skip
    g = gain_stats([a, b])
    assert g["pushes"] == 6 and g["total_predicted"] == 225.0 and g["total_realised"] == 176.0
    assert g["realised_share"] == pytest.approx(176 / 225)
    assert g["under_half"] == 3  # 0 < ½·20, 5 < ½·20, 1 < ½·5; 40 ≥ ½·30 is not
    assert g["mean_predicted"] == pytest.approx(37.5)
    assert not lost_after_full(a) and lost_after_full(b)  # 1.0 → 0.9: lost 0.1 > 0.05
    # b's push 1 moved the cost by 0.05 (< 0.2 % of 100) and push 2 repeats it
    assert repeats_null_push(b) and not repeats_null_push(a)

    # where a push records the mass it moved, that decides: mass moved inside the goal
    # changes no evaluation cost but is not "nothing"
    def with_moved(*mass):
        return {
            **b,
            "pushes": [dict(p, moved_mass=m) for p, m in zip(b["pushes"], mass, strict=True)],
        }

    assert not repeats_null_push(with_moved(90, 6, 0, 3))
    assert repeats_null_push(with_moved(90, 0.4, 0, 3))
    assert settled_share([a, b]) is None  # no push records what moved after the blade stopped
    settled = {"pushes": [dict(p, moved_mass=10.0, settled_mass=s) for p, s in
                          zip(b["pushes"], (1.0, 0.0, 3.0, 0.0), strict=True)]}  # fmt: skip
    assert settled_share([settled]) == pytest.approx(4.0 / 40.0)
    by_push = padded_success([a, b])  # a stopped at success: its 1.0 carried on
    np.testing.assert_allclose(by_push, [[0.5, 1.0, 1.0, 1.0], [1.0, 0.9, 0.94, 0.96]])
    assert gain_stats([{"pushes": [_push(0, 0.1, 1.0)]}]) is None  # a planner without predictions


def test_a_loop_replayed_at_a_stay_threshold_is_the_loop_run_with_it(env, model):
    from nfd_taichi.evaluation.optimism import stayed_at
    from nfd_taichi.evaluation.rollout_config import budget_label, run_key

    def trial(min_gain):
        cfg = config_for_model(model, planner="rs", samples=8, seed=0, min_gain=min_gain)
        rec = run_episode(env, model, "gather", cfg, seed=11, pushes=3, stop_at_success=False)
        rec.update(split="dev", setting="gather", planner_name="rs", trial=0, scene_options={},
                   budget=budget_label("rs", cfg), key=run_key("dev", "gather", "rs", cfg, 0))  # fmt: skip
        return rec

    recorded = trial(0.0)
    gains = [p["predicted_gain"] for p in recorded["pushes"]]
    assert len(gains) == 3 and all(g > 0 for g in gains)
    threshold = sorted(gains)[1]  # stays at the first push predicted to gain no more
    run = trial(threshold)
    replay = stayed_at(recorded, threshold)
    assert replay["key"] == run["key"] != recorded["key"] and replay["budget"] == run["budget"]
    assert replay["stopped"] == run["stopped"] == {"push": replay["stopped"]["push"], "why": "stay"}
    assert len(replay["pushes"]) == len(run["pushes"]) < 3
    for a, b in zip(replay["pushes"], run["pushes"], strict=True):
        for k in ("stay", "success", "cost", "predicted_cost"):
            assert a.get(k) == pytest.approx(b.get(k)), k
        np.testing.assert_allclose(a["waypoints"], b["waypoints"])
    assert replay["final_object_poses"] is None  # what the objects did then is not recorded
    assert stayed_at(recorded, 0.0)["pushes"] == recorded["pushes"]  # nothing below every gain
    assert stayed_at(run, 0.0) is None  # a lower threshold than it was run with
    assert stayed_at({**recorded, "planner": {**recorded["planner"], "horizon": 2}}, 5.0) is None
