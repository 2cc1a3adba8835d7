"""Train a field dynamics model (the NFD U-Net, or a DVF baseline with ``--model``) on a
transition dataset (split by episode, MSE, Adam), or with ``transporter`` first the
Transporter-style push policy on an expert dataset.

    nfd-train --data data/train.h5 --out runs/nfd --epochs 12
    nfd-train --data data/train.h5 --out runs/dvf --model dvf --epochs 200 --patience 10
    nfd-train --data data/train.h5 --out runs/nfd --epochs 12 --resume
    nfd-train ... --head transport --stay-gate --export nfd_taichi/checkpoints/nfd_transport.pt

Writes OUT/config.json (the resolved settings), OUT/last.pt (resumable) every epoch,
OUT/best.pt on the best validation MSE and OUT/history.json; --export copies best.pt there
at the end (atomically).

    nfd-train transporter --data data/expert_1k.h5 --out runs/transporter_1k.pt
    nfd-train diffusion --data data/expert_10k.h5 --first-pushes 1000 --out runs/diffusion_1k.pt

With ``curves`` first, the learning curves of finished or running runs as a report:

    nfd-train curves runs/dvf runs/dpi runs/transporter_1k.pt --report docs/results/curves
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict

from ..locking import LOCK_NAME, hold_lock
from ..models import MODELS, PARTICLE_MODELS
from ..models.dpi import DPIConfig
from ..models.nfd import HEADS, SKIPS, ModelConfig
from ..training.loop import LR_SCHEDULES, TrainConfig
from .common import (
    add_threads_argument,
    check_checkpoint_file,
    entry_point,
    make_parser,
    positive_int,
    set_threads,
)


def build_parser():
    t, m = TrainConfig(), ModelConfig()
    p = make_parser(__doc__)
    p.add_argument("--data", required=True, help="HDF5 transition dataset")
    p.add_argument("--extra-data", nargs="+", default=[], metavar="H5",
                   help="more transition files (same grid and pusher) whose episodes join the "
                   "training and validation split")  # fmt: skip
    p.add_argument("--model", choices=MODELS + PARTICLE_MODELS, default="nfd",
                   help="which model to train")  # fmt: skip
    p.add_argument("--out", required=True, help="run folder for checkpoints")
    p.add_argument("--epochs", type=positive_int, default=t.epochs, help="epochs")
    p.add_argument("--batch-size", type=positive_int, default=t.batch_size, help="batch size")
    p.add_argument("--lr", type=float, default=t.lr, help="Adam learning rate")
    p.add_argument("--lr-schedule", choices=LR_SCHEDULES, default=t.lr_schedule,
                   help="constant, or cosine decay to 0 over all epochs")  # fmt: skip
    p.add_argument("--seed", type=int, default=t.seed, help="split, order and init seed")
    p.add_argument("--val-fraction", type=float, default=t.val_fraction, help="validation episodes")
    p.add_argument("--augment", action="store_true", help="D4 symmetry augmentation")
    p.add_argument(
        "--max-transitions", type=positive_int, help="train on this many (whole episodes)"
    )
    p.add_argument("--patience", type=positive_int,
                   help="stop once this many epochs bring no better validation score")  # fmt: skip
    p.add_argument("--max-steps", type=positive_int, help="stop after this many gradient steps")
    p.add_argument("--rows", type=positive_int,
                   help="use only the file's first ROWS rows (the split of a file that ended there)")  # fmt: skip
    p.add_argument("--channels", type=positive_int, nargs="+", default=m.channels,
                   help="U-Net widths from full resolution to the bottleneck (each level halves it)")  # fmt: skip
    p.add_argument("--head", choices=HEADS, default=m.head, help="output head")
    p.add_argument("--max-shift", type=float, default=m.max_shift,
                   help="transport head: the largest shift of a pixel's mass a prediction (pixels)")  # fmt: skip
    p.add_argument("--obstacle-input", action="store_true",
                   help="the obstacle mask as a fourth input (data with obstacles: "
                   "generate_data.py --obstacles)")  # fmt: skip
    p.add_argument("--stay-gate", action="store_true",
                   help="transport head: move a predicted share of each pixel's mass, the rest stays")  # fmt: skip
    p.add_argument("--spill-steps", type=int, default=m.spill_steps,
                   help="transport head: rounds of spilling density above 1 to neighbours with room")  # fmt: skip
    p.add_argument("--stem", type=positive_int, default=m.stem,
                   help="run the U-Net at 1/STEM resolution (space-to-depth in, depth-to-space out)")  # fmt: skip
    p.add_argument("--skip", choices=SKIPS, default=m.skip,
                   help="skip connections: concat + double conv (U-Net), or add + one conv")  # fmt: skip
    g = p.add_argument_group("DVF architecture (--model dvf or dvf_improved)")
    g.add_argument("--width", type=positive_int, default=16, help="first conv width")
    g.add_argument("--latent", type=positive_int, default=256, help="bottleneck units")
    d = DPIConfig()
    g = p.add_argument_group("DPI architecture (--model dpi)")
    g.add_argument("--hidden", type=positive_int, default=d.hidden, help="MLP width")
    g.add_argument("--rounds", type=positive_int, default=d.steps, help="message-passing rounds")
    g.add_argument("--radius", type=float, default=d.radius, help="relation radius, m")
    p.add_argument("--unroll", type=positive_int, default=t.unroll,
                   help="train on rollouts of this many consecutive steps of a push (1: single steps)")  # fmt: skip
    p.add_argument("--stride", type=positive_int, default=t.stride,
                   help="predict STRIDE recorded steps of a push at once (waypoints STRIDE× as far apart)")  # fmt: skip
    p.add_argument("--whole-push", action="store_true",
                   help="one prediction a push, from its start to its end (single prediction)")  # fmt: skip
    p.add_argument("--init", help="start from this checkpoint's weights (same architecture)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--export", help="copy the best checkpoint here when done")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_threads_argument(p, None)
    return p


TRANSPORTER_DOC = """Train the Transporter-style push policy by imitation of an expert dataset
(generate_data.py expert): cross-entropy over start pixels and over (rotation, end pixel),
random rotations, early stopping on the held-out scenes' loss; deterministic for a seed.

    nfd-train transporter --data data/expert_1k.h5 --out runs/transporter_1k.pt --threads 2

