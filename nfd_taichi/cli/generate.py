"""Generate the random-push transition dataset (HDF5).

    nfd-generate --out data/train.h5 --transitions 24000 --seed 0 --workers 2
    nfd-generate --out data/train.h5 --transitions 24000 --seed 0 --workers 2 --resume
    nfd-generate --out data/train.h5 --transitions 24000 --seed 0 --ray --address auto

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
    add_backend_arguments,
    backend_from_args,
    entry_point,
    make_parser,
    positive_int,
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
    p.add_argument("--pushes-per-episode", type=positive_int, default=p_.pushes_per_episode,
                   help="pushes between scene resets")  # fmt: skip
    p.add_argument("--spacing", type=float, default=p_.waypoint_spacing,
                   help="waypoint spacing along a push, m")  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_backend_arguments(p, "episodes")
    return p


def _main(args, command: str) -> int:
    from ..data.generate import generate_dataset

    env_cfg = EnvConfig(
        objects=args.objects,
        num_objects=args.num_objects,
        pile_spread=args.pile_spread,
        pusher_length=args.pusher_length,
    )
    push_cfg = PushConfig(waypoint_spacing=args.spacing, pushes_per_episode=args.pushes_per_episode)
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
        )
    finally:
        backend.shutdown()
    print(json.dumps(stats, indent=1), flush=True)
    return 0


main = entry_point(build_parser, _main, "generate_data.py")

if __name__ == "__main__":
    sys.exit(main())
