import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.ndimage import distance_transform_edt

from nfd_taichi.fields.costs import goal_distance_pixels
from nfd_taichi.grid import Grid
from nfd_taichi.models import NFDModel, load_model
from nfd_taichi.models.checkpoint import CHECKPOINT_DIR
from nfd_taichi.planning import (
    PlannerConfig,
    Task,
    Weights,
    config_for_model,
    plan_push,
    predicted_cost,
)
from nfd_taichi.planning.config import curve_basis
from nfd_taichi.planning.sampling import FEASIBLE_OVERLAP, initial_controls
from nfd_taichi.planning.trajectory import path_length
from nfd_taichi.scene import check_goal, sample_scene

GRID = Grid()
GOAL = {"center": (0.58, 0.08), "half_size": (0.06, 0.06)}


def blob(center=(0.45, -0.06), radius=0.03) -> torch.Tensor:
    return GRID.disk_mask(center, radius).float() * 0.8


# ---- tasks --------------------------------------------------------------------------------


def test_gather_plan_cost_matches_scipy_reference():
    rng = np.random.default_rng(0)
    s = torch.from_numpy(rng.uniform(0, 1, size=(3, 4, 64, 64)))
    r = torch.from_numpy(rng.uniform(0, 1, size=(3, 5, 64, 64)))
    obstacle = GRID.disk_mask((0.5, 0.0), 0.03)
    # the paper's straight-line EDF (the geodesic one is checked against Dijkstra elsewhere)
    task = Task("gather", GRID, [GOAL], obstacle, Weights(geodesic=False))
    goal = GRID.box_mask(GOAL["center"], GOAL["half_size"]).numpy()
    edf = distance_transform_edt(~goal)
    # the planner scores s_T against the goal shrunk by weights.goal_inset on every side
    inset = [h - task.weights.goal_inset for h in GOAL["half_size"]]
    plan_goal = GRID.box_mask(GOAL["center"], inset).numpy()
    assert 0 < plan_goal.sum() < goal.sum() and not (plan_goal & ~goal).any()
    plan_edf = distance_transform_edt(~plan_goal)
    o = obstacle.numpy()
    sn, rn = s.numpy(), r.numpy()
    ref = (
        (sn[:, -1] * (plan_edf - 2.0 * plan_goal)).sum((-2, -1))
        + 1.0 * (sn * o).sum((-3, -2, -1))
        + 2.0 * (rn * o).sum((-3, -2, -1))
    )
    np.testing.assert_allclose(task.plan_cost(s, r).numpy(), ref, rtol=1e-10)
    np.testing.assert_allclose(
        task.eval_cost(s[:, -1]).numpy(), (sn[:, -1] * edf).sum((-2, -1)), rtol=1e-10
    )


@pytest.mark.parametrize("kind", ["gather", "split", "spread"])
def test_plan_cost_gradcheck_float64(kind):
    goals = {
        "gather": [GOAL],
        "split": [GOAL, {"center": (0.42, -0.12), "half_size": (0.05, 0.05)}],
        "spread": [],
    }[kind]
    task = Task(kind, GRID, goals, GRID.disk_mask((0.5, 0.0), 0.03))
    g = torch.Generator().manual_seed(1)
    s = torch.rand(1, 2, 64, 64, dtype=torch.float64, generator=g).requires_grad_(True)
    r = torch.rand(1, 3, 64, 64, dtype=torch.float64, generator=g).requires_grad_(True)
    s0 = torch.rand(64, 64, dtype=torch.float64, generator=g)
    assert torch.autograd.gradcheck(task.plan_cost, (s, r), fast_mode=True)
    assert torch.autograd.gradcheck(lambda a, b: task.plan_cost(a, b, s0), (s, r), fast_mode=True)


