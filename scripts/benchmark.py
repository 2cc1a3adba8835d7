"""Thin entry point: see ``nfd_taichi.cli.benchmark``."""

import sys

from nfd_taichi.cli.benchmark import main

if __name__ == "__main__":
    sys.exit(main())
