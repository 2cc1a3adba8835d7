"""The README's results, generated from the reports' JSON (``nfd_taichi.evaluation.headline``).

    nfd-readme-results            # rewrite the block between the README's results markers
    nfd-readme-results --check    # exit 1 naming the first stale line; nothing is written

Only the lines between the markers change; the file is replaced atomically. Bad input (a
missing report, record or marker) exits 2 with one line on stderr.
"""

from __future__ import annotations

import sys
from pathlib import Path

from .common import entry_point, make_parser

START, END = "<!-- results start -->", "<!-- results end -->"


def build_parser():
    p = make_parser(__doc__)
    p.add_argument(
        "--readme", default="README.md", help="the README whose results block is rewritten"
    )
    p.add_argument("--results", default="docs/results", help="the folder of the reports")
    p.add_argument(
        "--check", action="store_true", help="exit 1 if the block is stale, writing nothing"
    )
    return p


def splice(text: str, block: str) -> str:
    """``text`` with the lines between its two marker lines replaced by ``block``."""
    lines = text.splitlines(keepends=True)
    starts = [i for i, line in enumerate(lines) if line.strip() == START]
    ends = [i for i, line in enumerate(lines) if line.strip() == END]
    if len(starts) != 1 or len(ends) != 1 or starts[0] > ends[0]:
        raise ValueError(f"the README needs one {START!r} line and, after it, one {END!r} line")
    return "".join(lines[: starts[0] + 1]) + block + "".join(lines[ends[0] :])


def first_difference(old: str, new: str) -> tuple[int, str, str] | None:
    """The first line (1-based) where ``old`` and ``new`` differ, with both versions."""
    a, b = old.splitlines(), new.splitlines()
    for i in range(max(len(a), len(b))):
        was = a[i] if i < len(a) else "(end of file)"
        wanted = b[i] if i < len(b) else "(end of file)"
        if was != wanted:
            return i + 1, was, wanted
    return None


def _main(args, command: str) -> int:
    from ..atomic_io import atomic_write_text
    from ..evaluation.headline import build

    readme = Path(args.readme)
    if not readme.is_file():
        raise ValueError(f"{readme} does not exist")
    text = readme.read_text()
    new = splice(text, build(args.results))
    if args.check:
        stale = first_difference(text, new)
        if stale is None:
            print(f"{readme}: the results block is up to date")
            return 0
        line, was, wanted = stale
        print(
            f"{readme}:{line}: the results block is stale (nfd-readme-results rewrites it)\n"
            f"  is:        {was}\n  should be: {wanted}",
            file=sys.stderr,
        )
        return 1
    if new != text:
        atomic_write_text(readme, new)
    print(f"wrote the results block of {readme}" if new != text else f"{readme} is up to date")
    return 0


main = entry_point(build_parser, _main, "readme_results.py")

if __name__ == "__main__":
    sys.exit(main())