def test_conserve_mass_gives_created_mass_no_credit_and_charges_lost_mass():
    task = Task("gather", GRID, [GOAL])
    assert task.created_mass_price() == pytest.approx(task.weights.alpha2)  # inside the goal
    moved = blob((0.52, 0.02))[None, None]
    s0 = moved[0, 0].roll((-11, -13), (0, 1))  # its mass, elsewhere
    torch.testing.assert_close(s0.sum(), moved.sum())
    raw = task.plan_cost(torch.cat([moved, 1.5 * moved]), None)
    torch.testing.assert_close(raw[1], 1.5 * raw[0])
    with_s0 = task.plan_cost(torch.cat([moved, 1.5 * moved]), None, s0)
    extra = float(0.5 * moved.sum())
    torch.testing.assert_close(with_s0[0], raw[0])
    torch.testing.assert_close(float(with_s0[1]), float(raw[1]) + 2.0 * extra, rtol=1e-6, atol=1e-4)
    # mass created anywhere, even inside the goal, never lowers the cost
    inside = torch.zeros_like(s0)
    inside[task.plan_goal_masks[0]] = 0.3
    for created in (inside, 0.4 * blob((0.36, -0.15), 0.02), 0.2 * torch.ones_like(s0)):
        assert (
            float(task.plan_cost((s0 + created)[None, None], None, s0))
            >= float(task.plan_cost(s0[None, None], None, s0)) - 1e-9
        )
    # lost mass is charged at the EDF of the farthest mass: losing the far blob is no gain
    far, near = blob((0.36, -0.15), 0.02), blob((0.52, 0.02), 0.02)
    start = far + near
    price = task.lost_mass_price(start)
    edf, _ = goal_distance_pixels(task.plan_goal_masks, GRID, torch.float64)
    assert price == pytest.approx(float(edf[far > 0].max()))
    kept = task.plan_cost(start[None, None], None, start)
    lost = task.plan_cost(near[None, None], None, start)
    assert float(lost) >= float(kept)
    missing = float(start.sum() - near.sum())
    torch.testing.assert_close(lost, task.terminal_cost(near[None]) + price * missing)


@pytest.mark.parametrize("kind", ["split", "spread"])
def test_lost_mass_never_looks_like_progress(kind):
    goals = {"split": [GOAL, {"center": (0.42, -0.12), "half_size": (0.05, 0.05)}], "spread": []}
    task = Task(kind, GRID, goals[kind])
    start = blob((0.36, 0.1), 0.02) + blob((0.52, 0.02), 0.03)
    for keep in (blob((0.52, 0.02), 0.03), blob((0.36, 0.1), 0.02), 0.5 * start):
        assert (
            float(task.plan_cost(keep[None, None], None, start))
            >= float(task.plan_cost(start[None, None], None, start)) - 1e-6
        )


def test_obstacle_tasks_plan_against_the_distance_round_the_obstacle():
    from nfd_taichi.planning.sampling import downhill_at

    goal = {"center": (0.5, -0.1), "half_size": (0.04, 0.04)}
    wall = GRID.box_mask((0.5, 0.0), (0.06, 0.01))
    task = Task("gather", GRID, [goal], wall)
    plain = Task("gather", GRID, [goal])
    assert (
        plain.plan_distance is None
        and Task("gather", GRID, [goal], wall, Weights(geodesic=False)).plan_distance is None
    )
    behind = GRID.disk_mask((0.5, 0.06), 0.01).float()
    # mass behind the wall costs more than its straight-line distance, by the detour
    assert float(task.terminal_cost(behind[None])) > 1.2 * float(plain.terminal_cost(behind[None]))
    assert float(task.seed_weights(behind).sum()) > float(plain.seed_weights(behind).sum())
    # and pushes drawn there head round the end of the wall, not into it
    d = downhill_at(task, torch.tensor([[0.5, 0.06], [0.5, -0.1]], dtype=torch.float64))
    assert abs(float(d[0, 0])) > 0.4 and float(d[1].abs().sum()) == 0.0


def test_task_validation():
    with pytest.raises(ValueError, match="unknown task"):
        Task("sweep", GRID, [GOAL])
    with pytest.raises(ValueError, match="exactly 1"):
        Task("gather", GRID, [])
    with pytest.raises(ValueError, match="at least 2"):
        Task("split", GRID, [GOAL])
    with pytest.raises(ValueError, match="outside the workspace"):
        check_goal({"center": (0.68, 0.0), "half_size": (0.06, 0.06)}, GRID)
    with pytest.raises(ValueError, match="center"):
        check_goal({"centre": (0.5, 0.0)}, GRID)


