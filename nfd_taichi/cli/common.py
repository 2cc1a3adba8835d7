"""Shared pieces of the command lines: the parser style, the planner options, the error
convention (a ``ValueError`` is bad input: one line on stderr, exit status 2)."""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import fields, replace

from ..allocator import keep_freed_memory
from ..planning import ALL_PLANNERS, PLANNERS, PlannerConfig, Weights
from ..planning.config import INITS, SAMPLERS
from ..reports import command_line


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Shows every option's default and keeps the description's line breaks."""


def make_parser(description: str | None) -> argparse.ArgumentParser:
    """A parser named after the command that runs it (``plan.py``, ``nfd-plan``)."""
    return argparse.ArgumentParser(description=description, formatter_class=HelpFormatter)


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be non-negative, got {value}")
    return value


# pybullet multiplies the two bodies' coefficients at a contact
FRICTION_HELP = (
    "each body's lateral friction (table, objects, pusher); a contact's coefficient is the "
    "product of its two bodies', so the training 0.5 is 0.25 and 0.2 is 0.04"
)
PUSH_SPEED_HELP = (
    "the blade's speed along a push, m/s; 0.1 × friction / 0.5 keeps the slide of a cube "
    "once the blade stops (v²/2μg, μ = friction²) the training scene's 2 mm on a slippery table"
)
DROP_FRICTION_HELP = (
    "every body's lateral friction while the pile is dropped and settles, --friction from "
    "then on (None: --friction): the pile is formed alike on any table"
)


def non_negative_float(text: str) -> float:
    value = float(text)
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative number, got {text}")
    return value


def positive_float(text: str) -> float:
    value = float(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def unit_fraction(text: str) -> float:
    """An argparse type: a number in [0, 1]."""
    value = float(text)
    if not 0 <= value <= 1:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text}")
    return value


def optional_float(text: str) -> float | None:
    """A float, or ``none`` for None."""
    return None if text.strip().lower() == "none" else float(text)


def optional_int(text: str) -> int | None:
    """An argparse type: a positive integer, or ``none``."""
    if text.strip().lower() == "none":
        return None
    return positive_int(text)


WORKSPACE_HELP = (
    "workspace in metres at the model's resolution and centre: a square side (0.6) or x by y "
    "(0.5x1.0); None: the model's own grid"
)


def workspace_sides(text: str) -> tuple[float, float]:
    """``--workspace`` as ``(size_x, size_y)`` metres: ``SIDE`` or ``XxY``; ``ValueError`` (one
    line, status 2) otherwise. Parsed in the command's body rather than by argparse, whose
    errors print the usage too."""
    parts = text.lower().replace("×", "x").split("x")
    try:
        sides = tuple(float(p) for p in parts)
    except ValueError:
        sides = ()
    if len(sides) == 1:
        sides = sides * 2
    if len(sides) != 2 or not all(v > 0 and math.isfinite(v) for v in sides):
        raise ValueError(
            f"--workspace {text!r}: expected a side or XxY in positive metres, like 0.6 or 0.5x1.0"
        )
    return sides


def size_range(text: str) -> list[float]:
    """``--size-range LO-HI`` (metres, e.g. 0.006-0.015) as ``[lo, hi]`` with 0 < lo <= hi."""
    parts = text.split("-")
    try:
        lo, hi = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected LO-HI in metres, like 0.006-0.015, got {text!r}"
        ) from None
    if not (math.isfinite(hi) and 0 < lo <= hi):
        raise argparse.ArgumentTypeError(f"expected 0 < LO <= HI, got {text!r}")
    return [lo, hi]


def add_workspace_argument(parser) -> None:
    parser.add_argument("--workspace", metavar="SIDE|XxY", help=WORKSPACE_HELP)


def number_list(item: Callable[[str], float]) -> Callable[[str], tuple[float, ...]]:
    """An argparse type for ``a,b,c`` lists of numbers, each parsed by ``item``."""

    def parse(text: str) -> tuple[float, ...]:
        try:
            items = tuple(item(t) for t in text.split(",") if t)
        except (ValueError, argparse.ArgumentTypeError) as e:
            raise argparse.ArgumentTypeError(f"{text!r}: {e}") from None
        if not items:
            raise argparse.ArgumentTypeError(f"{text!r}: expected numbers like 5,10")
        return items

    return parse


def comma_list(choices: Sequence[str]) -> Callable[[str], tuple[str, ...]]:
    """An argparse type for ``a,b,c`` lists whose items must be in ``choices``."""

    def parse(text: str) -> tuple[str, ...]:
        items = tuple(t for t in text.split(",") if t)
        bad = [t for t in items if t not in choices]
        if bad or not items:
            raise argparse.ArgumentTypeError(f"{text!r}: choose from {','.join(choices)}")
        return items

    return parse


PLANNER_OPTIONS = (
    "samples",
    "refine",
    "iters",
    "short_points",
    "num_points",
    "edge_margin",
    "crop",
    "crop_margin",
    "horizon",
    "horizon_weight",
    "horizon_draws",
    "sampler",
    "init",
    "init_proposals",
    "policy_checkpoint",
    "min_gain",
    "ahead_iters",
    "adapt_steps",
    "adapt_lr",
)


def add_planner_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``PlannerConfig`` budget and push-shape options, defaults read from it."""
    d = PlannerConfig()
    g = parser.add_argument_group("planner budget and push shape")
    g.add_argument(
        "--samples",
        type=positive_int,
        default=d.samples,
        help="random pushes drawn",
    )
    g.add_argument(
        "--refine", type=positive_int, default=d.refine, help="best draws refined by Adam"
    )
    g.add_argument(
        "--iters", type=non_negative_int, default=d.iters, help="Adam steps (opt, curve)"
    )
    g.add_argument(
        "--short-points",
        type=non_negative_int,
        help=f"waypoints of the short-push group (0: off; None: {d.short_points} for a model "
        "of the data's waypoint spacing, fewer for a longer-stepping one, the same reach)",
    )
    g.add_argument(
        "--num-points",
        type=positive_int,
        help=f"waypoints a push, the length range scaling with it (None: {d.num_points} for a "
        "model of the data's waypoint spacing, fewer for a longer-stepping one, the same reach)",
    )
    g.add_argument(
        "--edge-margin",
        type=optional_float,
        default=d.edge_margin,
        help="waypoint clearance from the workspace sides, m (none: half the blade length)",
    )
    g.add_argument(
        "--crop",
        type=optional_int,
        default=argparse.SUPPRESS,
        help="roll each step out on a CROP×CROP pixel window around the blade (none: whole field;"
        f" unset: {d.crop} for a model with cropped rollouts, the whole field for one without)",
    )
    g.add_argument(
        "--crop-margin",
        type=non_negative_int,
        default=d.crop_margin,
        help="pixels of each window's inner sides not written back",
    )
    g.add_argument(
        "--sampler",
        choices=SAMPLERS,
        default=d.sampler,
        help="draws behind mass aimed at the goal, or uniform over the workspace (the paper's)",
    )
    g.add_argument(
        "--horizon",
        type=positive_int,
        default=d.horizon,
        help="pushes planned jointly, the first executed (1: the paper's one-push planner)",
    )
    g.add_argument(
        "--horizon-draws",
        type=optional_int,
        default=d.horizon_draws,
        help="draws a sequence for each later push (none: samples // the sequences refined)",
    )
    g.add_argument(
        "--horizon-weight",
        type=non_negative_float,
        default=d.horizon_weight,
        help="weight of the task cost after each push before a sequence's last",
    )
    g.add_argument(
        "--init",
        choices=INITS,
        default=d.init,
        help="transporter | diffusion: that learned policy's pushes (the Transporter's best, "
        "the diffusion policy's draws) replace as many random draws (gather, split; the "
        "policy of --policy-checkpoint)",
    )
    g.add_argument(
        "--init-proposals",
        type=positive_int,
        default=d.init_proposals,
        help="with --init: the policy's pushes among the draws",
    )
    g.add_argument(
        "--min-gain",
        type=optional_float,
        default=d.min_gain,
        help="stay (push nothing, the episode ends) when the best push is predicted to lower "
        "the plan cost by no more than this (none: always push)",
    )
    g.add_argument(
        "--ahead-iters",
        type=non_negative_int,
        default=d.ahead_iters,
        help="plan each push ahead on the field predicted after the push being executed, "
        "then refine its best draws for this many Adam steps on the observed field (the "
        "robot waits for the refinement only; unset: plan on the observed field)",
    )
    g.add_argument(
        "--adapt-steps",
        type=non_negative_int,
        default=d.adapt_steps,
        help="before each push, fit a copy of the model to the episode's executed pushes for "
        "this many Adam steps (unset: plan through the model as given)",
    )
    g.add_argument(
        "--adapt-lr",
        type=positive_float,
        default=d.adapt_lr,
        help="the learning rate of --adapt-steps",
    )
    g.add_argument(
        "--policy-checkpoint",
        default=d.policy_checkpoint,
        help="the learned policy's checkpoint (train.py transporter | diffusion), for "
        "--planner and --init transporter | diffusion (None: that policy's shipped "
        "nfd_taichi/checkpoints/transporter_1k.pt or diffusion_1k.pt)",
    )


