"""Benchmarks: every figure is a ratio against a reference measured in the same run.

    python scripts/benchmark.py                 # all sections
    python scripts/benchmark.py --only kernels  # one section (kernels | sim | correlation)

Each section lives in ``nfd_taichi.benchmarks.<name>`` and exposes ``run(quick) -> dict``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys

SECTIONS = ("kernels", "sim", "correlation")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--only", choices=SECTIONS, action="append", help="run only these sections")
    parser.add_argument("--quick", action="store_true", help="smaller sizes, for a smoke run")
    parser.add_argument("--json", help="also write all results to this JSON file")
    args = parser.parse_args(argv)
    results = {}
    for name in args.only or SECTIONS:
        module = importlib.import_module(f"nfd_taichi.benchmarks.{name}")
        print(f"== {name} ==", flush=True)
        results[name] = module.run(quick=args.quick)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
