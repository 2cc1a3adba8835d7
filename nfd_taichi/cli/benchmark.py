"""Benchmarks: every figure is a ratio against a reference measured in the same run.

    nfd-benchmark                                   # all sections
    nfd-benchmark --only kernels --out docs/results/benchmark_kernels
    nfd-benchmark --only planner --out docs/results/benchmark_planner
    nfd-benchmark --only planner --baseline-rev HEAD~3 --out OUT  # the closed loop against a revision
    nfd-benchmark --only models --out docs/results/compute
    nfd-benchmark --only soak --out docs/results/soak   # RSS over a long evaluation, datagen
    nfd-benchmark --only models --policy-checkpoint nfd_taichi/checkpoints/transporter_1k.pt --out OUT
    nfd-benchmark --only models --baseline runs/dpi/best.pt --baseline runs/dvf/best.pt --out OUT
    nfd-benchmark --only policies --out docs/results/compute_policies   # the shipped policies

Each section lives in ``nfd_taichi.benchmarks.<name>`` and exposes ``run(quick) -> dict``;
with --out the results are written as a report (STEM.md and STEM.json).
"""

from __future__ import annotations

import importlib
import json
import sys

from .common import check_checkpoint_file, entry_point, make_parser

SECTIONS = ("kernels", "sim", "correlation", "planner", "models", "policies", "soak")


def build_parser():
    p = make_parser(__doc__)
    p.add_argument("--only", choices=SECTIONS, action="append", help="run only these sections")
    p.add_argument("--quick", action="store_true", help="smaller sizes, for a smoke run")
    p.add_argument("--out", help="report stem: writes STEM.md and STEM.json")
    p.add_argument(
        "--policy-checkpoint",
        help="models: also NFD-Opt and NFD-Curve seeded by this learned policy (train.py transporter)",
    )
    p.add_argument(
        "--baseline", action="append", default=[], metavar="CHECKPOINT",
        help="models: time this trained DVF, DVF-improved or DPI in place of the built one of its kind",
    )  # fmt: skip
    p.add_argument(
        "--baseline-rev", metavar="REV",
        help="planner: replay the closed loop's pushes through git revision REV of this checkout too",
    )  # fmt: skip
    p.add_argument(
        "--rounds", type=int, default=1,
        help="planner: alternating replays of the closed loop by this code (and --baseline-rev)",
    )  # fmt: skip
    p.add_argument(
        "--policy", action="append", default=[], metavar="CHECKPOINT",
        help="policies: time this learned policy (default: the shipped ones)",
    )  # fmt: skip
    return p


def _flatten(d: dict, prefix: str = "") -> list[tuple[str, object]]:
    rows = []
    for k, v in d.items():
        if isinstance(v, dict):
            rows += _flatten(v, f"{prefix}{k}.")
        else:
            rows.append((f"{prefix}{k}", f"{v:.4g}" if isinstance(v, float) else v))
    return rows


def _main(args, command: str) -> int:
    from ..reports import markdown_table, provenance, write_report

    sections = args.only or SECTIONS
    if args.policy_checkpoint is not None:
        if "models" not in sections:
            raise ValueError("--policy-checkpoint seeds the models section: add --only models")
        from ..benchmarks.models import policy_and_data

        check_checkpoint_file(args.policy_checkpoint, "--policy-checkpoint")
        policy_and_data(args.policy_checkpoint)  # it, or the data its step reads, fails first
    if args.baseline:
        from ..benchmarks.models import baseline_name
        from ..models import load_model

        if "models" not in sections:
            raise ValueError("--baseline is timed in the models section: add --only models")
        for path in args.baseline:  # a missing, damaged or non-baseline checkpoint fails first
            check_checkpoint_file(path, "--baseline")
            baseline_name(load_model(path))
    if args.policy:
        from ..policies.learned import policy_kind

        if "policies" not in sections:
            raise ValueError("--policy is timed in the policies section: add --only policies")
        for path in args.policy:  # a missing or foreign checkpoint fails first
            check_checkpoint_file(path, "--policy")
            policy_kind(path)
    if args.baseline_rev is not None or args.rounds != 1:
        from ..benchmarks.loop import check_revision

        if "planner" not in sections:
            raise ValueError("--baseline-rev and --rounds time the closed loop: add --only planner")
        if args.rounds < 1:
            raise ValueError(f"--rounds must be a positive integer, got {args.rounds}")
        if args.baseline_rev is not None:
            check_revision(args.baseline_rev)
    results, bodies = {}, {}
    for name in sections:
        module = importlib.import_module(f"nfd_taichi.benchmarks.{name}")
        print(f"== {name} ==", flush=True)
        extra = {}
        if name == "models":
            extra = {"policy_checkpoint": args.policy_checkpoint, "baselines": args.baseline}
        if name == "policies":
            extra = {"policies": args.policy or None}
        if name == "planner":
            extra = {"baseline_rev": args.baseline_rev, "rounds": args.rounds}
        results[name] = module.run(quick=args.quick, **extra)
        # a section may render its own table; else one row a measure
        render = getattr(module, "report_body", None)
        bodies[name] = (
            render(results[name])
            if render is not None
            else markdown_table(["measure", "value"], _flatten(results[name]))
        )
    if args.out:
        body = "".join(f"## {name}\n\n{text}\n" for name, text in bodies.items())
        write_report(
            args.out,
            "Benchmarks",
            body,
            {"args": vars(args), "results": results},
            provenance(command),
        )
        print(f"wrote {args.out}.md and {args.out}.json")
    else:
        print(json.dumps(results, indent=1))
    return 0


main = entry_point(build_parser, _main, "benchmark.py")

if __name__ == "__main__":
    sys.exit(main())
