"""Field dynamics models behind one interface: ``step(s, x_t, x_t1)``, ``rollout(s0, poses)``,
``render(poses)``, ``grid`` and the pusher shape (``pusher_length``, ``pusher_thickness``).

``nfd`` (the NFD U-Net; its settings in ``nfd_config``, output heads in ``nfd_heads``,
cropped rollouts in ``nfd_windows``), ``dvf`` (the DVF baselines), ``mlp`` (fully connected,
for the locality analysis); ``dpi``, a particle model on the object centres
(``step_particles``, ``rollout_particles``), the DPI-Net baseline; ``oc.OCModel``, the
object-centric analytic baseline on the observed object centres (no weights; planned by
``policies.OCPlanner``), drawn as fields by ``object_render``.
``build_model`` makes a fresh one by name for a grid and pusher;
``load_model`` reads any checkpoint (the shipped one by default).
"""

from __future__ import annotations

import os

from ..grid import Grid
from .checkpoint import DEFAULT_CHECKPOINT, read_checkpoint
from .dpi import CHECKPOINT_FORMAT as DPI_FORMAT
from .dpi import DPIConfig, DPIModel
from .dvf import CHECKPOINT_FORMAT as DVF_FORMAT
from .dvf import DVFModel
from .mlp import MLPDynamics
from .nfd import CHECKPOINT_FORMAT, ModelConfig, NFDModel

MODELS = ("nfd", "dvf", "dvf_improved")  # field models
PARTICLE_MODELS = ("dpi",)  # object centres in and out
_LOADERS = {
    CHECKPOINT_FORMAT: NFDModel.from_checkpoint,
    DVF_FORMAT: DVFModel.from_checkpoint,
    DPI_FORMAT: DPIModel.from_checkpoint,
}


def build_model(
    name: str,
    grid: Grid,
    pusher: dict,
    config: ModelConfig | dict | DPIConfig | None = None,
):
    """A fresh model ``name`` (one of ``MODELS``) on ``grid`` rendering the pusher
    ``{"length", "thickness"}`` (``TransitionDataset.pusher``); ``config``: the
    ``ModelConfig`` of NFD, ``{"width", "latent"}`` of the DVF models, the ``DPIConfig``
    of the particle model ``dpi`` (None: defaults)."""
    kw = {"pusher_length": pusher["length"], "pusher_thickness": pusher["thickness"]}
    if name == "nfd":
        return NFDModel(grid, config or ModelConfig(), **kw)
    if name in ("dvf", "dvf_improved"):
        if isinstance(config, ModelConfig):
            raise ValueError(f"{name} takes {{'width', 'latent'}}, not an NFD ModelConfig")
        action = "vector" if name == "dvf" else "field"
        return DVFModel(grid, action, **(config or {}), **kw)
    if name == "dpi":
        return DPIModel(grid, config, **kw)
    raise ValueError(f"unknown model {name!r}; expected one of {MODELS + PARTICLE_MODELS}")


def load_model(checkpoint: str | os.PathLike | None = None, grid: Grid | None = None):
    """The model in ``checkpoint`` (None: the shipped one), in eval mode; a missing, damaged
    or unknown checkpoint, or one made for another ``grid``, raises ``ValueError``."""
    if checkpoint is None:
        return NFDModel.pretrained(grid)
    ckpt = read_checkpoint(checkpoint)
    fmt = ckpt.get("format") if isinstance(ckpt, dict) else None
    if fmt not in _LOADERS:
        raise ValueError(
            f"checkpoint {checkpoint}: unknown format {fmt!r}; expected one of {sorted(_LOADERS)}"
        )
    return _LOADERS[fmt](ckpt, grid).eval()


__all__ = [
    "DEFAULT_CHECKPOINT",
    "MODELS",
    "PARTICLE_MODELS",
    "DPIConfig",
    "DPIModel",
    "DVFModel",
    "MLPDynamics",
    "ModelConfig",
    "NFDModel",
    "build_model",
    "load_model",
]
