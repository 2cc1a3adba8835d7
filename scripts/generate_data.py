"""Generate the random-push transition dataset (HDF5).

    python scripts/generate_data.py --out data/train.h5 --transitions 24000 --seed 0 --workers 2
    python scripts/generate_data.py --out data/train.h5 --transitions 24000 --seed 0 --workers 2 --resume

A killed run loses at most the episode in flight; ``--resume`` continues it. The same seed
gives the same bytes for any worker count.
"""

from __future__ import annotations

import argparse
import json
import sys

from nfd_taichi.datagen import PushConfig, generate_dataset
from nfd_taichi.sim.env import EnvConfig


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--out", required=True, help="output .h5 path")
    parser.add_argument("--transitions", type=int, required=True, help="at least this many rows")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--resume", action="store_true", help="continue a killed or finished run")
    parser.add_argument("--objects", default="cubes", choices=("cubes", "octahedra", "disk"))
    parser.add_argument("--num-objects", type=int, default=50)
    parser.add_argument("--pile-spread", type=float, default=0.04, help="pile radius (m)")
    parser.add_argument("--pusher-length", type=float, default=0.05)
    parser.add_argument("--pushes-per-episode", type=int, default=5)
    parser.add_argument("--spacing", type=float, default=0.015, help="waypoint spacing (m)")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    env_cfg = EnvConfig(
        objects=args.objects,
        num_objects=args.num_objects,
        pile_spread=args.pile_spread,
        pusher_length=args.pusher_length,
    )
    push_cfg = PushConfig(waypoint_spacing=args.spacing, pushes_per_episode=args.pushes_per_episode)
    stats = generate_dataset(
        args.out,
        args.transitions,
        seed=args.seed,
        workers=args.workers,
        resume=args.resume,
        env_cfg=env_cfg,
        push_cfg=push_cfg,
        progress=not args.no_progress,
    )
    print(json.dumps(stats, indent=1), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
