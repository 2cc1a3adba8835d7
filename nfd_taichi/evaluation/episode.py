"""One closed-loop episode in pybullet: reset a scene, then observe, plan and execute each
push; the JSON-ready record every evaluation and ``plan.py`` store."""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import torch

from ..execution import push_duration
from ..grid import Grid
from ..planning import PlannerConfig, Task, Weights, model_on_grid, predicted_cost
from ..planning.adapt import Executed
from ..policies import Observation, Planner, check_task, make_planner
from ..scene import check_goal, obstacle_mask, sample_scene
from ..sim.bodies import footprint_radius
from ..sim.env import EnvConfig, PileEnv

# a push that realises less than this share of its predicted gain has failed; it is avoided
# while the observed field's mass has moved by less than UNCHANGED_SHARE of the total
FAILED_SHARE = 0.5
UNCHANGED_SHARE = 0.05
SCENE_KEYS = ("pile_center", "goals", "obstacles")  # a given scene, as sample_scene draws one


def _unchanged(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether field ``b`` differs from ``a`` by less than ``UNCHANGED_SHARE`` of its mass."""
    return float(np.abs(b - a).sum()) < UNCHANGED_SHARE * max(float(np.abs(a).sum()), 1e-9)


def _inside(xy, grid: Grid, what: str) -> tuple[float, float]:
    """``xy`` as a float pair, checked to be a finite point of the workspace."""
    try:
        x, y = (float(v) for v in xy)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{what} must be a point (x, y), got {xy!r}") from e
    if not grid.contains(np.array([x, y])):
        raise ValueError(
            f"{what} ({x}, {y}) lies outside the workspace x∈[{grid.x_min}, {grid.x_max}], "
            f"y∈[{grid.y_min}, {grid.y_max}]"
        )
    return x, y


def check_scene(scene: dict, kind: str, grid: Grid) -> dict:
    """A validated copy of a given ``{"pile_center", "goals", "obstacles"}`` (the shape of
    ``sample_scene``'s; ``goals`` and ``obstacles`` default to none): the pile centre, each
    goal zone and each obstacle's centre in the workspace, as many goals as ``kind`` needs,
    obstacles of a known shape. Anything else raises ``ValueError`` naming the problem."""
    if not isinstance(scene, dict):
        raise ValueError(f"scene must be a dict with keys {SCENE_KEYS}, got {type(scene).__name__}")
    unknown = sorted(set(scene) - set(SCENE_KEYS))
    if unknown:
        raise ValueError(f"scene has unknown keys {unknown}: expected {SCENE_KEYS}")
    if "pile_center" not in scene:
        raise ValueError("scene needs a 'pile_center' (x, y)")
    pile = _inside(scene["pile_center"], grid, "the scene's pile centre")
    goals = [check_goal(g, grid) for g in scene.get("goals", [])]
    Task(kind, grid, goals)  # the goal count the task needs
    obstacles = []
    for o in scene.get("obstacles", []):
        if not isinstance(o, dict) or "center" not in o:
            raise ValueError(f"an obstacle needs a 'shape' and a 'center' (x, y), got {o!r}")
        o = {**o, "center": _inside(o["center"], grid, "an obstacle's centre")}
        obstacle_mask([o], grid)  # its shape and sizes
        obstacles.append(o)
    return {"pile_center": pile, "goals": goals, "obstacles": obstacles}


def env_for_model(model, grid: Grid | None = None, **config) -> PileEnv:
    """A ``PileEnv`` on ``grid`` (None: the model's) with the pusher the model renders (so
    plans execute with the blade they were planned for); ``config`` sets the other
    ``EnvConfig`` fields. A grid the model cannot run on (``model_on_grid``: another
    resolution) raises ``ValueError`` before any env is built."""
    grid = model.grid if grid is None else grid
    model_on_grid(model, grid)
    return PileEnv(
        EnvConfig(
            grid=grid,
            pusher_length=model.pusher_length,
            pusher_thickness=model.pusher_thickness,
            **config,
        )
    )


def run_episode(
    env,
    model,
    kind: str,
    cfg: PlannerConfig,
    seed: int,
    pushes: int = 10,
    obstacle: bool = False,
    keep_frames: bool = False,
    goals: list[dict] | None = None,
    weights: Weights | None = None,
    min_goal_distance: float = 0.0,
    planner: Planner | None = None,
    stop_at_success: bool = True,
    scene: dict | None = None,
) -> dict:
    """Closed loop: reset a scene, then ``pushes`` × (observe, plan, execute), on the env's
    grid (the model runs on it, ``model_on_grid``).

    ``scene``: ``{"pile_center": (x, y), "goals": [...], "obstacles": [...]}`` posed as
    given (``check_scene``; the pile's objects still drop round its centre as ``seed``
    draws them); None: ``sample_scene`` draws it from ``seed``, with ``obstacle``, ``goals``
    and ``min_goal_distance``, which a given scene replaces (passing them too raises
    ``ValueError``).

    ``planner`` plans each push from an ``Observation`` (the observed field, and the true
    object poses that only the scripted expert and the OC baseline read); None:
    ``make_planner(cfg.planner, model, cfg)``, so rs/opt/curve run ``plan_push`` on the
    observed field (seeded by the learned policy's proposals where ``cfg.init`` says so).

    Returns a JSON-ready record: the scene, per push the planner's timing and prediction, the
    executed and reached waypoints, the mass it moved (``moved_mass``: pixels, half the L1
    change of the true field; ``settled_mass``: the part after its last waypoint), the metrics after the push, and the final object poses.
    Each push of a planner that predicts (``Plan.predicted_cost``) records its
    ``predicted_gain`` and ``realised_gain``: the decrease of the planner's task cost
    (``Task.still_cost``) from the observed field before the push to the predicted plan
    cost and to the observed field after it (None for planners without a prediction).
    ``keep_frames`` adds ``"frames"`` (numpy fields seen during the pushes) for animations;
    ``goals`` replaces the random goal zones; ``weights`` the planning cost's weights;
    ``min_goal_distance`` places the pile that far from the goals (``sample_scene``).
    A physics blow-up (NaN object poses) raises ``ValueError``.

    The loop ends early, with ``record["stopped"] = {"push", "why"}``, at full success
    (``stop_at_success``, as the Gymnasium env terminates) or when the planner declines to
    push (``Plan.stay``: a push entry with ``"stay": true`` and the metrics unchanged, no
    executed waypoints). A push that realises less than ``FAILED_SHARE`` of its predicted
    gain is remembered (``Observation.avoid``) while the field stays within
    ``UNCHANGED_SHARE`` of the one it left, so the planner does not repeat it.
    """
    model = model_on_grid(model, env.grid)  # fields, tasks and rollouts on the env's grid
    if planner is None:
        check_task(cfg.planner, kind)  # before the scene is built
        if cfg.seeded:
            check_task(cfg.init, kind)
        planner = make_planner(cfg.planner, model, cfg)
    if scene is None:
        scene = sample_scene(
            kind, np.random.default_rng(seed), env.grid, obstacle, goals, min_goal_distance
        )
    else:
        if obstacle or goals is not None or min_goal_distance > 0:
            raise ValueError(
                "a given scene fixes the pile, goals and obstacles: pass no obstacle, goals "
                "or min_goal_distance with it"
            )
        scene = check_scene(scene, kind, env.grid)
    radius = footprint_radius(env.config.objects, env.config.largest_size)
    obs, info = env.reset(seed=seed, options=scene)
    task = Task.from_info(kind, info, env.grid, weights)
    # costs and frames from the true field: the observation may be a perceived one
    cost0 = float(task.eval_cost(torch.from_numpy(info["true_field"]).double()))
    record = {
        "seed": int(seed),
        "task": kind,
        "planner": asdict(cfg),
        "weights": asdict(task.weights),
        "scene": scene,
        "grid": env.grid.to_dict(),
        "goals": [
            {"center": list(g["center"]), "half_size": list(g["half_size"])} for g in task.goals
        ],
        "pusher": {
            "length": float(env.config.pusher_length),
            "thickness": float(env.config.pusher_thickness),
        },
        "initial": {
            "cost": cost0,
            "success": task.success(info["object_poses"][:, :2]),
            "object_poses": info["object_poses"].tolist(),
        },
        "push_budget": int(pushes),
        "pushes": [],
    }
    frames = [info["true_field"]] if keep_frames else None
    robot = env.config  # the speeds a push executes at
    frame_poses: list = [None]  # the pusher pose seen in each frame (None: lifted out)
    failed: list[tuple[np.ndarray, np.ndarray]] = []  # (start and end points, field after)
    executed: list[Executed] = []  # the field at every waypoint of each push, and the blade
    metrics = {"cost": cost0, "normalized_cost": 1.0, "success": record["initial"]["success"]}
    for k in range(pushes):
        failed = [(p, f) for p, f in failed if _unchanged(f, obs)]
        avoid = np.stack([p for p, _ in failed]) if failed else None
        view = Observation(obs, info["object_poses"], radius, env.config.objects, avoid,
                           tuple(executed))  # fmt: skip
        plan = planner.plan(view, task, cfg, seed=seed * 1000 + k)
        if plan.stay:
            record["pushes"].append(
                {"push": k, "stay": True, "planning_time": plan.planning_time,
                 "ahead_time": plan.ahead_time, "adapt_time": plan.adapt_time,
                 "predicted_cost": plan.predicted_cost, "still_cost": plan.still_cost,
                 "feasible": plan.feasible, "waypoints": plan.waypoints.tolist(),
                 "blocked": False, **metrics}
            )  # fmt: skip
            record["stopped"] = {"push": k, "why": "stay"}
            break
        before, true_before = torch.as_tensor(obs), info["true_field"]
        obs, _, _, _, info = env.step(plan.waypoints.numpy())
        if not np.isfinite(info["object_poses"]).all():  # its field and success mean nothing
            raise ValueError(f"scene seed {seed}, push {k}: the physics blew up (NaN poses)")
        executed.append(Executed(info["fields"], info["reached"]))
        cost = float(task.eval_cost(torch.from_numpy(info["true_field"]).double()))
        metrics = {
            "cost": cost,
            "normalized_cost": cost / cost0 if cost0 > 0 else float("nan"),
            "success": task.success(info["object_poses"][:, :2]),
        }
        predicted_gain = realised_gain = None
        if plan.predicted_cost is not None:
            steps = len(plan.waypoints) - 1
            still = task.still_cost(before, steps)
            predicted = plan.predicted_cost
            if plan.later:  # a horizon's cost covers its later pushes: this push alone
                predicted = predicted_cost(model, before, plan.waypoints, task, cfg)
            predicted_gain = still - predicted
            realised_gain = still - task.still_cost(torch.as_tensor(obs), steps)
            if predicted_gain > 0 and realised_gain < FAILED_SHARE * predicted_gain:
                ends = plan.waypoints[[0, -1], :2].numpy().astype(np.float32)
                # the same push failing again: remembered once, against the newer field
                failed = [(p, f) for p, f in failed if np.abs(p - ends).max() > 1e-6]
                failed.append((ends, np.array(obs, copy=True)))
        record["pushes"].append(
            {
                "push": k,
                "planning_time": plan.planning_time,
                # planned ahead while the previous push ran (planning.ahead), and the
                # seconds a robot at the env's speeds takes to execute this push
                "ahead_time": plan.ahead_time,
                # of planning_time: fitting the model to the episode's pushes (planning.adapt)
                "adapt_time": plan.adapt_time,
                "execution_time": push_duration(
                    plan.waypoints.numpy(), robot.pusher_length, robot.push_speed,
                    robot.lower_height, robot.lower_speed,
                ),  # fmt: skip
                "predicted_cost": plan.predicted_cost,
                "initial_predicted_cost": plan.initial_cost,
                "predicted_gain": predicted_gain,
                "realised_gain": realised_gain,
                "feasible": plan.feasible,
                "waypoints": plan.waypoints.tolist(),
                # the pushes planned to follow (a horizon of more than one push)
                "later": [w.tolist() for w in plan.later],
                "reached": np.asarray(info["reached"]).tolist(),
                "blocked": bool(info["blocked"]),
                # pixels of mass the push moved in the true field (half its L1 change)
                "moved_mass": 0.5 * float(np.abs(info["true_field"] - true_before).sum()),
                # of it, what moved after the last waypoint, as the blade lifted (no model
                # step predicts it)
                "settled_mass": 0.5 * float(np.abs(info["true_field"] - info["fields"][-1]).sum()),
                **metrics,
            }
        )
        if keep_frames:
            frames.extend(list(info["fields"][1:]))
            frame_poses.extend(np.asarray(info["reached"])[1:].tolist())
            frames.append(info["true_field"])
            frame_poses.append(None)
        if stop_at_success and metrics["success"] >= 1.0:
            record["stopped"] = {"push": k, "why": "success"}
            break
    record["final_object_poses"] = info["object_poses"].tolist()
    if keep_frames:
        record["frames"] = frames
        record["frame_poses"] = frame_poses
    return record
