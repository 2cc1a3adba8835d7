"""Thin entry point: see ``nfd_taichi.cli.calibrate``."""

import sys

from nfd_taichi.cli.calibrate import main

if __name__ == "__main__":
    sys.exit(main())