def planner_options(args: argparse.Namespace) -> dict:
    """The ``add_planner_arguments`` options of parsed ``args`` as ``PlannerConfig`` fields
    (waypoint counts left unset are ``config_for_model``'s choice)."""
    unset = {"num_points", "short_points"}
    return {
        name: getattr(args, name)
        for name in PLANNER_OPTIONS
        if hasattr(args, name) and not (name in unset and getattr(args, name) is None)
    }


def parse_weights(items: list[str]) -> Weights:
    """``Weights`` with ``NAME=VALUE`` overrides of its number and on/off fields."""
    kinds = {f.name: f.type for f in fields(Weights)}
    out = Weights()
    for item in items:
        name, sep, value = item.partition("=")
        kind = kinds.get(name.strip())
        if not sep or kind not in ("float", "bool"):
            choices = sorted(k for k, t in kinds.items() if t in ("float", "bool"))
            raise ValueError(f"weight {item!r}: expected NAME=VALUE with NAME in {choices}")
        try:
            v = float(value) if kind == "float" else bool(int(value))
        except ValueError as e:
            raise ValueError(f"weight {item!r}: {value!r} is not a {kind}") from e
        if not math.isfinite(v):  # a cost weighted by nan or inf ranks every push alike
            raise ValueError(f"weight {item!r}: must be a finite number")
        out = replace(out, **{name.strip(): v})
    return out


