"""Closed-loop pile pushing in pybullet with a planner through the learned field dynamics.

    python scripts/plan.py                                   # one gather episode, shipped model
    python scripts/plan.py --task split --planner curve --obstacles --episodes 3 --json run.json

Prints per push the normalized cost, success and planning time; writes ``OUT/episode_K.png``
(field, goal, executed pushes) and ``OUT/episode_K.gif``; ``--json`` holds every episode and
push (planner, timings, metrics, waypoints, goal zones in metres, final object poses).
Bad input → a message on stderr and exit status 2, with nothing written.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from nfd_taichi.atomic_io import atomic_write_json
from nfd_taichi.planning import (
    PLANNERS,
    PlannerConfig,
    add_planner_arguments,
    config_for_model,
    env_for_model,
    planner_options,
    run_episode,
)
from nfd_taichi.tasks import GOAL_HALF_SIZE, TASKS


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--task", choices=TASKS, default="gather")
    p.add_argument("--obstacles", action="store_true", help="a cylinder between pile and goal")
    p.add_argument("--planner", choices=PLANNERS, default="opt")
    add_planner_arguments(p)
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--pushes", type=int, default=10, help="pushes per episode")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--objects", choices=("cubes", "octahedra", "disk"), default="cubes")
    p.add_argument("--num-objects", type=int, default=None, help="default 50 (1 for disk)")
    p.add_argument("--pusher-length", type=float, default=None, help="metres (default: model's)")
    p.add_argument(
        "--goal",
        type=float,
        nargs=2,
        action="append",
        metavar=("X", "Y"),
        help="goal zone centre in metres (repeat for split); default random",
    )
    p.add_argument("--goal-size", type=float, default=2 * GOAL_HALF_SIZE, help="zone side (m)")
    p.add_argument("--checkpoint", help="model checkpoint (default: the shipped one)")
    p.add_argument("--out", default="plan_out", help="folder for the PNG and GIF")
    p.add_argument("--json", help="write all episodes to this JSON file")
    p.add_argument(
        "--threads",
        type=int,
        default=os.cpu_count() or 1,
        help="torch threads (default: one per core; 1 is faster on a busy machine)",
    )
    return p.parse_args(argv)


def fail(message: str) -> int:
    print(f"plan.py: error: {message}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import numpy as np
    import torch

    from nfd_taichi.episode_media import save_episode_figure, save_episode_gif
    from nfd_taichi.model import NFDModel
    from nfd_taichi.tasks import Task, check_goal

    if args.num_objects is None:
        args.num_objects = 1 if args.objects == "disk" else 50
    if args.samples is None:
        args.samples = PlannerConfig(planner=args.planner).samples
    for name in ("samples", "refine", "episodes", "pushes", "num_objects", "threads"):
        if getattr(args, name) < 1:
            return fail(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
    if args.iters < 0:
        return fail(f"--iters must be non-negative, got {args.iters}")
    torch.set_num_threads(args.threads)
    try:
        model = NFDModel.load(args.checkpoint) if args.checkpoint else NFDModel.pretrained()
        cfg = config_for_model(
            model,
            planner=args.planner,
            **planner_options(args),
            seed=args.seed,
        )
        for p in model.parameters():
            p.requires_grad_(False)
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
            Task(args.task, model.grid, goals)  # right number of zones for the task
        env = env_for_model(model, objects=args.objects, num_objects=args.num_objects)
    except ValueError as e:
        return fail(str(e))

    out = Path(args.out)
    episodes, media = [], []
    for e in range(args.episodes):
        seed = args.seed + e
        rec = run_episode(
            env,
            model,
            args.task,
            cfg,
            seed,
            args.pushes,
            args.obstacles,
            keep_frames=True,
            goals=goals,
        )
        print(f"episode {e} (seed {seed}, {args.task}, {args.planner}):", flush=True)
        for p in rec["pushes"]:
            print(
                f"  push {p['push']}: normalized cost {p['normalized_cost']:.4f}  success "
                f"{p['success']:.3f}  planning {p['planning_time']:.2f} s"
                + ("  (blocked)" if p["blocked"] else ""),
                flush=True,
            )
        media.append((rec, out / f"episode_{e}.png", out / f"episode_{e}.gif"))
        episodes.append({k: v for k, v in rec.items() if k != "frames"})
    env.close()
    for rec, png, gif in media:
        save_episode_figure(rec, model.grid, png)
        save_episode_gif(rec, model.grid, gif)
        print(f"wrote {png} and {gif}")
    if args.json:
        summary = {
            "planner": cfg.planner,
            "config": vars(args),
            "grid": model.grid.to_dict(),
            "mean_final_normalized_cost": float(
                np.mean([r["pushes"][-1]["normalized_cost"] for r in episodes])
            ),
            "mean_final_success": float(np.mean([r["pushes"][-1]["success"] for r in episodes])),
            "episodes": episodes,
        }
        atomic_write_json(args.json, summary)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