def test_success_counts_objects_in_zones():
    task = Task("gather", GRID, [GOAL])
    xy = np.array([[0.58, 0.08], [0.63, 0.13], [0.50, 0.0], [0.65, 0.08]])
    assert task.success(xy) == 0.5
    spread = Task("spread", GRID, [])
    uniform = np.stack(np.meshgrid(np.linspace(0.35, 0.65, 8), np.linspace(-0.15, 0.15, 8)), -1)
    assert spread.success(uniform.reshape(-1, 2)) == 1.0
    assert spread.success(np.full((64, 2), [0.5, 0.0])) == 1 / 16


@pytest.mark.parametrize("kind", ["gather", "split", "spread"])
def test_sample_scene_is_deterministic_and_valid(kind):
    a = sample_scene(kind, np.random.default_rng(7), GRID, obstacle=True)
    b = sample_scene(kind, np.random.default_rng(7), GRID, obstacle=True)
    assert a == b
    pile = np.array(a["pile_center"])
    for g in a["goals"]:
        check_goal(g, GRID)
        # the whole pile disc (radius 4 cm) lies outside the zone
        assert np.abs(np.array(g["center"]) - pile).max() > g["half_size"][0] + 0.04
    (ob,) = a["obstacles"]
    if a["goals"]:  # halfway between pile and first goal
        mid = (pile + np.array(a["goals"][0]["center"])) / 2
        np.testing.assert_allclose(ob["center"], mid)


# ---- planners -----------------------------------------------------------------------------


def test_initial_pushes_start_on_bare_table_behind_mass_and_touch_it():
    s = blob()
    task = Task("gather", GRID, [GOAL])
    renderer = NFDModel()  # untrained: the data's waypoint spacing
    cfg = config_for_model(renderer, planner="opt", samples=64)
    ctrl = initial_controls(s, task, cfg, renderer, 0.03, torch.Generator().manual_seed(0))
    poses = curve_basis(cfg).poses(ctrl)
    r = renderer.render(poses)
    overlap = (r * s).sum((-2, -1))  # [N, T]
    assert (overlap[:, 1:] > 0.5).any(-1).float().mean() >= 0.8  # the blade meets the pile
    assert (overlap[:, 0] <= FEASIBLE_OVERLAP).float().mean() >= 0.9  # lowered in beside it
    # most pushes head towards the goal
    d = ctrl[:, 1] - ctrl[:, 0]
    to_goal = torch.tensor(GOAL["center"]) - ctrl[:, 0]
    assert (torch.nn.functional.cosine_similarity(d, to_goal) > 0).float().mean() >= 0.7


def test_seed_weights_skip_mass_already_in_goal():
    task = Task("gather", GRID, [GOAL])
    s = blob() + GRID.box_mask(GOAL["center"], (0.02, 0.02)).float()
    w = task.seed_weights(s)
    assert float(w[GRID.box_mask(GOAL["center"], GOAL["half_size"])].sum()) == 0
    # mass in the zone's outer band (centres of objects there may lie outside) is still drawn
    band = GRID.box_mask(GOAL["center"], GOAL["half_size"]) & ~GRID.box_mask(
        GOAL["center"], [h - task.weights.goal_inset for h in GOAL["half_size"]]
    )
    w_band = task.seed_weights(s + band.float())
    assert float(w_band[band].min()) > 0
    assert float(w[blob() > 0].min()) > 0
    assert torch.equal(Task("spread", GRID, []).seed_weights(s), s)