def add_weight_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--weight", action="append", default=[], metavar="NAME=VALUE",
        help="override a planning cost weight (repeatable), e.g. alpha3=5 or value_weight=1",
    )  # fmt: skip


def add_threads_argument(parser: argparse.ArgumentParser, default: int | None) -> None:
    parser.add_argument(
        "--threads",
        type=positive_int,
        default=default,
        help="torch CPU threads (None: torch's default)",
    )


def set_threads(threads: int | None) -> None:
    if threads:
        import torch

        torch.set_num_threads(threads)


def add_device_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--device",
        default="cpu",
        help="torch device of the model and the planner's search (cpu, cuda, cuda:N); with "
        "cuda the Taichi kernels run on CUDA too unless NFD_TAICHI_ARCH says otherwise",
    )


def torch_device(name: str):
    """The torch device ``--device`` names; ``ValueError`` for an unknown or absent one."""
    import torch

    try:
        device = torch.device(name)
    except RuntimeError:
        raise ValueError(f"--device {name!r} is not a torch device (cpu, cuda, cuda:N)") from None
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"--device {name!r}: the planner runs on cpu or cuda")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"--device {name}: torch sees no CUDA device on this machine")
        os.environ.setdefault("NFD_TAICHI_ARCH", "cuda")  # before Taichi starts
    return device


# what torch.save's legacy (non-zip) format begins with: a pickled magic number
_LEGACY_TORCH_MAGIC = b"\x80\x02\x8a\x0al\xfc\x9cF\xf9 j\xa8P\x19"


