"""The result store of resumable runs: one JSON record a line, appended and fsynced, so a
crash loses at most the line being written and a rerun skips what is there. A run folder has
one writer at a time (``owned_folder``: an advisory lock), so a store never holds two records
of one key; a store that does is refused (``check_unique_keys``). Finished runs are archived
as gzipped JSONL (``write_archive``) and read back the same way."""

from __future__ import annotations

import contextlib
import gzip
import json
import os
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

from ..atomic_io import atomic_write
from ..locking import LOCK_NAME, hold_lock


@contextlib.contextmanager
def owned_folder(folder: str | os.PathLike) -> Iterator[Path]:
    """``folder`` (made if missing) held by this process for the block, with any torn last
    line of its stores cut off; another run holding it raises ``locking.InUse`` (a
    ``ValueError``) naming that run's host and pid."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with hold_lock(folder / LOCK_NAME, f"run folder {folder}"):
        for store in folder.glob("*.jsonl"):
            cut_torn_tail(store)
        yield folder


def cut_torn_tail(path: str | os.PathLike) -> int:
    """Cut a torn last line (a record a kill left half written) off the JSONL file ``path``,
    so the next record starts a line of its own; returns the bytes cut. Only for a store this
    process holds (``owned_folder``)."""
    path = Path(path)
    if not path.exists():
        return 0
    with open(path, "rb") as f:
        size = f.seek(0, os.SEEK_END)
        end = size
        while end > 0:  # back to the last newline, a block at a time
            start = max(0, end - 65536)
            f.seek(start)
            cut = f.read(end - start).rfind(b"\n")
            if cut >= 0:
                end = start + cut + 1
                break
            end = start
    if end == size:
        return 0
    os.truncate(path, end)
    return size - end


def check_unique_keys(records: list[dict], source: str | os.PathLike) -> None:
    """``ValueError`` if two of ``records`` (one store's, read from ``source``) share a trial
    key: two runs wrote into one folder, and its trials would count twice."""
    lines = defaultdict(list)
    for k, r in enumerate(records, 1):
        lines[r.get("key")].append(k)
    repeated = {key: at for key, at in lines.items() if key is not None and len(at) > 1}
    if repeated:
        key, at = next(iter(repeated.items()))
        raise ValueError(
            f"{source} holds {len(at)} records of trial {key} (records {at}; {len(repeated)} "
            "trials repeated in all): two runs wrote into one folder; keep one record a trial"
        )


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
    ``ValueError`` if none is found, or if a store (a folder's or a ``.jsonl`` file) holds
    two records of one trial key. An archive (``.gz``) may: it merges sources, and two models
    or commits share keys."""
    path = Path(source)
    store = path / "trials.jsonl" if path.is_dir() else path
    found = read_records(store)
    if not found:
        raise ValueError(f"no trial records in {source}")
    if store.suffix != ".gz":
        check_unique_keys(found, store)
    return found


def unique_records(records: list[dict]) -> tuple[list[dict], int]:
    """``records`` with exact repeats dropped (the first kept, order kept) and how many were
    dropped: a folder and the archive made from it, or a folder resumed from that archive,
    hold the same trials, which count once. Equal keys with different contents (another
    model's folder, another commit's rerun) all stay."""
    seen, out = set(), []
    for r in records:
        ident = json.dumps(r, sort_keys=True)
        if ident not in seen:
            seen.add(ident)
            out.append(r)
    return out, len(records) - len(out)


def _defaults() -> dict:
    from dataclasses import asdict

    from ..planning import PlannerConfig

    return {"planner": asdict(PlannerConfig())}


DEFAULTS = _defaults()  # a record's weights are read by ``record_weights``


def record_filter(conditions: list[str]):
    """A predicate on records from ``FIELD=VALUE[|VALUE...]`` conditions (all must hold):
    ``FIELD`` a dotted path into the record (``setting``, ``planner.horizon``,
    ``weights.value_weight``), numbers compared as numbers; a planner or weight field the
    record predates reads as its default; ``ValueError`` for a malformed condition."""
    parsed = []
    for c in conditions:
        name, sep, values = c.partition("=")
        if not sep or not name.strip() or not values:
            raise ValueError(f"condition {c!r}: expected FIELD=VALUE[|VALUE...]")
        parsed.append((name.strip().split("."), values.split("|")))

    def same(have, want: str) -> bool:
        if isinstance(have, bool) or not isinstance(have, int | float):
            return str(have) == want
        try:
            return float(have) == float(want)
        except ValueError:
            return False

    def lookup(record: dict, path: list[str]):
        have = record
        for part in path:
            if not isinstance(have, dict) or part not in have:
                # a field newer than the record: a planner's ran at the default, a
                # weight is what ``record_weights`` reads
                if len(path) == 2 and path[0] == "weights":
                    from .rollout_config import record_weights

                    return getattr(record_weights(record), path[1], None)
                return DEFAULTS.get(path[0], {}).get(path[-1]) if len(path) == 2 else None
            have = have[part]
        return have

    def matches(record: dict) -> bool:
        return all(any(same(lookup(record, p), v) for v in values) for p, values in parsed)

    return matches