@pytest.mark.parametrize("planner", ["opt", "curve"])
def test_optimiser_lowers_cost_of_fixed_scene(model, planner):
    s = blob()
    task = Task("gather", GRID, [GOAL])
    cfg = config_for_model(model, planner=planner, samples=16, refine=8, iters=6, seed=3)
    plan = plan_push(model, s, task, cfg)
    assert plan.predicted_cost < plan.initial_cost
    assert all(b <= a for a, b in zip(plan.history, plan.history[1:], strict=False))
    # the returned push comes from the long or the short group, with that group's shape
    steps = plan.waypoints.shape[0] - 1
    group = cfg if steps == cfg.num_points - 1 else cfg.short_group()
    assert steps == group.num_points - 1
    # the returned cost is the model's prediction for the returned waypoints
    again = predicted_cost(model, s, plan.waypoints, task, cfg)
    assert abs(again - plan.predicted_cost) < 1e-3 * abs(plan.predicted_cost) + 1e-3
    w = plan.waypoints
    assert GRID.contains(w[:, :2], margin=cfg.edge_margin - 1e-6).all()
    assert group.min_length - 1e-4 <= float(path_length(w[:, :2])) <= group.max_length + 1e-4
    step = w[1:, :2] - w[:-1, :2]
    normal = torch.stack([w[:-1, 2].cos(), w[:-1, 2].sin()], -1)
    if planner == "opt":  # straight: the blade normal is the motion direction
        assert torch.allclose(
            torch.nn.functional.cosine_similarity(step, normal), torch.ones(steps), atol=1e-4
        )


def test_drift_correction_scores_a_push_that_touches_nothing_as_no_change():
    # the stride-1 model: most of what it changes away from the blade is drift (the shipped
    # stride-2 model drifts a third as much, and cropped rollouts have none)
    model = load_model(CHECKPOINT_DIR / "nfd_8_16_stride1.pt")
    s = blob()
    task = Task("gather", GRID, [GOAL])
    far = torch.tensor([[[0.33, 0.17 - 0.01 * i, -math.pi / 2] for i in range(13)]])
    with torch.no_grad():
        raw = model.rollout(s[None], far)
        corrected = raw - model.drift(s[None], 12)
        still = task.plan_cost(s[None, None], None, s)
        err_raw = abs(float(task.plan_cost(raw, None, s) - still))
        err_corrected = abs(float(task.plan_cost(corrected, None, s) - still))
    assert err_corrected <= 0.5 * err_raw  # removes at least half of the spurious change


def test_short_push_group_keeps_the_spacing_and_competes_by_the_same_key(model):
    cfg = config_for_model(model, planner="opt", samples=8, refine=4, iters=2, seed=1)
    assert cfg.short_points == 4  # on by default: 3 of the shipped model's 3 cm steps
    short = cfg.short_group()
    assert (short.num_points, short.samples, short.refine, short.short_points) == (4, 4, 2, 0)
    assert short.spacing_range == pytest.approx(cfg.spacing_range)
    s = blob()
    task = Task("gather", GRID, [GOAL])
    plan = plan_push(model, s, task, cfg)
    assert len(plan.waypoints) in (4, 9)
    long_only = plan_push(model, s, task, replace(cfg, short_points=0))
    assert plan.predicted_cost <= long_only.predicted_cost + 1e-4  # the long group is searched too
    with pytest.raises(ValueError, match="short_points"):
        PlannerConfig(short_points=17)
    with pytest.raises(ValueError, match="short_points"):
        PlannerConfig(num_points=5)  # the default short group would be longer than the push


def test_edge_margin_lets_the_blade_get_behind_mass_beside_a_side(model):
    side = GRID.y_min
    s = blob((0.5, side + 0.02), 0.012)  # objects 0.8-3.2 cm from the side y = y_min
    task = Task("gather", GRID, [{"center": (0.5, 0.08), "half_size": (0.06, 0.06)}])
    starts = {}
    for margin in (None, 0.008):
        cfg = config_for_model(
            model, planner="opt", samples=32, refine=4, iters=2, seed=0, edge_margin=margin
        )
        plan = plan_push(model, s, task, cfg)
        keep = model.pusher_length / 2 if margin is None else margin
        assert GRID.contains(plan.waypoints[:, :2], margin=keep - 1e-6).all()
        starts[margin] = float(plan.waypoints[0, 1]) - side
    # half a blade (2.5 cm) in, the blade cannot be lowered behind the mass; 8 mm in, it can
    assert starts[None] >= model.pusher_length / 2 - 1e-6
    assert starts[0.008] < 0.012
    with pytest.raises(ValueError, match="edge_margin"):
        PlannerConfig(edge_margin=-0.01)


