"""Closed-loop pile pushing in pybullet with a planner through the learned field dynamics.

    nfd-plan                                      # one gather episode, the shipped model
    nfd-plan --task split --planner curve --obstacles --episodes 3
    nfd-plan --planner oc-rs                      # the OC baseline behind the same search
    nfd-plan --observation camera                 # plan on the simulated camera's field
    nfd-plan --workspace 0.5x1.0                  # the same model on a larger table
    nfd-plan --observation image --image photo.png --calibration calib.json --goal 0.6 0.1

Prints per push the normalized cost, success and planning time; writes OUT/episode_K.png
(field, goal, executed pushes), OUT/episode_K.gif, OUT/config.json (the resolved settings),
with --observation camera OUT/camera_K.png (the camera's last view) and its calibration,
and OUT/episodes.json (every push: planner, timings, metrics, waypoints, goal zones in
metres, final object poses). Costs and success are those of the true scene whatever the
planner observes.

With --observation image there is no simulator: one push is planned on the field of the
photo (calibrated by nfd-calibrate) and written to OUT/plan.json for a robot controller
(waypoints [t, x, y, yaw] in the table frame, seconds and metres; nfd_taichi.execution),
with OUT/plan.png (the perceived field, goals and the push).
"""

from __future__ import annotations

import statistics
import sys
from dataclasses import asdict, replace
from pathlib import Path

from ..evaluation.seeds import SPLITS, scene_seed
from ..execution import PUSH_SPEED
from ..perception import MIN_HEIGHT, OBJECT_HSV
from ..planning import PLANNERS, PlannerConfig
from ..planning.config import LEARNED_POLICIES
from ..scene import DEFAULT_FRICTION, DEFAULT_MASS, DEFAULT_SIZES, GOAL_HALF_SIZE, TASKS
from .common import (
    ALL_PLANNERS,
    DROP_FRICTION_HELP,
    FRICTION_HELP,
    PUSH_SPEED_HELP,
    add_device_argument,
    add_planner_arguments,
    add_threads_argument,
    add_weight_argument,
    add_workspace_argument,
    check_checkpoint_file,
    cpu_count,
    entry_point,
    make_parser,
    non_negative_float,
    parse_weights,
    planner_options,
    planning_model,
    positive_float,
    positive_int,
    set_threads,
    size_range,
    workspace_sides,
)


