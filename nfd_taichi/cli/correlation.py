"""Locality analysis (paper Fig. 3): correlation functions C(d), Ĉ(d) and lengths ξ.

    nfd-correlation --data data/train.h5 --out docs/results
    nfd-correlation                      # no data: generates a small dataset first

Writes OUT/correlation.png (curves, exp(-d/ξ) fits, 1/e line) and the report
OUT/correlation.{md,json} (table of ξ, binned values and fits).
"""

from __future__ import annotations

import sys

from .common import check_checkpoint_file, entry_point, make_parser, positive_int


def build_parser():
    p = make_parser(__doc__)
    p.add_argument("--data", help="transition dataset (.h5); None: generate a small one in OUT")
    p.add_argument("--samples", type=positive_int, help="transitions used for C(d) (None: all)")
    p.add_argument("--bins", type=positive_int, default=32, help="distance bins")
    p.add_argument(
        "--max-distance", type=float, help="largest binned distance, m (None: half the side)"
    )
    p.add_argument("--seed", type=int, default=0, help="sampling and initialisation seed")
    p.add_argument("--seeds", type=positive_int, default=3, help="random initialisations per model")
    p.add_argument("--model-samples", type=positive_int, default=256, help="Jacobian rows per seed")
    p.add_argument(
        "--wrt",
        choices=("r_t1", "r_t"),
        default="r_t1",
        help="model Jacobian input: r(x_t+1) (∂/∂ȧ at fixed r(x_t)) or r(x_t)",
    )
    p.add_argument("--out", default="correlation_out", help="output folder")
    p.add_argument("--checkpoint", help="trained NFD model (None: the shipped one)")
    p.add_argument("--no-trained", action="store_true", help="skip the trained-model curve")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def _main(args, command: str) -> int:
    import hashlib
    import os
    from pathlib import Path

    from ..analysis.curves import distance_bin_edges
    from ..analysis.locality import analyse
    from ..analysis.report import correlation_table, curve_records, plot_curves
    from ..data.dataset import TransitionDataset
    from ..data.generate import ensure_dataset
    from ..grid import Grid
    from ..models import DEFAULT_CHECKPOINT, NFDModel
    from ..reports import provenance, write_report

    out = Path(args.out)
    checkpoint = None if args.no_trained else Path(args.checkpoint or DEFAULT_CHECKPOINT)
    if checkpoint is not None and not checkpoint.is_file():
        raise ValueError(f"checkpoint {checkpoint} does not exist (--no-trained skips it)")
    dataset = TransitionDataset(args.data) if args.data else None
    grid = dataset.grid if dataset else Grid()  # a generated dataset's
    if checkpoint is not None:  # the model and the binning are checked before data is made
        check_checkpoint_file(checkpoint)
        NFDModel.load(checkpoint, grid)
    distance_bin_edges(grid, args.bins, args.max_distance)
    data = args.data or ensure_dataset(
        out / "generated_small.h5", seed=args.seed, progress=not args.no_progress
    )
    dataset = dataset or TransitionDataset(data)
    curves, fits = analyse(
        dataset,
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
    table = correlation_table(curves, fits)
    print(table)
    data_record = {
        "args": vars(args),
        "data": os.fspath(data),
        "transitions": len(dataset),
        "checkpoint": checkpoint and os.path.relpath(checkpoint),
        "checkpoint_sha256": checkpoint and hashlib.sha256(checkpoint.read_bytes()).hexdigest(),
        "curves": curve_records(curves, fits),
    }
    body = table + "\n![correlation functions](correlation.png)\n"
    prov = provenance(command, {"description": f"transitions of {data} (seed {args.seed})"})
    write_report(out / "correlation", "Locality analysis: C(d) and Ĉ(d)", body, data_record, prov)
    plot_curves(out / "correlation.png", curves, fits)
    print(f"wrote {out / 'correlation.png'} and {out / 'correlation.md'}")
    return 0


main = entry_point(build_parser, _main, "correlation.py")

if __name__ == "__main__":
    sys.exit(main())
