"""Locality analysis (paper Fig. 3): correlation functions C(d), Ĉ(d) and lengths ξ.

    python scripts/correlation.py --data data/train.h5 --out docs/figures
    python scripts/correlation.py                      # no data: generates a small one first

Prints a table of ξ per curve, writes <out>/correlation.png (curves, exp(-d/ξ) fits, 1/e line)
and <out>/correlation.json (binned values and fits). Logic: ``nfd_taichi.correlation``.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
from pathlib import Path

from nfd_taichi.correlation import analyse, format_table, plot_curves, small_dataset, write_json
from nfd_taichi.dataset import TransitionDataset
from nfd_taichi.model import DEFAULT_CHECKPOINT


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--data", help="transition dataset (.h5); default: generate a small one")
    parser.add_argument("--samples", type=int, help="transitions used for C(d) (default: all)")
    parser.add_argument("--bins", type=int, default=32, help="distance bins (default 32)")
    parser.add_argument(
        "--max-distance",
        type=float,
        help="largest binned distance, m (default: half the workspace)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--seeds", type=int, default=3, help="random initialisations per model")
    parser.add_argument("--model-samples", type=int, default=256, help="Jacobian rows per seed")
    parser.add_argument(
        "--wrt",
        choices=("r_t1", "r_t"),
        default="r_t1",
        help="model Jacobian input: r(x_t+1) (= ∂/∂ȧ at fixed r(x_t), default) or r(x_t)",
    )
    parser.add_argument("--out", default="correlation_out", help="output folder")
    parser.add_argument(
        "--checkpoint", help=f"trained NFD model (default: {DEFAULT_CHECKPOINT.name} if shipped)"
    )
    parser.add_argument("--no-trained", action="store_true", help="skip the trained-model curve")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)

    out = Path(args.out)
    data = args.data or small_dataset(
        out / "generated_small.h5", seed=args.seed, progress=not args.no_progress
    )
    checkpoint = args.checkpoint
    if checkpoint is None and not args.no_trained and DEFAULT_CHECKPOINT.exists():
        checkpoint = DEFAULT_CHECKPOINT
    if args.no_trained:
        checkpoint = None
    curves, fits = analyse(
        TransitionDataset(data),
        samples=args.samples,
        bins=args.bins,
        seed=args.seed,
        seeds=args.seeds,
        model_samples=args.model_samples,
        checkpoint=checkpoint,
        max_distance=args.max_distance,
        wrt=args.wrt,
        progress=not args.no_progress,
    )
    print(format_table(curves, fits))
    command = "python scripts/correlation.py " + " ".join(
        argv if argv is not None else sys.argv[1:]
    )
    extra = {
        "command": command.strip(),
        "data": os.fspath(data),
        "checkpoint": checkpoint and os.path.relpath(checkpoint),
        "checkpoint_sha256": checkpoint
        and hashlib.sha256(Path(checkpoint).read_bytes()).hexdigest(),
    }
    write_json(out / "correlation.json", curves, fits, extra)
    plot_curves(out / "correlation.png", curves, fits)
    print(f"wrote {out / 'correlation.png'} and {out / 'correlation.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