Writes OUT (the checkpoint: config, best weights, learning curve, data settings) whenever the
validation loss improves, and OUT with .json for its suffix (the learning curve) at the end.
Plan with it: plan.py --planner transporter --policy-checkpoint OUT, or seed NFD with it:
--init transporter --policy-checkpoint OUT (without --policy-checkpoint both run the shipped
nfd_taichi/checkpoints/transporter_1k.pt).
"""


def build_transporter_parser():
    from ..policies.transporter import PolicyTrainConfig, TransporterConfig

    t, n = PolicyTrainConfig(), TransporterConfig()
    p = make_parser(TRANSPORTER_DOC)
    p.prog = f"{p.prog} transporter"
    p.add_argument("--data", required=True, help="HDF5 expert dataset")
    p.add_argument("--out", required=True, help="the policy checkpoint to write (.pt)")
    p.add_argument("--epochs", type=positive_int, default=t.epochs, help="epochs at most")
    p.add_argument("--patience", type=positive_int, default=t.patience,
                   help="stop after this many epochs without a better validation loss")  # fmt: skip
    p.add_argument("--batch-size", type=positive_int, default=t.batch_size, help="batch size")
    p.add_argument("--lr", type=float, default=t.lr, help="Adam learning rate")
    p.add_argument("--weight-decay", type=float, default=t.weight_decay, help="Adam weight decay")
    p.add_argument("--val-fraction", type=float, default=t.val_fraction,
                   help="held-out scenes (episodes)")  # fmt: skip
    p.add_argument("--seed", type=int, default=t.seed, help="split, order, augmentation, init")
    p.add_argument("--no-augment", action="store_true", help="no random rotations")
    p.add_argument("--max-steps", type=positive_int, help="stop after this many gradient steps")
    p.add_argument("--rotations", type=positive_int, default=n.rotations,
                   help="push headings the transport head scores")  # fmt: skip
    p.add_argument("--crop", type=positive_int, default=n.crop, help="query crop, pixels (odd)")
    p.add_argument("--width", type=positive_int, default=n.width,
                   help="U-Net channels at full resolution")  # fmt: skip
    p.add_argument("--features", type=positive_int, default=n.features,
                   help="key and query feature channels")  # fmt: skip
    p.add_argument("--symmetric", action="store_true",
                   help="attention averaged over the four right-angle rotations (exactly "
                   "rotation equivariant, 4x its cost)")  # fmt: skip
    p.add_argument("--resume", action="store_true",
                   help="continue the stopped run of OUT from OUT.last (same settings)")  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_threads_argument(p, None)
    return p


def _transporter(args, command: str) -> int:
    from pathlib import Path

    from ..atomic_io import atomic_write_json
    from ..data.expert import ExpertDataset
    from ..policies.transporter import PolicyTrainConfig, TransporterConfig, train_transporter

    set_threads(args.threads)
    train = PolicyTrainConfig(
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        weight_decay=args.weight_decay,
        val_fraction=args.val_fraction,
        patience=args.patience,
        augment=not args.no_augment,
        seed=args.seed,
        max_steps=args.max_steps,
    )
    net = TransporterConfig(args.rotations, args.crop, args.width, args.features, args.symmetric)
    ds = ExpertDataset(args.data)

    def show(e: dict) -> None:
        print(
            f"epoch {e['epoch']}: train {e['train_loss']:.3f}  val {e['val_loss']:.3f} "
            f"(start {e['val_attention_loss']:.3f}, end {e['val_transport_loss']:.3f}; start "
            f"off by {e['val_start_error_px']:.1f} px, end by {e['val_end_error_px']:.1f} px)  "
            f"{e['seconds']:.0f} s",
            flush=True,
        )

    _, record = train_transporter(
        ds,
        train,
        net,
        args.out,
        not args.no_progress,
        log=show,
        extra={"command": command},
        resume=args.resume,
    )
    atomic_write_json(Path(args.out).with_suffix(".json"), record)
    print(json.dumps({k: record[k] for k in ("best_epoch", "best_val_loss", "parameters")}))
    print(f"wrote {args.out} and {Path(args.out).with_suffix('.json')}")
    return 0


DIFFUSION_DOC = """Train the diffusion push policy by imitation of an expert dataset
(generate_data.py expert): DDPM noise prediction over each expert route's Bezier control
points, random rotations, EMA weights, early stopping on the held-out scenes' loss at fixed
noise; deterministic for a seed.

    nfd-train diffusion --data data/expert_10k.h5 --first-pushes 1000 --out runs/diffusion_1k.pt

