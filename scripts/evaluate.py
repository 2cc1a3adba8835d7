"""Thin entry point: see ``nfd_taichi.cli.evaluate``."""

import sys

from nfd_taichi.cli.evaluate import main

if __name__ == "__main__":
    sys.exit(main())