def build_parser():
    p = make_parser(__doc__)
    p.add_argument("--task", choices=TASKS, default="gather", help="what to do with the pile")
    p.add_argument("--obstacles", action="store_true", help="a cylinder between pile and goal")
    p.add_argument(
        "--planner", choices=ALL_PLANNERS, default=PlannerConfig.planner,
        help="rs | opt | curve through the model; expert: scripted, from the true object "
        "positions (gather, split); transporter: the policy learned from the expert's pushes "
        "(gather, split; --policy-checkpoint, the shipped one by default); diffusion: the "
        "diffusion policy learned from the same pushes (likewise); oc-rs: rs through "
        "the object-centric analytic model (OC) on those positions; oc-opt: opt through the "
        "soft OC",
    )  # fmt: skip
    add_planner_arguments(p)
    p.add_argument(
        "--episodes", type=positive_int, default=1, help="episodes (seeds seed, seed+1, ...)"
    )
    p.add_argument("--pushes", type=positive_int, default=10, help="pushes per episode")
    p.add_argument("--keep-going", action="store_true",
                   help="go on pushing after full success (an episode stops there by default)")  # fmt: skip
    p.add_argument(
        "--seed", type=int, default=0, help="scene and planner seed of the first episode"
    )
    p.add_argument(
        "--split",
        choices=sorted(SPLITS),
        help="episode k is trial seed+k of this seed split (an evaluation's scene and planner seeds)",
    )
    p.add_argument(
        "--objects", choices=sorted(DEFAULT_SIZES), default="cubes", help="object kind"
    )
    p.add_argument("--size-range", type=size_range, metavar="LO-HI",
                   help="draw each object's size in LO-HI m, e.g. 0.006-0.015 (None: the kind's)")  # fmt: skip
    p.add_argument(
        "--num-objects", type=positive_int, default=None,
        help="objects (None: 50; 1 disk; 300 beans)"
    )
    p.add_argument(
        "--pusher-length", type=float, default=None, help="blade length, m (None: the model's)"
    )
    p.add_argument("--mass", type=positive_float, default=DEFAULT_MASS, help="object mass, kg")
    p.add_argument("--friction", type=non_negative_float, default=DEFAULT_FRICTION, help=FRICTION_HELP)
    p.add_argument("--drop-friction", type=non_negative_float, metavar="FRICTION",
                   help=DROP_FRICTION_HELP)  # fmt: skip
    p.add_argument("--push-speed", type=positive_float, default=PUSH_SPEED, help=PUSH_SPEED_HELP)
    p.add_argument(
        "--goal",
        type=float,
        nargs=2,
        action="append",
        metavar=("X", "Y"),
        help="goal zone centre in metres (repeat for split; None: random)",
    )
    p.add_argument("--goal-size", type=float, default=2 * GOAL_HALF_SIZE, help="goal zone side, m")
    p.add_argument(
        "--pile",
        type=float,
        nargs=2,
        metavar=("X", "Y"),
        help="pile centre in metres, the scene posed as given (needs --goal but for spread; "
        "None: random)",
    )
    add_workspace_argument(p)
    p.add_argument("--checkpoint", help="model checkpoint (None: the shipped one)")
    p.add_argument("--out", default="plan_out", help="output folder")
    p.add_argument(
        "--observation",
        choices=("segmentation", "camera", "image"),
        default="segmentation",
        help="the planner's field: the simulator's segmentation render, its RGB-D camera's "
        "perceived field, or a photo (--image, --calibration: one push, no simulator)",
    )
    g = p.add_argument_group("from a photo (--observation image)")
    g.add_argument("--image", help="RGB image of the workspace (PNG, JPEG, ...)")
    g.add_argument("--calibration", help="that camera's calibration JSON (nfd-calibrate)")
    g.add_argument(
        "--depth",
        help="depth image of the same view: .npy in metres or 16-bit PNG in millimetres "
        "(needs a calibration with intrinsics and table plane)",
    )
    g.add_argument(
        "--color",
        type=int,
        nargs=6,
        default=[*OBJECT_HSV[0], *OBJECT_HSV[1]],
        metavar=("H", "S", "V", "H", "S", "V"),
        help="the objects' colour: lower and upper HSV bounds in OpenCV units (H 0-179, "
        "S and V 0-255; a lower H above the upper wraps round red)",
    )
    g.add_argument(
        "--min-height",
        type=float,
        default=MIN_HEIGHT,
        help="with --depth: object points lie at least this high above the table, m",
    )
    g.add_argument(
        "--plane-height",
        type=float,
        default=0.0,
        help="warp the plane this high above the table (the objects' tops), m; needs "
        "intrinsics and table plane in the calibration",
    )
    add_weight_argument(p)
    add_threads_argument(p, cpu_count())
    add_device_argument(p)
    return p


def _check_observation_options(args) -> None:
    image = args.observation == "image"
    given = [f"--{k}" for k in ("image", "calibration", "depth") if getattr(args, k)]
    if not image and given:
        raise ValueError(f"{', '.join(given)} need --observation image")
    if image and not (args.image and args.calibration):
        raise ValueError("--observation image needs --image and --calibration")
    if image and args.obstacles:
        raise ValueError("--obstacles places a simulated cylinder; a photo has its own scene")
    if image and args.planner not in (*PLANNERS, *LEARNED_POLICIES):  # the field alone
        raise ValueError(
            f"--planner {args.planner} needs the true object positions: a photo has none"
        )
    if args.pile is not None and image:
        raise ValueError("--pile poses a simulated pile; a photo has its own")
    if args.pile is not None and args.obstacles:
        raise ValueError("--pile poses the scene as given, without an obstacle: drop --obstacles")
    if args.pile is not None and args.task != "spread" and not args.goal:
        raise ValueError(
            f"--pile poses the scene as given: give the {args.task} goal zone(s) with --goal X Y"
        )
    if image and args.task != "spread" and not args.goal:
        raise ValueError(f"--observation image: give the {args.task} goal zone(s) with --goal X Y")