def test_same_seed_same_plan(model):
    s = blob()
    task = Task("gather", GRID, [GOAL])
    cfg = config_for_model(model, planner="curve", samples=6, refine=2, iters=1, seed=5)
    a = plan_push(model, s, task, cfg, seed=2)
    b = plan_push(model, s, task, cfg, seed=2)
    c = plan_push(model, s, task, cfg, seed=3)
    assert torch.equal(a.waypoints, b.waypoints)
    assert not torch.equal(a.waypoints, c.waypoints)


@pytest.mark.parametrize("crop", [None, 32])
def test_batched_and_unbatched_planning_give_the_same_plan(model, crop):
    """Scoring in chunks of one sample or all at once changes nothing but the speed."""
    s = blob()
    task = Task("gather", GRID, [GOAL], GRID.disk_mask((0.52, 0.0), 0.015))
    plans = [
        plan_push(
            model,
            s,
            task,
            config_for_model(
                model, planner="opt", samples=8, refine=8, iters=2, seed=4, crop=crop, chunk=chunk
            ),
        )  # fmt: skip
        for chunk in (1, 64)
    ]
    torch.testing.assert_close(plans[0].waypoints, plans[1].waypoints, atol=1e-5, rtol=0)
    assert plans[0].predicted_cost == pytest.approx(plans[1].predicted_cost, rel=1e-4, abs=1e-4)


def test_cropped_planning_lowers_the_cost_and_scores_by_cropped_rollouts(model):
    s = blob()
    task = Task("gather", GRID, [GOAL])
    cfg = config_for_model(model, planner="opt", samples=16, refine=8, iters=6, seed=3, crop=32)
    plan = plan_push(model, s, task, cfg)
    assert plan.predicted_cost < plan.initial_cost
    cropped = predicted_cost(model, s, plan.waypoints, task, cfg)
    assert cropped == pytest.approx(plan.predicted_cost, rel=1e-4, abs=1e-4)
    whole = predicted_cost(model, s, plan.waypoints, task, config_for_model(model, crop=None))
    assert cropped != pytest.approx(whole, rel=1e-4)  # the crop is what was scored
    # with an obstacle, the windowed terms are Eq. 2 of the cropped frames and the blade
    obstacle = GRID.disk_mask((0.53, 0.03), 0.03)
    hard = Task("gather", GRID, [GOAL], obstacle)
    poses = plan.waypoints[None]
    # a mass-conserving model's rollouts treat the obstacle as blocked pixels
    walls = {"blocked": hard.obstacle_mask} if model.conserves_mass else {}
    frames = model.rollout(
        torch.as_tensor(s)[None], poses, crop=32, crop_margin=cfg.crop_margin, **walls
    )
    expected = hard.plan_cost(frames, model.render(poses), torch.as_tensor(s))
    assert float(expected) > float(hard.plan_cost(frames, None, torch.as_tensor(s)))
    windowed = predicted_cost(model, s, plan.waypoints, hard, cfg)
    assert windowed == pytest.approx(float(expected), rel=1e-5, abs=1e-5)
    with pytest.raises(ValueError, match="crop"):
        PlannerConfig(crop=0)


def test_rs_prefers_pushes_clear_of_obstacle(model):
    s = blob((0.45, -0.02))
    obstacle = GRID.disk_mask((0.53, 0.03), 0.02)
    task = Task("gather", GRID, [GOAL], obstacle)
    plan = plan_push(model, s, task, config_for_model(model, planner="rs", samples=32, seed=0))
    assert plan.feasible
    overlap = task.pusher_overlap(model.render(plan.waypoints[None]))
    assert float(overlap) <= FEASIBLE_OVERLAP


