"""The learned policies' files, one mechanism for each (``planning.LEARNED_POLICIES``): which
checkpoint a config means (its own, or the policy's shipped one), loading it, the tag that
names it in run keys, and what it cost to train.

A checkpoint says which policy it is (its ``format``), so tables and learning curves read
any of them without being told.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable
from pathlib import Path

from ..models.checkpoint import read_checkpoint
from ..planning.config import LEARNED_POLICIES


def _module(name: str):
    if name == "transporter":
        from . import transporter

        return transporter
    if name == "diffusion":
        from . import diffusion

        return diffusion
    raise ValueError(f"unknown learned policy {name!r}: expected one of {LEARNED_POLICIES}")


def policy_file(name: str, path: str | os.PathLike | None) -> Path:
    """The checkpoint of learned policy ``name`` that ``path`` names; None: the shipped one."""
    return _module(name).policy_path(path)


def load_learned(name: str, path: str | os.PathLike | None = None) -> tuple:
    """``(net in eval mode, training record)`` of policy ``name``'s checkpoint ``path``
    (None: the shipped one); ``ValueError`` where it is missing, damaged or another policy's."""
    return _module(name).load_policy(path)


_TAGS: dict[tuple, str] = {}


def file_tag(path: str | os.PathLike) -> str:
    """The first 8 hex digits of a checkpoint file's SHA-256 (``ValueError`` if missing):
    run keys name a policy by its bytes, not its path."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"policy checkpoint {p} does not exist")
    st = p.stat()
    key = (str(p.resolve()), st.st_mtime_ns, st.st_size)
    if key not in _TAGS:
        _TAGS[key] = hashlib.sha256(p.read_bytes()).hexdigest()[:8]
    return _TAGS[key]


def policy_tag(name: str, path: str | os.PathLike | None) -> str:
    """``file_tag`` of the checkpoint of policy ``name`` that ``path`` names."""
    return file_tag(policy_file(name, path))


def policy_kind(path: str | os.PathLike) -> str:
    """Which learned policy a checkpoint file holds (by its format); ``ValueError`` for a
    file that is none of them."""
    fmt = read_checkpoint(path).get("format") if Path(path).is_file() else None
    for name in LEARNED_POLICIES:
        if fmt == _module(name).CHECKPOINT_FORMAT:
            return name
    raise ValueError(f"{path} is not a learned policy checkpoint (format {fmt!r})")


def policy_costs(paths: Iterable[str | os.PathLike]) -> list[dict]:
    """What each policy checkpoint cost to make: its policy, tag, the expert pushes it
    trained and validated on, parameters, epochs, best epoch (counted from 1) and loss,
    seconds."""
    out = []
    for path in paths:
        kind = policy_kind(path)
        _, rec = load_learned(kind, path)
        history = rec.get("history", [])
        best = rec.get("best_epoch")
        out.append({
            "path": str(path), "policy": kind, "tag": file_tag(path),
            "train_pushes": rec["train_pushes"], "val_pushes": rec["val_pushes"],
            "parameters": rec["parameters"], "epochs": len(history),
            "best_epoch": None if best is None else best + 1,
            "best_val_loss": rec.get("best_val_loss"),
            "seconds": history[-1]["seconds"] if history else 0.0,
        })  # fmt: skip
    return out
