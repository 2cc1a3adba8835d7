"""Generated reports: every table the project publishes is a markdown file plus its JSON,
written by the command that measured it and headed by where it came from.

``provenance()`` records the exact command, the git commit (``+dirty`` when the tree has
uncommitted changes), the date, the machine (CPU count, torch and Taichi threads, device)
and the seed split; ``write_report()`` writes ``STEM.md`` and ``STEM.json`` atomically.
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
import shlex
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .atomic_io import atomic_write_json, atomic_write_text

_ROOT = Path(__file__).resolve().parents[1]


CODE = ("nfd_taichi", "kernels", "scripts", "pyproject.toml")  # what "+dirty" looks at


def _git(root: Path, *args: str) -> str:
    return subprocess.run(
        ["git", "-C", str(root), *args], capture_output=True, text=True, check=True
    ).stdout.strip()


def git_commit(root: Path = _ROOT) -> str:
    """The checkout's commit, with ``+dirty`` for uncommitted changes to the code (the
    package, kernels, scripts, pyproject; reports and prose do not count); ``unknown``
    outside git."""
    try:
        head = _git(root, "rev-parse", "--short=12", "HEAD")
        dirty = _git(root, "status", "--porcelain", "--untracked-files=no", "--", *CODE)
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def command_line(prog: str | None = None, argv: Sequence[str] | None = None) -> str:
    """The command as typed: ``prog`` (default: the running script) and its arguments."""
    args = list(sys.argv[1:] if argv is None else argv)
    prog = prog or f"python {os.path.relpath(sys.argv[0]) if sys.argv[0] else 'python'}"
    return " ".join([prog, *(shlex.quote(a) for a in args)])


def machine() -> dict[str, Any]:
    """CPU count, torch threads, Taichi backend and threads, platform."""
    import torch

    return {
        "cpus": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "taichi_arch": os.environ.get("NFD_TAICHI_ARCH", "cpu"),
        "taichi_threads": int(os.environ.get("NFD_TAICHI_THREADS", os.cpu_count() or 1)),
        "device": "cuda" if torch.cuda.is_available() else "cpu",
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
    }


def provenance(command: str, seeds: dict | None = None) -> dict[str, Any]:
    """Where a result comes from: command, commit, UTC date, machine and seed split."""
    return {
        "command": command,
        "commit": git_commit(),
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": machine(),
        "seeds": seeds,
    }


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub markdown table; cells are written with ``str``."""
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def _header(title: str, prov: dict) -> str:
    m = prov["machine"]
    seeds = prov.get("seeds")
    lines = [
        f"# {title}",
        "",
        f"- command: `{prov['command']}`",
        f"- commit: `{prov['commit']}`, date: {prov['date']}",
        f"- machine: {m['cpus']} CPUs, {m['torch_threads']} torch threads, Taichi "
        f"{m['taichi_arch']} ({m['taichi_threads']} threads), device {m['device']}; "
        f"{m['platform']}, torch {m['torch']}",
    ]
    if seeds:
        lines.append(f"- seeds: {seeds.get('description', seeds)}")
    return "\n".join(lines) + "\n\n"


def write_report(
    stem: str | os.PathLike, title: str, body: str, data: dict, prov: dict
) -> tuple[Path, Path]:
    """Write ``STEM.md`` (header + ``body``) and ``STEM.json`` (``{"provenance", **data}``)."""
    stem = Path(stem)
    md, js = stem.with_suffix(".md"), stem.with_suffix(".json")
    atomic_write_json(js, {"title": title, "provenance": prov, **data})
    atomic_write_text(md, _header(title, prov) + body)
    return md, js
