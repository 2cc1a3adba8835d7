"""Thin entry point: see ``nfd_taichi.cli.generate``."""

import sys

from nfd_taichi.cli.generate import main

if __name__ == "__main__":
    sys.exit(main())
