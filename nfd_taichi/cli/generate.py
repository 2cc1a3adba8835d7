"""Generate the random-push transition dataset (HDF5), or with ``expert`` first the scripted
expert's gather pushes (imitation data for the Transporter-style policy).

    nfd-generate --out data/train.h5 --transitions 24000 --seed 0 --workers 2
    nfd-generate --out data/train.h5 --transitions 24000 --seed 0 --workers 2 --resume
    nfd-generate --out data/train.h5 --transitions 24000 --seed 0 --ray --address auto

    nfd-generate expert --out data/expert_1k.h5 --pushes 1000 --workers 2

A killed run loses at most the episode in flight; --resume continues it, on either backend.
The same seed gives the same bytes for any backend and worker count. The resolved settings
are the file's ``meta`` attribute.
"""

from __future__ import annotations

import json
import sys

from ..data.generate import PushConfig
from ..sim.env import DEFAULT_SIZES, EnvConfig
from .common import (
    DROP_FRICTION_HELP,
    FRICTION_HELP,
    add_backend_arguments,
    backend_from_args,
    entry_point,
    make_parser,
    non_negative_float,
    positive_float,
    positive_int,
    size_range,
    unit_fraction,
)


def build_parser():
    e, p_ = EnvConfig(), PushConfig()
    p = make_parser(__doc__)
    p.add_argument("--out", required=True, help="output .h5 path")
    p.add_argument(
        "--transitions", type=positive_int, required=True, help="at least this many rows"
    )
    p.add_argument("--seed", type=int, default=0, help="dataset seed (episode e: seed, e)")
    p.add_argument("--resume", action="store_true", help="continue a killed or finished run")
    p.add_argument(
        "--objects", default=e.objects, choices=sorted(DEFAULT_SIZES), help="object kind"
    )
    p.add_argument("--num-objects", type=positive_int, default=e.num_objects, help="objects")
    p.add_argument("--pile-spread", type=float, default=e.pile_spread, help="pile radius, m")
    p.add_argument("--pusher-length", type=float, default=e.pusher_length, help="blade length, m")
    p.add_argument("--size-range", type=size_range, metavar="LO-HI",
                   help="draw each object's size in LO-HI m, e.g. 0.006-0.015")  # fmt: skip
    p.add_argument("--mass", type=positive_float, default=e.mass, help="object mass, kg")
    p.add_argument("--friction", type=non_negative_float, default=e.friction, help=FRICTION_HELP)
    p.add_argument("--drop-friction", type=non_negative_float, metavar="FRICTION",
                   help=DROP_FRICTION_HELP + "; with --draw-physics, the drawn friction")  # fmt: skip
    p.add_argument("--pushes-per-episode", type=positive_int, default=p_.pushes_per_episode,
                   help="pushes between scene resets")  # fmt: skip
    p.add_argument("--spacing", type=float, default=p_.waypoint_spacing,
                   help="waypoint spacing along a push, m")  # fmt: skip
    p.add_argument("--endgame", action="store_true",
                   help="endgame scenes: the pile with a few objects apart, pushed at it")  # fmt: skip
    p.add_argument("--obstacles", type=unit_fraction, default=p_.obstacle_fraction, metavar="SHARE",
                   help="this share of the episodes places a cylinder or box beside the pile "
                   "(rows then hold its mask, `obstacle`); pushes keep the blade off it")  # fmt: skip
    p.add_argument("--draw-physics", action="store_true",
                   help="draw each episode's friction (0.1-1), mass (x0.1-x10), object kind, "
                   "count and sizes (data.physics.PhysicsRanges); rows carry it as `physics`; "
                   "--objects and --num-objects are then drawn")  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_backend_arguments(p, "episodes")
    return p


EXPERT_DOC = """Record the scripted expert's gather pushes (true object positions) in the pybullet
scene: per push the observed field, goal and obstacle masks, start and end pose, scene seed.

    nfd-generate expert --out data/expert_1k.h5 --pushes 1000 --workers 2
    nfd-generate expert --out data/expert_1k.h5 --pushes 1000 --resume

Episode e is the gather scene of scene seed FIRST_SEED + e (default 2**31, disjoint from the
dev/test splits and the random-push data), with an obstacle on odd episodes. A killed run
loses at most the episode in flight; --resume continues it. The same settings give the same
bytes for any backend and worker count.
"""