Writes OUT (config, best EMA weights, learning curve, data settings) whenever the validation
loss improves, and OUT with .json for its suffix at the end. Plan with it: plan.py --planner
diffusion --policy-checkpoint OUT, or seed NFD with it: --init diffusion (without
--policy-checkpoint both run the shipped nfd_taichi/checkpoints/diffusion_1k.pt).
"""


def build_diffusion_parser():
    from ..policies.diffusion import DiffusionConfig, DiffusionTrainConfig
    from ..policies.diffusion.network import ENCODERS

    t, n = DiffusionTrainConfig(), DiffusionConfig()
    p = make_parser(DIFFUSION_DOC)
    p.prog = f"{p.prog} diffusion"
    p.add_argument("--data", required=True, help="HDF5 expert dataset")
    p.add_argument("--first-pushes", type=positive_int,
                   help="train on the first whole episodes holding this many pushes")  # fmt: skip
    p.add_argument("--out", required=True, help="the policy checkpoint to write (.pt)")
    p.add_argument("--epochs", type=positive_int, default=t.epochs,
                   help="epochs at most (the learning rate decays to 0 over them)")  # fmt: skip
    p.add_argument("--patience", type=positive_int, default=t.patience,
                   help="stop after this many epochs without a better validation loss")  # fmt: skip
    p.add_argument("--batch-size", type=positive_int, default=t.batch_size, help="batch size")
    p.add_argument("--noise-draws", type=positive_int, default=t.noise_draws,
                   help="noisings of each push a step (the scene encoded once)")  # fmt: skip
    p.add_argument("--lr", type=float, default=t.lr, help="AdamW learning rate")
    p.add_argument("--val-fraction", type=float, default=t.val_fraction,
                   help="held-out scenes (episodes)")  # fmt: skip
    p.add_argument("--seed", type=int, default=t.seed, help="split, order, noise, init")
    p.add_argument("--no-augment", action="store_true", help="no random rotations")
    p.add_argument("--max-steps", type=positive_int, help="stop after this many gradient steps")
    p.add_argument("--width", type=positive_int, default=n.width,
                   help="encoder channels at full resolution")  # fmt: skip
    p.add_argument("--hidden", type=positive_int, default=n.hidden, help="denoiser width")
    p.add_argument("--encoder", choices=ENCODERS, default=n.encoder,
                   help="keypoints: spatial-softmax keypoints beside the 1/8-resolution map")  # fmt: skip
    p.add_argument("--sample-steps", type=positive_int, default=n.sample_steps,
                   help="DDIM steps a sample takes")  # fmt: skip
    p.add_argument("--samples", type=positive_int, default=n.samples,
                   help="pushes drawn a plan")  # fmt: skip
    p.add_argument("--resume", action="store_true",
                   help="continue the stopped run of OUT from OUT.last (same settings)")  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_threads_argument(p, None)
    return p


def _diffusion(args, command: str) -> int:
    from pathlib import Path

    from ..atomic_io import atomic_write_json
    from ..data.expert import ExpertDataset
    from ..policies.diffusion import DiffusionConfig, DiffusionTrainConfig, train_diffusion

    set_threads(args.threads)
    train = DiffusionTrainConfig(
        epochs=args.epochs, batch_size=args.batch_size, noise_draws=args.noise_draws,
        lr=args.lr, val_fraction=args.val_fraction, patience=args.patience,
        augment=not args.no_augment, seed=args.seed, max_steps=args.max_steps,
    )  # fmt: skip
    net = DiffusionConfig(width=args.width, hidden=args.hidden, encoder=args.encoder,
                          sample_steps=args.sample_steps, samples=args.samples)  # fmt: skip
    ds = ExpertDataset(args.data, args.first_pushes)

    def show(e: dict) -> None:
        print(f"epoch {e['epoch']}: train {e['train_loss']:.4f}  val {e['val_loss']:.4f}  "
              f"{e['seconds']:.0f} s", flush=True)  # fmt: skip

    _, record = train_diffusion(ds, train, net, args.out, not args.no_progress, log=show,
                                extra={"command": command}, resume=args.resume)  # fmt: skip
    atomic_write_json(Path(args.out).with_suffix(".json"), record)
    print(json.dumps({k: record[k] for k in ("best_epoch", "best_val_loss", "parameters",
                                             "sample_errors")}))  # fmt: skip
    print(f"wrote {args.out} and {Path(args.out).with_suffix('.json')}")
    return 0


CURVES_DOC = """The learning curves of training runs (run folders, or policy checkpoints) as a
report: best epoch and score, the change over the last epochs, whether early stopping ended
the run, and a figure.

    nfd-train curves runs/dvf_8_256 runs/dpi runs/transporter_1k.pt --report docs/results/curves