def _main(args, command: str) -> int:
    import numpy as np

    from ..atomic_io import atomic_write_json
    from ..planning import Task, config_for_model, model_on_grid
    from ..planning.ahead import loop_seconds
    from ..policies import check_task
    from ..scene import check_goal

    _check_observation_options(args)
    check_task(args.planner, args.task)
    if args.split:  # every episode's trial lies in the split
        scene_seed(args.split, args.seed)
        scene_seed(args.split, args.seed + args.episodes - 1)
    sides = None if args.workspace is None else workspace_sides(args.workspace)
    set_threads(args.threads)
    num_objects = args.num_objects or {"disk": 1, "beans": 300}.get(args.objects, 50)
    model = planning_model(args.checkpoint, args.device)
    cfg = config_for_model(model, planner=args.planner, **planner_options(args), seed=args.seed)
    policy = _policy(cfg)
    if cfg.seeded:
        check_task(cfg.init, args.task)
    weights = parse_weights(args.weight)
    if args.pusher_length is not None:
        if not args.pusher_length > 0:
            raise ValueError(f"--pusher-length must be positive, got {args.pusher_length}")
        model.pusher_length = float(args.pusher_length)  # render the new blade (paper §4.4)
    if sides is not None:  # the table at the model's resolution: a fully convolutional net
        model = model_on_grid(model, model.grid.with_sides(*sides))
    goals = None
    if args.goal:
        h = args.goal_size / 2
        goals = [
            check_goal({"center": tuple(c), "half_size": (h, h)}, model.grid) for c in args.goal
        ]
        Task(args.task, model.grid, goals, weights=weights)  # the zones fit the task
    if args.observation == "image":
        return _plan_from_image(args, command, model, cfg, goals or [], weights, policy)

    from ..evaluation.episode import check_scene, env_for_model, run_episode
    from ..evaluation.media import save_episode_figure, save_episode_gif

    env = env_for_model(
        model, objects=args.objects, num_objects=num_objects, size_range=args.size_range,
        mass=args.mass, friction=args.friction, drop_friction=args.drop_friction,
        push_speed=args.push_speed, observation=args.observation,
    )

    # a given pile poses the whole scene (check_scene); else goals, if given, join a sampled one
    posed = {"goals": goals}
    if args.pile is not None:
        posed = {"scene": {"pile_center": tuple(args.pile), "goals": goals or [], "obstacles": []}}
        check_scene(posed["scene"], args.task, env.config.grid)
    out = Path(args.out)
    config = {"command": command, "args": vars(args), "planner": asdict(cfg),
              "policy": policy, "env": env.config.to_dict()}  # fmt: skip
    episodes = []
    try:
        for e in range(args.episodes):
            seed, plan_cfg = args.seed + e, cfg
            if args.split:  # as trial seed+e of an evaluation: its scene and planner seeds
                seed, plan_cfg = (
                    scene_seed(args.split, args.seed + e),
                    replace(cfg, seed=args.seed + e),
                )
            rec = run_episode(
                env, model, args.task, plan_cfg, seed, args.pushes, args.obstacles,
                keep_frames=True, weights=weights, stop_at_success=not args.keep_going,
                **posed,
            )  # fmt: skip
            print(f"episode {e} (seed {seed}, {args.task}, {args.planner}):", flush=True)
            for p in rec["pushes"]:
                if p.get("stay"):
                    print(
                        f"  push {p['push']}: stay (no push is predicted to lower the plan cost "
                        f"{p['still_cost']:.1f}); planning {p['planning_time']:.2f} s",
                        flush=True,
                    )
                    continue
                gain = ""
                if p.get("predicted_gain") is not None:
                    gain = f"  gain predicted {p['predicted_gain']:.1f} / real {p['realised_gain']:.1f}"
                ahead = "" if p.get("ahead_time") is None else f" (ahead {p['ahead_time']:.2f} s)"
                print(
                    f"  push {p['push']}: normalized cost {p['normalized_cost']:.4f}  success "
                    f"{p['success']:.3f}  planning {p['planning_time']:.2f} s{ahead}"
                    + gain
                    + ("  (blocked)" if p["blocked"] else ""),
                    flush=True,
                )
            if (loop := loop_seconds(rec["pushes"])) and len(loop) > 1:
                how = "planned ahead" if plan_cfg.ahead_iters is not None else "sequential"
                print(f"  loop time a push with a robot executing at the env's speed ({how}): "
                      f"median {statistics.median(loop[1:]):.2f} s after the first "
                      f"{loop[0]:.2f} s", flush=True)  # fmt: skip
            if rec.get("stopped", {}).get("why") == "success":
                print(f"  all objects in: stopped after push {rec['stopped']['push']}", flush=True)
            if e == 0:  # once the first episode ran: a refusal in its set-up writes nothing
                atomic_write_json(out / "config.json", config)
            png, gif = out / f"episode_{e}.png", out / f"episode_{e}.gif"
            save_episode_figure(rec, model.grid, png)
            save_episode_gif(rec, model.grid, gif)
            print(f"wrote {png} and {gif}", flush=True)
            if env.rgbd is not None:  # the camera's last view: a photo for the image path
                from ..perception import write_rgb

                photo = out / f"camera_{e}.png"
                write_rgb(photo, env.rgbd.render(env.client)[0])
                env.rgbd.calibration().save(out / "camera_calibration.json")
                print(f"wrote {photo} and {out / 'camera_calibration.json'}", flush=True)
            episodes.append({k: v for k, v in rec.items() if k not in ("frames", "frame_poses")})
    finally:
        env.close()
    atomic_write_json(
        out / "episodes.json",
        {
            "planner": cfg.planner,
            "mean_final_normalized_cost": float(
                np.mean([r["pushes"][-1]["normalized_cost"] for r in episodes])
            ),
            "mean_final_success": float(np.mean([r["pushes"][-1]["success"] for r in episodes])),
            "episodes": episodes,
        },
    )
    print(f"wrote {out / 'episodes.json'}")
    return 0


