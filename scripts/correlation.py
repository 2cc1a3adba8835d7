"""Thin entry point: see ``nfd_taichi.cli.correlation``."""

import sys

from nfd_taichi.cli.correlation import main

if __name__ == "__main__":
    sys.exit(main())