"""


def build_curves_parser():
    p = make_parser(CURVES_DOC)
    p.prog = f"{p.prog} curves"
    p.add_argument("runs", nargs="+", help="run folders (train.py --out) or policy checkpoints")
    p.add_argument("--report", required=True, help="report stem: STEM.md, STEM.json, STEM.png")
    return p


def _curves(args, command: str) -> int:
    from ..training.curves import write_curves_report

    print(f"wrote {write_curves_report(args.runs, args.report, command)}")
    return 0


def _main(args, command: str) -> int:
    from pathlib import Path

    from ..atomic_io import atomic_write_json
    from ..models import load_model
    from ..training.loop import train_dynamics

    set_threads(args.threads)
    config = TrainConfig(
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        lr_schedule=args.lr_schedule,
        unroll=args.unroll,
        stride=args.stride,
        init=args.init,
        seed=args.seed,
        val_fraction=args.val_fraction,
        augment=args.augment,
        max_transitions=args.max_transitions,
        dataset_rows=args.rows,
        max_steps=args.max_steps,
        patience=args.patience,
        whole_push=args.whole_push,
        extra_data=tuple(args.extra_data),
        extra={"data": args.data, "command": command},
    )
    if args.model == "nfd":
        model_config = ModelConfig(
            tuple(args.channels),
            args.head,
            args.stem,
            args.skip,
            args.max_shift,
            args.spill_steps,
            args.stay_gate,
            args.obstacle_input,
        )
        arch = asdict(model_config)
    elif args.model == "dpi":
        model_config = DPIConfig(hidden=args.hidden, steps=args.rounds, radius=args.radius)
        arch = asdict(model_config)
    else:
        model_config = arch = {"width": args.width, "latent": args.latent}
    _check_run(args, config, model_config)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with hold_lock(out / LOCK_NAME, f"run folder {out}"):  # one training a folder
        atomic_write_json(
            out / "config.json",
            {"command": command, "model_name": args.model, "train": asdict(config), "model": arch},
        )
        _, result = train_dynamics(
            args.data, config, model_config, args.out, args.resume, not args.no_progress, args.model
        )
    print(json.dumps({"best_val_mse": result["best_val_mse"], "steps": result["global_step"]}))
    if args.export:
        load_model(f"{args.out}/best.pt").save(args.export)
        print(f"exported {args.out}/best.pt -> {args.export}")
    return 0


def _check_run(args, config: TrainConfig, model_config) -> None:
    """What ``train_dynamics`` refuses (data, split, architecture, stride, ``--init``,
    ``--resume``), checked before the run folder is made, so a refusal writes nothing."""
    from pathlib import Path

    from ..data.dataset import TransitionDataset
    from ..models import build_model, load_model
    from ..training.data import check_same_data
    from ..training.loop import stride_record

    ds = TransitionDataset(args.data)
    ds.split_by_episode(config.val_fraction, config.seed, config.dataset_rows)
    for path in config.extra_data:
        check_same_data(ds, TransitionDataset(path))
    build_model(args.model, ds.grid, ds.pusher, model_config)
    if args.model in PARTICLE_MODELS and (config.unroll > 1 or config.augment):
        raise ValueError("a particle model trains on single steps: no --unroll, no --augment")
    if config.augment and not ds.grid.is_square:
        raise ValueError("--augment applies the 8 symmetries of a square: the grid is not one")
    if not config.whole_push:
        stride_record(ds.pusher, config.stride, args.data)
    if config.init is not None:
        check_checkpoint_file(config.init, "--init")
        load_model(config.init, ds.grid)
    last = Path(args.out) / "last.pt"
    if args.resume:
        if not last.is_file():
            raise ValueError(f"--resume: no last.pt in {args.out}")
        check_checkpoint_file(last, "--resume:")


_nfd_main = entry_point(build_parser, _main, "train.py")
_transporter_main = entry_point(build_transporter_parser, _transporter, "train.py transporter")
_diffusion_main = entry_point(build_diffusion_parser, _diffusion, "train.py diffusion")
_curves_main = entry_point(build_curves_parser, _curves, "train.py curves")


def main(argv: list[str] | None = None) -> int:
    """The NFD model; with ``transporter`` or ``diffusion`` first a learned push policy; with ``curves``
    first the learning-curve report."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["transporter"]:
        return _transporter_main(argv[1:])
    if argv[:1] == ["diffusion"]:
        return _diffusion_main(argv[1:])
    if argv[:1] == ["curves"]:
        return _curves_main(argv[1:])
    return _nfd_main(argv)


if __name__ == "__main__":
    sys.exit(main())
