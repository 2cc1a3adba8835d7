"""Every dynamics model the planners score conforms to one protocol: the same search plans
through each on the same observation, within the push shape its config allows, the same
plan for the same seed."""

import numpy as np
import pytest
import torch

from nfd_taichi.evaluation.episode import env_for_model, run_episode
from nfd_taichi.models import DPIModel, DVFModel
from nfd_taichi.planning import Task, config_for_model
from nfd_taichi.planning.trajectory import path_length
from nfd_taichi.policies import Observation, make_planner
from nfd_taichi.scene import sample_scene
from nfd_taichi.sim.bodies import footprint_radius


@pytest.fixture(scope="module")
def observed(model):
    """The first observation of a real pybullet gather scene with an obstacle."""
    env = env_for_model(model)
    try:
        scene = sample_scene("gather", np.random.default_rng(7), env.grid, True)
        field, info = env.reset(seed=7, options=scene)
        radius = footprint_radius(env.config.objects, env.config.object_size)
        view = Observation(field, info["object_poses"], radius, env.config.objects)
        return view, Task.from_info("gather", info, env.grid)
    finally:
        env.close()


def _baselines(model):
    torch.manual_seed(0)
    out = {"dvf": DVFModel(model.grid, "vector", 4, 16), "dvf_improved": DVFModel(model.grid, "field", 4, 16),
           "dpi": DPIModel(model.grid)}  # fmt: skip
    for m in out.values():
        m.training_info = dict(model.training_info)  # the shipped model's 3 cm steps
        m.eval().requires_grad_(False)
    return {"nfd": model, **out}


# the hard OC has no gradient: RS only (oc-opt, its soft form, is tested in test_oc.py)
CASES = [(m, s) for m in ("nfd", "dvf", "dvf_improved", "dpi") for s in ("rs", "opt")]


@pytest.mark.parametrize(("name", "search"), [*CASES, ("oc-rs", "rs")])
def test_every_model_plans_through_the_same_search(model, observed, name, search):
    view, task = observed
    if name == "oc-rs":
        planner_name, m = "oc-rs", model
    else:
        planner_name, m = search, _baselines(model)[name]
    cfg = config_for_model(m, planner=planner_name, samples=8, refine=4, iters=2)
    planner = make_planner(planner_name, m, cfg)
    a, b = (planner.plan(view, task, cfg, seed=3) for _ in range(2))
    assert torch.equal(a.waypoints, b.waypoints)  # the same plan for the same seed
    w = a.waypoints
    g = task.grid
    assert (w[:, 0] >= g.x_min).all() and (w[:, 0] <= g.x_max).all()
    assert (w[:, 1] >= g.y_min).all() and (w[:, 1] <= g.y_max).all()
    lo, hi = cfg.min_length, cfg.max_length
    short = cfg.short_group()
    if short is not None and len(w) == short.num_points:
        lo, hi = short.min_length, short.max_length
    assert lo * 0.99 <= float(path_length(w[None, :, :2])[0]) <= hi * 1.01
    assert np.isfinite(a.predicted_cost)


PAIRS = [("nfd", "curve"), *CASES, ("oc", "oc-rs"), ("oc", "oc-opt")]


@pytest.mark.parametrize(("name", "planner_name"), PAIRS)
def test_every_planner_and_model_pair_runs_one_closed_loop_trial(model, name, planner_name):
    """One push of the real pybullet scene for each planner × model pair of the tables, on a
    tiny budget (untrained baselines: the wiring, not the skill): the record names the
    search and holds a finite prediction and a cost measured in the sim."""
    m = model if name == "oc" else _baselines(model)[name]
    # min_gain None: an untrained model may predict no gain, and this is about the wiring
    cfg = config_for_model(m, planner=planner_name, samples=8, refine=4, iters=2, min_gain=None)
    env = env_for_model(m)
    try:
        rec = run_episode(env, m, "gather", cfg, seed=5, pushes=1)
    finally:
        env.close()
    (push,) = rec["pushes"]
    assert rec["planner"]["planner"] == planner_name
    assert push["feasible"] and np.isfinite(push["predicted_cost"])
    assert 0.0 <= push["normalized_cost"] and np.isfinite(push["normalized_cost"])
    assert len(rec["final_object_poses"]) == env.config.num_objects