def _policy(cfg: PlannerConfig) -> dict | None:
    """The learned policy ``cfg`` runs (None where it runs none): its file, the shipped one
    where ``--policy-checkpoint`` names none, and tag, printed and kept in the outputs. A
    missing or damaged one fails here, before anything is written."""
    if not cfg.uses_policy:
        return None
    from ..policies.learned import load_learned, policy_file, policy_tag

    name = cfg.learned_policy
    check_checkpoint_file(cfg.policy_checkpoint, "--policy-checkpoint")
    load_learned(name, cfg.policy_checkpoint)
    policy = {
        "policy": name,
        "checkpoint": str(policy_file(name, cfg.policy_checkpoint)),
        "tag": policy_tag(name, cfg.policy_checkpoint),
    }
    print(f"learned policy: {policy['checkpoint']} ({policy['tag']})", flush=True)
    return policy


def _plan_from_image(
    args, command: str, model, cfg, goals: list[dict], weights, policy: dict | None
) -> int:
    """One push planned on the field of a photo, written for a robot controller."""
    import torch

    from ..atomic_io import atomic_write_json
    from ..evaluation.media import save_plan_figure
    from ..execution import push_file
    from ..perception import Calibration, density_from_image, read_depth, read_rgb
    from ..planning import Task
    from ..policies import Observation, check_task, make_planner

    calib = Calibration.load(args.calibration)
    calib.check_grid(model.grid)
    rgb = read_rgb(args.image)
    depth = read_depth(args.depth) if args.depth else None
    field = density_from_image(
        rgb,
        calib,
        model.grid,
        depth=depth,
        color=(tuple(args.color[:3]), tuple(args.color[3:])),
        min_height=args.min_height,
        plane_height=args.plane_height,
    )
    task = Task(args.task, model.grid, goals, weights=weights)
    if cfg.seeded:
        check_task(cfg.init, args.task)
    plan = make_planner(cfg.planner, model, cfg).plan(Observation(field), task, cfg, args.seed)
    cost0 = float(task.eval_cost(torch.from_numpy(field).double()))
    doc = push_file(
        plan.waypoints.numpy(),
        model.grid,
        pusher_length=model.pusher_length,
        pusher_thickness=model.pusher_thickness,
        push_speed=args.push_speed,
        command=command,
        image=str(args.image),
        calibration=str(args.calibration),
        depth=None if args.depth is None else str(args.depth),
        task=args.task,
        goals=[{"center": list(g["center"]), "half_size": list(g["half_size"])} for g in goals],
        planner=asdict(cfg),
        policy=policy,
        field_mass_pixels=float(field.sum()),
        eval_cost=cost0,
        predicted_plan_cost=plan.predicted_cost,
        feasible=plan.feasible,
        planning_time=plan.planning_time,
    )
    out = Path(args.out)
    atomic_write_json(out / "plan.json", doc)
    save_plan_figure(field, plan.waypoints.numpy(), goals, model.grid, out / "plan.png")
    predicted = "none" if plan.predicted_cost is None else f"{plan.predicted_cost:.2f}"
    print(
        f"planned one {args.planner} push on {args.image}: evaluation cost {cost0:.2f}, "
        f"predicted plan cost {predicted}, {len(doc['waypoints'])} waypoints "
        f"over {doc['duration']:.2f} s, planning {plan.planning_time:.2f} s"
    )
    print(f"wrote {out / 'plan.json'} and {out / 'plan.png'}")
    return 0


main = entry_point(build_parser, _main, "plan.py")

if __name__ == "__main__":
    sys.exit(main())
