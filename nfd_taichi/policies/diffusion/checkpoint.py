"""Diffusion policy checkpoint files: written atomically, read (the shipped one by default)."""

from __future__ import annotations

import os
from dataclasses import asdict, fields
from pathlib import Path

from ...models.checkpoint import (
    CHECKPOINT_DIR,
    check_format,
    load_weights,
    read_checkpoint,
    save_atomic,
)
from ..transporter.checkpoint import json_ready
from .network import DiffusionConfig, DiffusionNet

CHECKPOINT_FORMAT = "nfd_taichi.diffusion"
CHECKPOINT_VERSION = 1
SHIPPED_POLICY = CHECKPOINT_DIR / "diffusion_1k.pt"  # trained on 1k expert pushes


def policy_path(path: str | os.PathLike | None) -> Path:
    """The policy checkpoint ``path`` names; None: the shipped one."""
    return SHIPPED_POLICY if path is None else Path(path)


def save_policy(
    path: str | os.PathLike, net_config: DiffusionConfig, shape, state: dict, record: dict
) -> None:
    """Write a policy checkpoint atomically: format, version, config, grid shape, weights
    and the training record (learning curve, data settings)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    save_atomic(
        {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "config": asdict(net_config),
            "shape": list(shape),
            "state_dict": {k: v.detach().cpu() for k, v in state.items()},
            "training": json_ready(record),
        },
        path,
    )


def load_policy(path: str | os.PathLike | None = None) -> tuple[DiffusionNet, dict]:
    """``(net in eval mode, training record)`` of a diffusion policy checkpoint (None: the
    shipped one); ``ValueError`` where the file is missing, damaged or another kind."""
    path = policy_path(path)
    ckpt = read_checkpoint(path)
    try:
        check_format(ckpt, CHECKPOINT_FORMAT, CHECKPOINT_VERSION, "diffusion policy")
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from e
    try:
        names = {f.name for f in fields(DiffusionConfig)}
        given = dict(ckpt["config"])
        given.setdefault("encoder", "flatten")  # version-1 files before the encoder choice
        config = DiffusionConfig(**{k: given[k] for k in names if k in given})
        net = DiffusionNet(config, tuple(ckpt["shape"]))
        state = ckpt["state_dict"]
    except (KeyError, TypeError) as e:
        raise ValueError(f"{path}: policy checkpoint does not fit the network: {e}") from e
    load_weights(net, state, f"{path}: diffusion policy")
    for p in net.parameters():
        p.requires_grad_(False)
    return net.eval(), dict(ckpt.get("training", {}))
