"""Checkpoint files: read with every failure turned into a ``ValueError``, written atomically.
The shipped model and the shipped learned policy live in ``nfd_taichi/checkpoints/``."""

from __future__ import annotations

import io
import os
import zipfile
from pathlib import Path
from typing import Any

import torch

from ..array_digest import array_digest
from ..atomic_io import atomic_write

CHECKPOINT_DIR = Path(__file__).parents[1] / "checkpoints"
DEFAULT_CHECKPOINT = CHECKPOINT_DIR / "nfd_transport.pt"
# the learned push policy read where none is named (``policies.transporter.load_policy``)
DEFAULT_POLICY = CHECKPOINT_DIR / "transporter_1k.pt"


def weights_tag(model) -> str | None:
    """The first 8 hex digits of ``array_digest`` over ``model``'s weights (every tensor of
    its ``state_dict``, in name order): a rollout record names the weights it planned with,
    so two trainings sharing a label never count as one row. None for a model without
    weights (OC)."""
    state = model.state_dict() if hasattr(model, "state_dict") else {}
    tensors = sorted((k, v) for k, v in state.items() if torch.is_tensor(v))
    return array_digest(tensors)[:8] if tensors else None


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """``torch.load`` (weights only) with every failure turned into a ``ValueError``."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"checkpoint {path} does not exist")
    try:
        data = path.read_bytes()
        if zipfile.is_zipfile(io.BytesIO(data)):
            # torch.load does not check the zip's CRCs: a flipped byte would load as a weight
            bad = zipfile.ZipFile(io.BytesIO(data)).testzip()
            if bad is not None:
                raise ValueError(f"checksum mismatch in {bad}")
        return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for damaged zips/pickles
        raise ValueError(f"checkpoint {path} is damaged or not a torch file: {e}") from e


def save_atomic(obj: Any, path: str | os.PathLike) -> None:
    """``torch.save`` to a temp file next to ``path``, then rename over it."""
    atomic_write(path, lambda tmp: torch.save(obj, tmp))


def model_stride(model) -> int:
    """How many recorded steps one prediction of ``model`` spans (``TrainConfig.stride``, as
    its ``training_info`` records; 1 where nothing is recorded)."""
    return int(getattr(model, "training_info", {}).get("stride", 1))


def span_label(model) -> str:
    """What one prediction of ``model`` spans, for its label: `` single`` for a whole push
    (``TrainConfig.whole_push``), `` strideK`` for K recorded steps, '' for one."""
    if getattr(model, "training_info", {}).get("whole_push"):
        return " single"
    stride = model_stride(model)
    return f" stride{stride}" if stride > 1 else ""


def model_checkpoint(model, fmt: str, version: int, config: dict, pusher: dict) -> dict[str, Any]:
    """The checkpoint of ``model``: its format and version, architecture ``config``, grid,
    ``pusher`` shape, training info and weights (what ``unpack_checkpoint`` reads)."""
    return {
        "format": fmt,
        "version": version,
        "config": config,
        "grid": model.grid.to_dict(),
        "pusher": pusher,
        "training": dict(model.training_info),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
    }


def check_format(ckpt, fmt: str, version: int, name: str) -> None:
    """``ValueError`` naming ``name`` unless ``ckpt`` is a dict of format ``fmt`` and
    ``version``."""
    if not isinstance(ckpt, dict) or ckpt.get("format") != fmt:
        raise ValueError(f"not a {name} checkpoint (missing or wrong 'format' entry)")
    if ckpt.get("version") != version:
        raise ValueError(
            f"{name} checkpoint version {ckpt.get('version')!r}, this code reads {version}"
        )


def unpack_checkpoint(ckpt, fmt: str, version: int, name: str) -> tuple:
    """``(grid, config, pusher, state, training)`` of a ``model_checkpoint`` of format
    ``fmt``; ``ValueError`` naming ``name`` for another format, version or a missing entry."""
    from ..grid import Grid

    check_format(ckpt, fmt, version, name)
    try:
        grid, config = Grid.from_dict(ckpt["grid"]), dict(ckpt["config"])
        return (
            grid,
            config,
            dict(ckpt["pusher"]),
            ckpt["state_dict"],
            dict(ckpt.get("training", {})),
        )
    except (KeyError, TypeError) as e:
        raise ValueError(f"{name} checkpoint is missing an entry: {e}") from e


def load_weights(model, state: dict, name: str):
    """``model`` with ``state`` loaded; ``ValueError`` where the weights do not fit it."""
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise ValueError(f"{name} checkpoint weights do not fit the model: {e}") from e
    return model