def test_planner_config_defaults_fit_the_budget_and_spacing():
    cfg = PlannerConfig(planner="curve")  # the paper's budget: 256 draws, all refined 10 steps
    assert (cfg.samples, cfg.refine, cfg.iters) == (256, 256, 10)
    assert cfg.crop == 32 and not cfg.crop % load_model().alignment
    lo, hi = PlannerConfig().spacing_range
    assert 0.0075 - 1e-9 <= lo and hi <= 0.015 + 1e-9  # inside the training pushes' spacing
    m = NFDModel()
    assert config_for_model(m).max_length == pytest.approx(16 * 0.015)  # nothing recorded
    m.training_info = {"dataset": {"push": {"waypoint_spacing": 0.01}}}
    cfg = config_for_model(m, planner="curve")
    assert cfg.spacing_range == pytest.approx((0.005, 0.01)) and cfg.planner == "curve"


def test_planner_config_rejects_bad_values():
    with pytest.raises(ValueError, match="unknown planner"):
        PlannerConfig(planner="cem")
    with pytest.raises(ValueError, match="samples"):
        PlannerConfig(samples=0)
    with pytest.raises(ValueError, match="min_length"):
        PlannerConfig(min_length=0.2, max_length=0.1)


# ---- closed loop in pybullet --------------------------------------------------------------


def test_planned_push_moves_mass_toward_goal_in_pybullet(model):
    from nfd_taichi.evaluation.episode import run_episode
    from nfd_taichi.sim.env import EnvConfig, PileEnv

    env = PileEnv(EnvConfig(num_objects=12))
    try:
        cfg = config_for_model(model, planner="opt", samples=16, refine=4, iters=2, seed=0)
        rec = run_episode(env, model, "gather", cfg, seed=11, pushes=1)
    finally:
        env.close()
    push = rec["pushes"][0]
    assert push["normalized_cost"] < 0.97  # the observed ⟨EDF, s⟩ fell by more than 3 %
    assert push["planning_time"] > 0


def test_physics_blow_up_in_an_episode_raises_instead_of_scoring_it(model):
    from nfd_taichi.evaluation.episode import run_episode
    from nfd_taichi.sim.env import EnvConfig, PileEnv

    env = PileEnv(EnvConfig(num_objects=6))
    real_step = env.step

    def step_with_blow_up(waypoints):
        # a NaN velocity: the solver spreads it, the camera then sees an empty table
        env.client.resetBaseVelocity(env.bodies.objects[0], [float("nan"), 0, 0], [0, 0, 0])
        return real_step(waypoints)

    env.step = step_with_blow_up
    cfg = config_for_model(model, planner="rs", samples=4, seed=0)
    try:
        with pytest.raises(ValueError, match="push 0: the physics blew up"):
            run_episode(env, model, "gather", cfg, seed=11, pushes=2)
    finally:
        env.close()


def test_a_config_that_does_not_fit_the_models_steps_is_refused(model):
    """The shipped model predicts two recorded steps (3 cm) at once: the stride-1 defaults'
    0.75-1.5 cm waypoints are refused, config_for_model's fit."""
    s = blob()
    task = Task("gather", GRID, [GOAL])
    assert model.training_info["waypoint_spacing"] == pytest.approx(0.03)
    with pytest.raises(
        ValueError, match=r"does not fit the model's steps \(allowed: 1.50-3.00 cm\)"
    ):
        plan_push(model, s, task, PlannerConfig(samples=4, refine=1, iters=1))
    fits = config_for_model(model, samples=4, refine=1, iters=1)
    assert fits.spacing_range == pytest.approx((0.015, 0.03))
    assert (fits.num_points, fits.short_points) == (9, 4)
    assert plan_push(model, s, task, fits).waypoints.shape[1] == 3


