"""Thin entry point: see ``nfd_taichi.cli.plan``."""

import sys

from nfd_taichi.cli.plan import main

if __name__ == "__main__":
    sys.exit(main())
