"""The generators of the paper's figures: the trajectory-optimisation trace, the toy example's
scene and shallow FCN, and the closed-loop strips (Fig. 6), each on a small budget."""

import numpy as np
import pytest
import torch

from nfd_taichi.analysis import toy
from nfd_taichi.cli.evaluate import main as evaluate_main

SMALL = dict(samples=8, refine=8, iters=3, short_points=0)


def _png(path) -> bool:
    return path.is_file() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_trace_follows_every_adam_step_and_leaves_the_plan_as_it_was(model, tmp_path):
    from nfd_taichi.evaluation.optimisation_figure import (
        optimisation_traces,
        save_optimisation_figure,
    )
    from nfd_taichi.planning import plan_push

    (t,) = optimisation_traces(model, cases=(("gather+obstacle", "curve"),), **SMALL)
    trace, plan = t["trace"], t["plan"]
    assert [e["step"] for e in trace] == list(range(SMALL["iters"] + 1))
    for e in trace:
        assert e["controls"].shape[:2] == (SMALL["refine"], 1) and e["controls"].shape[-1] == 2
        assert e["costs"].shape == e["keys"].shape == (SMALL["refine"],)
    # Adam moves the draws, and the chosen push is no worse than any traced draw's last step
    assert not torch.equal(trace[0]["controls"], trace[-1]["controls"])
    assert plan.predicted_cost <= float(trace[-1]["costs"][trace[-1]["keys"].argmin()]) + 1e-6
    # tracing only watches: the same search without it plans the same push
    from nfd_taichi.planning import Task

    task = Task("gather", model.grid, t["goals"], t["obstacle"])
    again = plan_push(model, t["field"], task, t["cfg"], seed=t["seed"] * 1000)
    assert torch.equal(again.waypoints, plan.waypoints)
    save_optimisation_figure([t], model.grid, tmp_path / "opt.png")
    assert _png(tmp_path / "opt.png")


def test_the_toy_bar_carries_what_it_meets_one_pixel_ahead():
    rng = np.random.default_rng(3)
    for _ in range(20):
        fields, bars = toy.toy_episode(rng)
        assert fields.shape == bars.shape == (toy.STEPS + 1, *toy.SHAPE)
        for t in range(toy.STEPS):
            row = int(np.nonzero(bars[t + 1].any(0))[0][0])  # the row the bar enters
            assert np.array_equal(np.nonzero(bars[t].any(0))[0], [row - 1])
            assert not (fields[t + 1] * bars[t + 1]).any()  # nothing left under the bar
            cols = bars[t + 1].any(1)
            assert np.array_equal(fields[t + 1][~cols], fields[t][~cols])  # beside: still
            before, after = fields[t][cols], fields[t + 1][cols]
            # under the bar: what the new row held is one pixel ahead; the rest stays
            ahead = np.maximum(before[:, row], before[:, row + 1])
            assert np.array_equal(after[:, row + 1], ahead)
            keep = np.r_[0:row, row + 2 : toy.SHAPE[1]]
            assert np.array_equal(after[:, keep], before[:, keep])


def test_a_particle_ahead_of_the_bar_rides_with_it():
    fields, bars = toy.toy_episode(np.random.default_rng(0), steps=4)
    row0 = int(np.nonzero(bars[0].any(0))[0][0])
    cols = np.nonzero(bars[0].any(1))[0]
    ahead = [i for i in cols if fields[0][i, row0 + 1]]
    assert ahead  # this seed has one
    for i in ahead:
        for t in range(1, 5):
            assert fields[t][i, row0 + 1 + t] == 1.0  # pushed one pixel a step


def test_the_shallow_fcn_learns_the_toy_scene(tmp_path):
    result = toy.train_toy_fcn(train_episodes=120, test_episodes=10, iters=200, restarts=2)
    # far better than "nothing moves" on held-out transitions, and stable when rolled out
    assert result.one_step_mse < 0.1 * result.unchanged_mse
    assert result.rollout_mse < 0.5 * result.unchanged_mse
    toy.save_toy_figure(result, tmp_path / "toy.png")
    assert _png(tmp_path / "toy.png")


def test_the_strips_show_the_start_and_every_executed_push(model, tmp_path):
    from nfd_taichi.evaluation.rollout_strips import (
        after_push_frames,
        save_rollout_strips,
        strip_episodes,
    )

    (rec,) = strip_episodes(model, cases=(("gather", "opt"),), pushes=2, **SMALL)
    executed = [p for p in rec["pushes"] if not p.get("stay")]
    frames = after_push_frames(rec)
    assert len(frames) == len(executed) + 1 and frames[0].shape == model.grid.shape
    save_rollout_strips([rec], model.grid, tmp_path / "strip.png")
    assert _png(tmp_path / "strip.png")
    with pytest.raises(ValueError, match="no frames"):
        after_push_frames({k: v for k, v in rec.items() if k != "frames"})


def test_figures_refuses_one_path_for_two_figures_and_a_missing_recording(tmp_path, capsys):
    out = str(tmp_path / "f.png")
    assert evaluate_main(["figures", "--toy", "--rollouts", "--figure-out", out]) == 2
    assert "--figure-out names one figure" in capsys.readouterr().err
    assert evaluate_main(["figures", "--prediction", str(tmp_path / "none.h5")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