def test_a_dvf_model_plans_whole_field_uncorrected_rollouts():
    from nfd_taichi.models import DVFModel

    s, task = blob(), Task("gather", GRID, [GOAL])
    for action in ("vector", "field"):
        dvf = DVFModel(GRID, action).eval()
        cfg = config_for_model(dvf, samples=4, refine=2, iters=1)
        # its bottleneck sees the whole field (no windows), and it has no no-pusher drift
        assert cfg.crop is None and cfg.drift_correction is False
        a, b = plan_push(dvf, s, task, cfg, seed=1), plan_push(dvf, s, task, cfg, seed=1)
        assert a.feasible and torch.equal(a.waypoints, b.waypoints)
        assert a.predicted_cost == pytest.approx(predicted_cost(dvf, s, a.waypoints, task, cfg))


def test_options_a_model_cannot_honour_are_refused_with_a_clear_error():
    class NoWindows(NFDModel):
        rollout_windows = property(lambda self: (_ for _ in ()).throw(AttributeError))
        drift = property(lambda self: (_ for _ in ()).throw(AttributeError))

    bare = NoWindows(GRID).eval()
    s, task = blob(), Task("gather", GRID, [GOAL])
    with pytest.raises(ValueError, match="crop=None"):
        plan_push(bare, s, task, config_for_model(bare, samples=4, refine=1, iters=1, crop=32))
    with pytest.raises(ValueError, match="drift_correction=False"):
        cfg = config_for_model(bare, samples=4, refine=1, iters=1, drift_correction=True)
        plan_push(bare, s, task, cfg)


def test_uniform_draws_ignore_the_mass_and_cover_the_workspace(model):
    """The paper's random shooting: the same draws whatever the field, starts spread over
    the whole workspace, lengths in range; the mass-seeded draws start near the pile."""
    task = Task("gather", GRID, [GOAL])
    cfg = config_for_model(model, planner="opt", samples=512, sampler="uniform")
    margin = cfg.edge_margin
    a = initial_controls(blob(), task, cfg, model, margin, torch.Generator().manual_seed(0))
    b = initial_controls(blob((0.35, 0.1)), task, cfg, model, margin,
                         torch.Generator().manual_seed(0))  # fmt: skip
    assert torch.equal(a, b)
    start = a[:, 0].double()
    assert GRID.contains(start, margin=margin - 1e-6).all()
    for axis, lo, hi in ((0, GRID.x_min, GRID.x_max), (1, GRID.y_min, GRID.y_max)):
        q = torch.quantile(start[:, axis], torch.tensor([0.1, 0.9], dtype=torch.float64))
        assert q[0] < lo + 0.25 * (hi - lo) and q[1] > lo + 0.75 * (hi - lo)
    length = path_length(curve_basis(cfg).points(a))
    assert float(length.min()) >= cfg.min_length - 1e-4
    assert float(length.max()) <= cfg.max_length + 1e-4
    seeded = initial_controls(blob(), task, replace(cfg, sampler="mass"), model, margin,
                              torch.Generator().manual_seed(0))  # fmt: skip
    near = (seeded[:, 0] - torch.tensor([0.45, -0.06])).norm(dim=-1) < 0.12
    assert float(near.float().mean()) > 0.9
    with pytest.raises(ValueError, match="sampler"):
        PlannerConfig(sampler="grid")


