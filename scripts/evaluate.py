"""Evaluations that fill the README tables.

    python scripts/evaluate.py --prediction [options]   # single/sequential MSE, NFD vs DVF
    python scripts/evaluate.py --rollout [options]      # closed-loop pushing in pybullet

Logic lives in ``nfd_taichi.evaluation.prediction`` and ``nfd_taichi.evaluation.rollout``;
each exposes ``add_arguments(parser)`` and ``main(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import sys


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    modes = [m for m in ("--prediction", "--rollout") if m in argv]
    if len(modes) != 1:
        print("evaluate.py: give exactly one of --prediction or --rollout", file=sys.stderr)
        return 2
    mode = modes[0].lstrip("-")
    module = importlib.import_module(f"nfd_taichi.evaluation.{mode}")
    parser = argparse.ArgumentParser(prog=f"evaluate.py --{mode}", description=module.__doc__)
    parser.add_argument(f"--{mode}", action="store_true")
    module.add_arguments(parser)
    return module.main(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
