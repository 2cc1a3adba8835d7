"""Thin entry point: see ``nfd_taichi.cli.train``."""

import sys

from nfd_taichi.cli.train import main

if __name__ == "__main__":
    sys.exit(main())
