"""One writer at a time: an advisory lock (``fcntl.flock``) on a lock file beside what a run
appends to (a rollout folder's store, a dataset being generated, a training run's folder).

    with hold_lock(out / ".lock", f"run folder {out}"):
        ...  # read what is there, run what is missing, append it

A second process asking for a held lock gets ``InUse`` (a ``ValueError``: the commands exit 2)
naming the holder's host, pid, start time and command line. The lock file is removed on
release; the kernel drops the lock of a killed holder, so no stale lock outlives a crash."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path

# the lock file of a run folder, present while a run holds it
LOCK_NAME = ".lock"


class InUse(ValueError):
    """What a run would write is held by another process."""


def holder_info() -> dict:
    """This process as a lock's holder: host, pid, start time and command line."""
    return {
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "since": time.strftime("%Y-%m-%d %H:%M:%S"),
        "command": " ".join(sys.argv),
    }


def _describe(text: str) -> str:
    try:
        h = json.loads(text)
        return f"pid {h['pid']} on host {h['host']} since {h['since']} ({h['command']})"
    except (ValueError, KeyError, TypeError):
        return "another process"


@contextlib.contextmanager
def hold_lock(path: str | os.PathLike, what: str) -> Iterator[None]:
    """Hold the advisory lock ``path`` for the block (``what`` names the guarded thing in the
    error); ``InUse`` if another process holds it. ``path``'s folder must exist."""
    path = Path(path)
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            text = os.pread(fd, 4096, 0).decode(errors="replace")
            os.close(fd)
            raise InUse(
                f"{what} is in use by {_describe(text)}: one run writes it at a time; wait for "
                "that run to end or write elsewhere"
            ) from None
        try:  # a releasing holder may have unlinked the file between open and flock
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(holder_info()).encode(), 0)
        yield
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)  # before the unlock, so a waiting opener finds a fresh file
        os.close(fd)