def build_expert_parser():
    from ..data.expert import OBSTACLE_MODES, ExpertDataConfig

    e, d = EnvConfig(), ExpertDataConfig()
    p = make_parser(EXPERT_DOC)
    p.prog = f"{p.prog} expert"
    p.add_argument("--out", required=True, help="output .h5 path")
    p.add_argument("--pushes", type=positive_int, required=True, help="at least this many rows")
    p.add_argument("--resume", action="store_true", help="continue a killed or finished run")
    p.add_argument("--pushes-per-episode", type=positive_int, default=d.pushes_per_episode,
                   help="expert pushes at most a scene (fewer once all is gathered)")  # fmt: skip
    p.add_argument("--obstacles", choices=OBSTACLE_MODES, default=d.obstacles,
                   help="an obstacle on odd episodes, on none or on all")  # fmt: skip
    p.add_argument("--first-seed", type=int, default=d.first_seed,
                   help="scene seed of episode 0 (the dev/test splits are refused)")  # fmt: skip
    p.add_argument(
        "--objects", default=e.objects, choices=sorted(DEFAULT_SIZES), help="object kind"
    )
    p.add_argument("--num-objects", type=positive_int, default=e.num_objects, help="objects")
    p.add_argument("--pusher-length", type=float, default=e.pusher_length, help="blade length, m")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_backend_arguments(p, "episodes")
    return p


def _expert(args, command: str) -> int:
    from ..data.expert import ExpertDataConfig, generate_expert_dataset

    env_cfg = EnvConfig(
        objects=args.objects, num_objects=args.num_objects, pusher_length=args.pusher_length
    )
    data_cfg = ExpertDataConfig(
        pushes_per_episode=args.pushes_per_episode,
        obstacles=args.obstacles,
        first_seed=args.first_seed,
    )
    backend = backend_from_args(args)
    try:
        stats = generate_expert_dataset(
            args.out, args.pushes, resume=args.resume, env_cfg=env_cfg, data_cfg=data_cfg,
            progress=not args.no_progress, backend=backend,
        )  # fmt: skip
    finally:
        backend.shutdown()
    print(json.dumps(stats, indent=1), flush=True)
    return 0


def _main(args, command: str) -> int:
    from ..data.generate import generate_dataset
    from ..data.physics import PhysicsRanges

    if args.draw_physics:
        default = EnvConfig()
        fixed = [f"--{k.replace('_', '-')}" for k in ("size_range", "mass", "friction")
                 if getattr(args, k) != getattr(default, k)]  # fmt: skip
        if fixed:
            raise ValueError(f"--draw-physics draws the physics: drop {', '.join(fixed)}")
    env_cfg = EnvConfig(
        objects=args.objects,
        num_objects=args.num_objects,
        pile_spread=args.pile_spread,
        pusher_length=args.pusher_length,
        size_range=args.size_range,
        mass=args.mass,
        friction=args.friction,
        drop_friction=args.drop_friction,
    )
    push_cfg = PushConfig(waypoint_spacing=args.spacing, pushes_per_episode=args.pushes_per_episode,
                          endgame=args.endgame, obstacle_fraction=args.obstacles)  # fmt: skip
    backend = backend_from_args(args)
    try:
        stats = generate_dataset(
            args.out,
            args.transitions,
            seed=args.seed,
            resume=args.resume,
            env_cfg=env_cfg,
            push_cfg=push_cfg,
            progress=not args.no_progress,
            backend=backend,
            ranges=PhysicsRanges() if args.draw_physics else None,
        )
    finally:
        backend.shutdown()
    print(json.dumps(stats, indent=1), flush=True)
    return 0


_random_main = entry_point(build_parser, _main, "generate_data.py")
_expert_main = entry_point(build_expert_parser, _expert, "generate_data.py expert")


def main(argv: list[str] | None = None) -> int:
    """The random-push dataset, or with ``expert`` first the expert pushes."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["expert"]:
        return _expert_main(argv[1:])
    return _random_main(argv)


if __name__ == "__main__":
    sys.exit(main())
