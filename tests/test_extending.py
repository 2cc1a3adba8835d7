"""docs/extending.md's examples run as written: a model of one's own planned by the search, a
task cost of one's own planned, a planner of one's own run by the closed loop."""

from pathlib import Path

import numpy as np
import pytest
import torch

from nfd_taichi.planning import Task

DOC = Path(__file__).resolve().parents[1] / "docs" / "extending.md"


@pytest.fixture(scope="module")
def blocks(python_blocks) -> list[str]:
    found = python_blocks(DOC)
    assert len(found) == 3  # a block added to the guide needs its test here
    return found


def _run(code: str) -> dict:
    scope: dict = {"__name__": "extending"}
    exec(compile(code, str(DOC), "exec"), scope)
    return scope


def test_a_model_of_ones_own_is_planned_by_the_search(blocks):
    scope = _run(blocks[0])
    plan, cfg = scope["plan"], scope["cfg"]
    assert cfg.crop is None and not cfg.drift_correction  # no windows, no drift: whole fields
    assert tuple(plan.waypoints.shape) in ((cfg.num_points, 3), (cfg.short_points, 3))
    assert torch.isfinite(plan.waypoints).all() and np.isfinite(plan.predicted_cost)
    assert len(plan.history) == cfg.iters  # refined by Adam through the model
    grid = scope["grid"]
    assert grid.contains(plan.waypoints[:, :2]).all()


def test_a_task_cost_of_ones_own_is_planned(blocks):
    scope = _run(blocks[1])
    task, s0, s_pred = scope["task"], scope["s0"], scope["s_pred"]
    assert float(task.terminal_cost(s_pred)) < float(task.terminal_cost(s0))
    # the added term counts: the pile starts in the edge band and the push moves mass out of it
    edge = task.edge_mask(s0)
    assert float((s0 * edge).sum()) > 0
    assert float((s_pred * edge).sum()) < float((s0 * edge).sum())
    assert float(task.terminal_cost(s0)) > float(Task.terminal_cost(task, s0))


def test_a_planner_of_ones_own_runs_in_the_closed_loop(blocks):
    scope = _run(blocks[2])
    records, row = scope["records"], scope["row"]
    assert [r["seed"] for r in records] == [2000, 2001]  # the test split's first scenes
    for r in records:
        (push,) = r["pushes"]
        assert len(push["waypoints"]) == 9 and push["predicted_gain"] is None
        assert not push.get("stay") and push["normalized_cost"] < 1.0  # it moved the pile
    assert row["trials"] == 2 and row["planner"] == "centroid"
