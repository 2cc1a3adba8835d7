"""Train the NFD U-Net on a transition dataset (split by episode, MSE, Adam).

    python scripts/train.py --data data/train.h5 --out runs/nfd --epochs 12
    python scripts/train.py --data data/train.h5 --out runs/nfd --epochs 12 --resume
    python scripts/train.py ... --export nfd_taichi/checkpoints/nfd_default.pt

Writes ``OUT/last.pt`` (resumable) every epoch, ``OUT/best.pt`` on the best validation MSE,
``OUT/history.json``; ``--export`` copies best.pt there at the end (atomically).
"""

from __future__ import annotations

import argparse
import json
import sys

import torch

from nfd_taichi.model import NFDModel
from nfd_taichi.training import TrainConfig, train_nfd


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--data", required=True, help="HDF5 transition dataset")
    parser.add_argument("--out", required=True, help="run folder for checkpoints")
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--val-fraction", type=float, default=0.1)
    parser.add_argument("--augment", action="store_true", help="D4 symmetry augmentation")
    parser.add_argument("--max-transitions", type=int, help="train on this many (whole episodes)")
    parser.add_argument("--max-steps", type=int, help="stop after this many gradient steps")
    parser.add_argument("--channels", type=int, nargs=3, default=(6, 12, 24))
    parser.add_argument("--head", choices=("gated", "absolute"), default="gated")
    parser.add_argument("--threads", type=int, help="torch CPU threads")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    parser.add_argument("--export", help="copy the best checkpoint here when done")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    config = TrainConfig(
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        val_fraction=args.val_fraction,
        augment=args.augment,
        max_transitions=args.max_transitions,
        max_steps=args.max_steps,
        channels=tuple(args.channels),
        head=args.head,
        extra={"data": args.data, "command": " ".join(sys.argv)},
    )
    _, result = train_nfd(args.data, config, args.out, args.resume, not args.no_progress)
    print(json.dumps({"best_val_mse": result["best_val_mse"], "steps": result["global_step"]}))
    if args.export:
        NFDModel.load(f"{args.out}/best.pt").save(args.export)
        print(f"exported {args.out}/best.pt -> {args.export}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
