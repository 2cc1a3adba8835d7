"""Thin entry point: see ``nfd_taichi.cli.readme_results``."""

import sys

from nfd_taichi.cli.readme_results import main

if __name__ == "__main__":
    sys.exit(main())
