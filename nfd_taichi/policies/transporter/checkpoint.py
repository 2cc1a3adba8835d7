"""Policy checkpoint files: written atomically, read (the shipped one by default), tagged."""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

import numpy as np

from ...models.checkpoint import (
    DEFAULT_POLICY,
    check_format,
    load_weights,
    read_checkpoint,
    save_atomic,
)
from .network import TransporterConfig, TransporterNet

CHECKPOINT_FORMAT = "nfd_taichi.transporter"
CHECKPOINT_VERSION = 1


def shipped_policy_path() -> Path:
    """The policy that ships with the package (trained on 1k expert pushes): what a
    missing policy checkpoint means, as the shipped model is for a missing model checkpoint."""
    return DEFAULT_POLICY


def policy_path(path: str | os.PathLike | None) -> Path:
    """The policy checkpoint ``path`` names; None: the shipped one."""
    return shipped_policy_path() if path is None else Path(path)


def policy_costs(paths: Iterable[str | os.PathLike]) -> list[dict]:
    """What each policy checkpoint cost to make (``learned.policy_costs``)."""
    from ..learned import policy_costs as costs

    return costs(paths)


def save_policy(
    path: str | os.PathLike, net_config: TransporterConfig, state: dict, record: dict
) -> None:
    """Write a policy checkpoint atomically: format, version, config, weights and the
    training record (learning curve, data settings)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    ckpt = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "config": asdict(net_config),
        "state_dict": {k: v.detach().cpu() for k, v in state.items()},
        "training": json_ready(record),
    }
    save_atomic(ckpt, path)


def json_ready(obj: Any) -> Any:
    """``obj`` as JSON-ready types (``torch.load(weights_only=True)`` reads them)."""
    if isinstance(obj, dict):
        return {str(k): json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    if isinstance(obj, (np.integer, np.floating)):
        return obj.item()
    return obj


def load_policy(path: str | os.PathLike | None = None) -> tuple[TransporterNet, dict]:
    """``(net in eval mode, training record)`` of a policy checkpoint (None: the shipped
    one); ``ValueError`` where the file is missing, damaged or not a policy checkpoint."""
    path = policy_path(path)
    ckpt = read_checkpoint(path)
    try:
        check_format(ckpt, CHECKPOINT_FORMAT, CHECKPOINT_VERSION, "transporter policy")
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from e
    try:
        names = {f.name for f in fields(TransporterConfig)}
        net = TransporterNet(TransporterConfig(**{k: ckpt["config"][k] for k in names}))
        state = ckpt["state_dict"]
    except (KeyError, TypeError) as e:
        raise ValueError(f"{path}: policy checkpoint does not fit the network: {e}") from e
    load_weights(net, state, f"{path}: transporter policy")
    for p in net.parameters():
        p.requires_grad_(False)
    return net.eval(), dict(ckpt.get("training", {}))


def checkpoint_tag(path: str | os.PathLike | None) -> str:
    """The first 8 hex digits of the checkpoint file's SHA-256 (None: the shipped one's;
    ``ValueError`` if it is missing): run keys name the policy by its bytes, not its path."""
    from ..learned import file_tag

    return file_tag(policy_path(path))
