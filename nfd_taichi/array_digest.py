"""One SHA-256 over named arrays (name, dtype, shape, then bytes, in the order given): what
a resumed training checks its data by and what a rollout record names its weights by."""

from __future__ import annotations

import hashlib
from collections.abc import Iterable

import numpy as np
import torch


def array_digest(named: Iterable[tuple[str, np.ndarray | torch.Tensor]]) -> str:
    """The hex SHA-256 of ``named``'s arrays (tensors read as held, on the CPU)."""
    h = hashlib.sha256()
    for name, a in named:
        if isinstance(a, torch.Tensor):
            a = a.detach().cpu().numpy()
        a = np.ascontiguousarray(a)
        h.update(f"{name}{a.dtype}{a.shape}".encode())
        h.update(memoryview(a).cast("B"))
    return h.hexdigest()
