"""Closed-loop pile pushing in pybullet with a planner through the learned field dynamics.

    nfd-plan                                      # one gather episode, the shipped model
    nfd-plan --task split --planner curve --obstacles --episodes 3

Prints per push the normalized cost, success and planning time; writes OUT/episode_K.png
(field, goal, executed pushes), OUT/episode_K.gif, OUT/config.json (the resolved settings)
and OUT/episodes.json (every push: planner, timings, metrics, waypoints, goal zones in
metres, final object poses).
"""

from __future__ import annotations

import sys
from dataclasses import asdict, replace
from pathlib import Path

from ..evaluation.seeds import SPLITS, scene_seed
from ..planning import PlannerConfig
from ..scene import GOAL_HALF_SIZE, TASKS
from .common import (
    PLANNERS,
    add_planner_arguments,
    add_threads_argument,
    cpu_count,
    entry_point,
    make_parser,
    planner_options,
    planning_model,
    positive_int,
    set_threads,
)


def build_parser():
    p = make_parser(__doc__)
    p.add_argument("--task", choices=TASKS, default="gather", help="what to do with the pile")
    p.add_argument("--obstacles", action="store_true", help="a cylinder between pile and goal")
    p.add_argument(
        "--planner", choices=PLANNERS, default=PlannerConfig.planner, help="rs | opt | curve"
    )
    add_planner_arguments(p)
    p.add_argument(
        "--episodes", type=positive_int, default=1, help="episodes (seeds seed, seed+1, ...)"
    )
    p.add_argument("--pushes", type=positive_int, default=10, help="pushes per episode")
    p.add_argument(
        "--seed", type=int, default=0, help="scene and planner seed of the first episode"
    )
    p.add_argument(
        "--split",
        choices=sorted(SPLITS),
        help="episode k is trial seed+k of this seed split (an evaluation's scene and planner seeds)",
    )
    p.add_argument(
        "--objects", choices=("cubes", "octahedra", "disk"), default="cubes", help="object kind"
    )
    p.add_argument(
        "--num-objects", type=positive_int, default=None, help="objects (None: 50, 1 for disk)"
    )
    p.add_argument(
        "--pusher-length", type=float, default=None, help="blade length, m (None: the model's)"
    )
    p.add_argument(
        "--goal",
        type=float,
        nargs=2,
        action="append",
        metavar=("X", "Y"),
        help="goal zone centre in metres (repeat for split; None: random)",
    )
    p.add_argument("--goal-size", type=float, default=2 * GOAL_HALF_SIZE, help="goal zone side, m")
    p.add_argument("--checkpoint", help="model checkpoint (None: the shipped one)")
    p.add_argument("--out", default="plan_out", help="output folder")
    add_threads_argument(p, cpu_count())
    return p


def _main(args, command: str) -> int:
    import numpy as np

    from ..atomic_io import atomic_write_json
    from ..evaluation.episode import env_for_model, run_episode
    from ..evaluation.media import save_episode_figure, save_episode_gif
    from ..planning import Task, config_for_model
    from ..scene import check_goal

    set_threads(args.threads)
    num_objects = args.num_objects or (1 if args.objects == "disk" else 50)
    model = planning_model(args.checkpoint)
    cfg = config_for_model(model, planner=args.planner, **planner_options(args), seed=args.seed)
    if args.pusher_length is not None:
        if not args.pusher_length > 0:
            raise ValueError(f"--pusher-length must be positive, got {args.pusher_length}")
        model.pusher_length = float(args.pusher_length)  # render the new blade (paper §4.4)
    goals = None
    if args.goal:
        h = args.goal_size / 2
        goals = [
            check_goal({"center": tuple(c), "half_size": (h, h)}, model.grid) for c in args.goal
        ]
        Task(args.task, model.grid, goals)  # the right number of zones for the task
    env = env_for_model(model, objects=args.objects, num_objects=num_objects)

    out = Path(args.out)
    atomic_write_json(
        out / "config.json",
        {
            "command": command,
            "args": vars(args),
            "planner": asdict(cfg),
            "env": env.config.to_dict(),
        },
    )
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
                keep_frames=True, goals=goals,
            )  # fmt: skip
            print(f"episode {e} (seed {seed}, {args.task}, {args.planner}):", flush=True)
            for p in rec["pushes"]:
                print(
                    f"  push {p['push']}: normalized cost {p['normalized_cost']:.4f}  success "
                    f"{p['success']:.3f}  planning {p['planning_time']:.2f} s"
                    + ("  (blocked)" if p["blocked"] else ""),
                    flush=True,
                )
            png, gif = out / f"episode_{e}.png", out / f"episode_{e}.gif"
            save_episode_figure(rec, model.grid, png)
            save_episode_gif(rec, model.grid, gif)
            print(f"wrote {png} and {gif}", flush=True)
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


main = entry_point(build_parser, _main, "plan.py")

if __name__ == "__main__":
    sys.exit(main())
