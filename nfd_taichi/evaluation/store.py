"""The result store of resumable runs: one JSON record a line, appended and fsynced, so a
crash loses at most the line being written and a rerun skips what is there. Finished runs
are archived as gzipped JSONL (``write_archive``) and read back the same way."""

from __future__ import annotations

import gzip
import json
import os
from pathlib import Path

from ..atomic_io import atomic_write


def read_records(path: str | os.PathLike) -> list[dict]:
    """Records of a JSONL file, gzipped if its name ends in ``.gz`` (none if it does not
    exist); a torn last line is ignored."""
    path = Path(path)
    if not path.exists():
        return []
    data = path.read_bytes()
    text = (gzip.decompress(data) if path.suffix == ".gz" else data).decode()
    out = []
    for line in text.splitlines():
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


def write_archive(path: str | os.PathLike, records: list[dict]) -> None:
    """All ``records`` as gzipped JSONL at ``path``, atomically; the same records give the
    same bytes (no timestamp in the gzip header)."""
    text = "".join(json.dumps(r) + "\n" for r in records).encode()
    atomic_write(path, lambda tmp: Path(tmp).write_bytes(gzip.compress(text, mtime=0)))


def records_of(source: str | os.PathLike) -> list[dict]:
    """The records of a rollout folder (its ``trials.jsonl``) or of a ``.jsonl[.gz]`` file;
    none found raises ``ValueError``."""
    path = Path(source)
    found = read_records(path / "trials.jsonl" if path.is_dir() else path)
    if not found:
        raise ValueError(f"no trial records in {source}")
    return found