@pytest.mark.parametrize("grid", [GRID, Grid.rect(0.5, 1.0, 0.00625)], ids=["square", "rect"])
def test_the_side_term_charges_mass_within_its_band_of_a_side_outside_the_goals(grid):
    """Hand-worked on the pixel centres: with a 1 cm band, the two outer pixel rows of a
    6.25 mm grid are charged side_weight a unit of mass, the third is not, and neither is
    a goal's inset pixel against the side; spread, without goals, is charged on the band."""
    res = grid.resolution
    h, w = grid.shape
    goal = {"center": (grid.x_min + 0.06, grid.center[1]), "half_size": (0.06, 0.06)}
    base = Task("gather", grid, [goal])
    task = Task("gather", grid, [goal], weights=Weights(side_weight=3.0, side_band=0.01))
    mid = w // 2 + w // 4  # a column far from the goal
    for (i, j), charged in [((0, mid), True), ((1, mid), True), ((2, mid), False),
                            ((h - 1, mid), True), ((h // 2, 0), True), ((h // 2, w - 2), True),
                            ((h // 2, w - 3), False), ((h // 2, w // 2), False)]:  # fmt: skip
        assert (min(i, h - 1 - i, j, w - 1 - j) + 0.5) * res < 0.01 or not charged
        s = torch.zeros(grid.shape, dtype=torch.float64)
        s[i, j] = 0.5
        extra = float(task.terminal_cost(s[None]) - base.terminal_cost(s[None]))
        assert extra == pytest.approx(1.5 if charged else 0.0, abs=1e-12), (i, j)
    # the goal touches the side x_min: in a 3 cm band its rim is charged, its inset pixels
    # (1 cm in from its edge) are spared
    wide = Task("gather", grid, [goal], weights=Weights(side_weight=3.0, side_band=0.03))
    j = int(grid.world_to_pixel(torch.tensor(goal["center"], dtype=torch.float64))[1])
    inside = wide.plan_goal_masks[0]
    charged = [float(wide._side_map[i, j]) for i in range(6)]
    assert [bool(inside[i, j]) for i in range(6)] == [False, False, True, True, True, True]
    assert charged == [3.0, 3.0, 0.0, 0.0, 0.0, 0.0]
    # spread reads its own weight (on by default) and has no goals to spare: the whole band
    # is charged, in the spread cost's units; gather's weight does not reach it
    spread = Task("spread", grid, [], weights=Weights(spread_side_weight=3.0, side_weight=7.0))
    plain = Task("spread", grid, [], weights=Weights(spread_side_weight=0.0, side_weight=7.0))
    default = Task("spread", grid, [])
    for (i, j), charged in [((0, 0), True), ((1, w // 2), True), ((2, w // 2), False)]:
        s = torch.zeros(grid.shape, dtype=torch.float64)
        s[i, j] = 0.5
        extra = float(spread.terminal_cost(s[None]) - plain.terminal_cost(s[None]))
        assert extra == pytest.approx(1.5 if charged else 0.0, abs=1e-12), (i, j)
        extra = float(default.terminal_cost(s[None]) - plain.terminal_cost(s[None]))
        assert extra == pytest.approx(0.05 if charged else 0.0, abs=1e-12), (i, j)
    assert base._side_map is None  # gather's term is off by default
    with pytest.raises(ValueError, match="side_weight"):
        Weights(side_weight=-1.0)
    with pytest.raises(ValueError, match="spread_side_weight"):
        Weights(spread_side_weight=-1.0)
    with pytest.raises(ValueError, match="side_band"):
        Weights(side_band=0.0)


def test_a_run_key_and_label_name_the_side_term_of_their_task_wherever_it_is_on():
    """Spread's side term is on by default, so its default key and label name it (a trial
    planned without it never matches); gather's default key has no tag, and neither task
    names the other's weight."""
    from nfd_taichi.evaluation.rollout_config import budget_label, record_weights, run_key

    cfg = PlannerConfig()
    assert run_key("dev", "gather", "opt", cfg, 0).endswith("edge0.008/trial0")
    assert run_key("dev", "spread", "opt", cfg, 0).endswith("+spread_side_weight=0.1/trial0")
    off = Weights(spread_side_weight=0.0)
    assert "side" not in run_key("dev", "spread", "opt", cfg, 0, off)
    gather_on = Weights(side_weight=2.0)
    assert run_key("dev", "gather", "opt", cfg, 0, gather_on).endswith("+side_weight=2/trial0")
    assert "+side_weight" not in run_key("dev", "spread", "opt", cfg, 0, gather_on)
    assert budget_label("opt", cfg, None, "spread").endswith(", spread_side_weight 0.1")
    assert "side" not in budget_label("opt", cfg, None, "gather")
    # records: one that predates the term planned without it; one carrying spread's term in
    # side_weight planned with it
    assert record_weights({"weights": {}}).spread_side_weight == 0.0
    assert record_weights({"weights": {"side_weight": 0.1}}).spread_side_weight == 0.1
    assert record_weights({"weights": {"spread_cells": [2, 2]}}).spread_cells == (2, 2)
