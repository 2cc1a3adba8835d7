"""The result store of resumable runs: one JSON record a line, appended and fsynced, so a
crash loses at most the line being written and a rerun skips what is there."""

from __future__ import annotations

import json
import os
from pathlib import Path


def read_records(path: str | os.PathLike) -> list[dict]:
    """Records of a JSONL file (none if it does not exist); a torn last line is ignored."""
    path = Path(path)
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def append_record(path: str | os.PathLike, record: dict) -> None:
    """Append one record as a JSON line, after ending a torn last line if a crash left one."""
    path = Path(path)
    torn = False
    if path.exists() and path.stat().st_size > 0:
        with open(path, "rb") as f:
            f.seek(-1, os.SEEK_END)
            torn = f.read(1) != b"\n"
    with open(path, "a") as f:
        f.write(("\n" if torn else "") + json.dumps(record) + "\n")
        f.flush()
        os.fsync(f.fileno())