def check_checkpoint_file(path: str | os.PathLike | None, option: str = "--checkpoint") -> None:
    """``ValueError`` in one line naming ``path`` (given as ``option``) unless it is a file
    ``torch.save`` could have written (a zip archive with a ``data.pkl``, or the legacy
    format); None (the shipped checkpoint) passes. Checked before the loader reads it, so a
    foreign file gets this line rather than the unpickler's advice."""
    import zipfile

    if path is None:
        return
    if not os.path.isfile(path):
        raise ValueError(f"{option} {path} does not exist")
    if zipfile.is_zipfile(path):
        try:
            with zipfile.ZipFile(path) as z:
                names = z.namelist()
        except (zipfile.BadZipFile, OSError):
            names = []
        if not any(n.endswith("/data.pkl") for n in names):
            raise ValueError(
                f"{option} {path} is not a checkpoint: a zip archive, not torch.save's"
            )
        return
    with open(path, "rb") as f:
        head = f.read(len(_LEGACY_TORCH_MAGIC))
    if head != _LEGACY_TORCH_MAGIC:
        raise ValueError(
            f"{option} {path} is not a checkpoint: damaged, or not a file torch.save writes"
        )


def planning_model(checkpoint: str | None, device: str = "cpu"):
    """``load_model(checkpoint)`` on ``device`` with its weights frozen: planners
    differentiate the poses only."""
    from ..models import load_model

    check_checkpoint_file(checkpoint)
    model = load_model(checkpoint).to(torch_device(device))
    for p in model.parameters():
        p.requires_grad_(False)
    return model


def add_backend_arguments(parser: argparse.ArgumentParser, tasks: str) -> None:
    """``--workers``, ``--ray`` and ``--address``: where the ``tasks`` run."""
    g = parser.add_argument_group("backend (where the tasks run; only this process writes)")
    g.add_argument("--workers", type=positive_int,
                   help=f"local processes running {tasks} (None: 1); with --ray, Ray tasks in "
                   "flight (None: one a CPU of the cluster)")  # fmt: skip
    g.add_argument("--ray", action="store_true",
                   help=f"one Ray task a piece of {tasks} (needs the distributed extra)")  # fmt: skip
    g.add_argument("--address", metavar="auto|HOST:PORT",
                   help="with --ray: join this cluster (None: start a local Ray)")  # fmt: skip


def backend_from_args(args: argparse.Namespace, threads: int | None = None):
    """The ``nfd_taichi.distributed`` backend ``add_backend_arguments`` options ask for;
    ``--address`` without ``--ray`` is a ``ValueError``."""
    from ..distributed import make_backend

    if args.address is not None and not args.ray:
        raise ValueError("--address needs --ray")
    return make_backend(args.ray, args.address, args.workers, threads)


def cpu_count() -> int:
    return os.cpu_count() or 1


def one_line(text: str) -> str:
    """``text`` on one line: its lines joined by spaces (a wrapped library message included)."""
    return " ".join(text.split())


def entry_point(
    build_parser: Callable[[], argparse.ArgumentParser],
    body: Callable[[argparse.Namespace, str], int],
    script: str,
) -> Callable[[list[str] | None], int]:
    """The ``main(argv)`` of a command: parse (argparse exits 2 on bad syntax), then run
    ``body(args, command)``; a ``ValueError`` (bad input) becomes one line on stderr and
    status 2. ``command`` is the line as ``python scripts/SCRIPT ...``, for reports. Every
    command keeps its freed memory for reuse (``allocator.keep_freed_memory``). A body
    checks its input before it writes anything, so a refusal leaves the disk as it was."""

    def main(argv: list[str] | None = None) -> int:
        keep_freed_memory()
        parser = build_parser()
        args = parser.parse_args(argv)
        prog = f"{parser.prog} {args.mode}" if getattr(args, "mode", None) else parser.prog
        try:
            return body(args, command_line(f"python scripts/{script}", argv))
        except ValueError as e:
            print(f"{prog}: error: {one_line(str(e))}", file=sys.stderr)
            return 2

    return main


__all__ = [
    "ALL_PLANNERS",
    "PLANNERS",
    "add_backend_arguments",
    "backend_from_args",
    "add_planner_arguments",
    "add_threads_argument",
    "add_workspace_argument",
    "comma_list",
    "make_parser",
    "planner_options",
    "positive_int",
    "entry_point",
    "set_threads",
    "workspace_sides",
]
