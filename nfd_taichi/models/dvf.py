"""DVF baselines (Suh & Tedrake 2020, as used in the NFD paper §4 and Table 5).

A latent image-to-image network: a strided conv encoder squeezes the field to a small
bottleneck, fully connected layers mix it with the action, a transposed-conv decoder draws
``s_{t+1}``; no skip connections, no translation equivariance.

- ``action="vector"`` (DVF): the action is the straight push vector (start, end) of the step,
  ``(x_t, y_t, x_{t+1}, y_{t+1})`` normalised to [-1, 1] over the workspace, fed at the
  bottleneck.
- ``action="field"`` (DVF-improved): the same network with the rendered pusher fields
  ``[r(x_t), r(x_{t+1})]`` as two more input channels instead of the vector.

Both share ``step``/``rollout`` with ``NFDModel`` so training and evaluation treat them alike.
Ours is far smaller than the paper's 6.95e7-parameter DVF (see ``num_parameters``): it has to
train on two CPU cores.
"""

from __future__ import annotations

import os
from typing import Any

import torch
from torch import nn

from ..fields.rasterize import default_softness, render_pusher
from ..grid import Grid
from .checkpoint import (
    load_weights,
    model_checkpoint,
    read_checkpoint,
    save_atomic,
    span_label,
    unpack_checkpoint,
)

CHECKPOINT_FORMAT = "nfd_taichi.DVFModel"
CHECKPOINT_VERSION = 1

ACTIONS = ("vector", "field")


class DVFModel(nn.Module):
    """Latent encoder–decoder dynamics; both grid sides (pixels) must be multiples of 8."""

    def __init__(
        self,
        grid: Grid | None = None,
        action: str = "vector",
        width: int = 16,
        latent: int = 256,
        pusher_length: float = 0.05,
        pusher_thickness: float = 0.01,
        softness: float | None = None,
    ) -> None:
        super().__init__()
        self.grid = Grid() if grid is None else grid
        if action not in ACTIONS:
            raise ValueError(f"action must be one of {ACTIONS}, got {action!r}")
        h, w = self.grid.shape
        if h % 8 or w % 8:
            raise ValueError(f"DVFModel needs each grid side a multiple of 8 pixels, got {h}×{w}")
        self.action = action
        self.width, self.latent = int(width), int(latent)
        self.training_info: dict[str, Any] = {}
        self.pusher_length = float(pusher_length)
        self.pusher_thickness = float(pusher_thickness)
        self.softness = default_softness(self.grid) if softness is None else float(softness)
        w, bh, bw = width, h // 8, w // 8
        self._bottleneck = (4 * w, bh, bw)
        c_in = 1 if action == "vector" else 3
        self.encoder = nn.Sequential(
            nn.Conv2d(c_in, w, 4, 2, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(w, 2 * w, 4, 2, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(2 * w, 4 * w, 4, 2, 1),
            nn.ReLU(inplace=True),
        )
        flat = 4 * w * bh * bw
        self.dynamics = nn.Sequential(
            nn.Linear(flat + (4 if action == "vector" else 0), latent),
            nn.ReLU(inplace=True),
            nn.Linear(latent, flat),
            nn.ReLU(inplace=True),
        )
        self.decoder = nn.Sequential(
            nn.ConvTranspose2d(4 * w, 2 * w, 4, 2, 1),
            nn.ReLU(inplace=True),
            nn.ConvTranspose2d(2 * w, w, 4, 2, 1),
            nn.ReLU(inplace=True),
            nn.ConvTranspose2d(w, w, 4, 2, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(w, 1, 3, padding=1),
        )
        with torch.no_grad():  # start from an empty table (σ(-4) ≈ 0.02): most pixels are 0
            self.decoder[-1].bias.fill_(-4.0)
        # oneDNN's convolutions run channels-last weights (and so activations) faster on CPU
        self.to(memory_format=torch.channels_last)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    @property
    def label(self) -> str:
        """``DVF 16/256`` (conv width / latent), ``DVF-improved`` for the rendered action, and
        the recorded steps one prediction spans where more than one (``stride2``)."""
        name = "DVF" if self.action == "vector" else "DVF-improved"
        return f"{name} {self.width}/{self.latent}" + span_label(self)

    def render(self, poses: torch.Tensor) -> torch.Tensor:
        """The pusher rendered at ``poses [..., 3]`` on this model's grid, ``[..., H, W]``
        (what the planners' samplers and costs see of the blade)."""
        return render_pusher(
            poses, self.grid, self.pusher_length, self.pusher_thickness, self.softness
        )

    def on_grid(self, grid: Grid) -> DVFModel:
        """This model where ``grid`` is its own; the fully connected bottleneck is sized for
        one field, so any other grid raises ``ValueError``."""
        if grid != self.grid:
            raise ValueError(
                f"a DVF model runs on its training grid {self.grid} only (its fully connected "
                f"bottleneck is sized for it), not on {grid}"
            )
        return self

    def flops_per_prediction(self, grid: Grid | None = None) -> int:
        """FLOPs (``torch.utils.flop_counter``: 2 per multiply-add) of one step, batch 1."""
        from torch.utils.flop_counter import FlopCounterMode

        self.on_grid(self.grid if grid is None else grid)
        s = torch.zeros(1, *self.grid.shape)
        pose = torch.tensor([[*self.grid.center, 0.0]])
        with torch.no_grad(), FlopCounterMode(display=False) as counter:
            self.step(s, pose, pose)
        return int(counter.get_total_flops())

    # -- checkpoints ---------------------------------------------------------------------
    def checkpoint_dict(self) -> dict[str, Any]:
        """Everything ``load`` needs: weights, architecture, grid, pusher and training info."""
        config = {"action": self.action, "width": self.width, "latent": self.latent}
        pusher = {"length": self.pusher_length, "thickness": self.pusher_thickness,
                  "softness": self.softness}  # fmt: skip
        return model_checkpoint(self, CHECKPOINT_FORMAT, CHECKPOINT_VERSION, config, pusher)

    def save(self, path: str | os.PathLike, extra: dict[str, Any] | None = None) -> None:
        """Write the checkpoint atomically."""
        save_atomic({**self.checkpoint_dict(), **(extra or {})}, path)

    @classmethod
    def from_checkpoint(cls, ckpt: dict[str, Any], grid: Grid | None = None) -> DVFModel:
        """Build a model from ``checkpoint_dict()`` output; ``grid`` must match if given."""
        ck_grid, config, pusher, state, training = unpack_checkpoint(
            ckpt, CHECKPOINT_FORMAT, CHECKPOINT_VERSION, "DVFModel"
        )
        if grid is not None and grid != ck_grid:
            raise ValueError(f"checkpoint was trained for {ck_grid}, not for the requested {grid}")
        model = cls(ck_grid, config["action"], config["width"], config["latent"],
                    pusher["length"], pusher["thickness"], pusher["softness"])  # fmt: skip
        model.training_info = training
        return load_weights(model, state, "DVFModel")

    @classmethod
    def load(cls, path: str | os.PathLike, grid: Grid | None = None) -> DVFModel:
        """Load a checkpoint; a damaged file or one made for another ``grid`` → ``ValueError``."""
        return cls.from_checkpoint(read_checkpoint(path), grid).eval()

    def push_vector(self, poses_t: torch.Tensor, poses_t1: torch.Tensor) -> torch.Tensor:
        """``[B, 4]``: start and end (x, y) of the step, scaled to [-1, 1] over the grid."""
        c = poses_t.new_tensor(self.grid.center)
        half = poses_t.new_tensor(self.grid.sides) / 2
        return torch.cat([(poses_t[:, :2] - c) / half, (poses_t1[:, :2] - c) / half], -1)

    def predict(
        self,
        s: torch.Tensor,
        poses_t: torch.Tensor,
        poses_t1: torch.Tensor,
        pusher: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``s_{t+1}`` ``[B, H, W]`` in [0, 1] (sigmoid output); ``pusher``: the two rendered
        frames ``[B, 2, H, W]`` of the field action if the caller has them."""
        if self.action == "vector":
            x = s[:, None]
        else:
            r = pusher
            if r is None:
                r = self.render(torch.stack([poses_t, poses_t1], 1).to(s.dtype))
            x = torch.cat([s[:, None], r], 1)
        z = self.encoder(x).flatten(1)
        if self.action == "vector":
            z = torch.cat([z, self.push_vector(poses_t, poses_t1).to(z.dtype)], -1)
        z = self.dynamics(z).view(-1, *self._bottleneck)
        return torch.sigmoid(self.decoder(z)[:, 0])

    def step(self, s: torch.Tensor, poses_t: torch.Tensor, poses_t1: torch.Tensor) -> torch.Tensor:
        """One prediction, same contract as ``NFDModel.step``."""
        self._check(s, poses_t, poses_t1)
        return self.predict(s, poses_t, poses_t1)

    def _check(self, s: torch.Tensor, poses_t: torch.Tensor, poses_t1: torch.Tensor) -> None:
        if s.dim() != 3:
            raise ValueError(f"s must be [B, H, W], got shape {tuple(s.shape)}")
        self.grid.check_field(s, "s")
        if poses_t.shape != (s.shape[0], 3) or poses_t1.shape != (s.shape[0], 3):
            raise ValueError(
                f"poses_t and poses_t1 must be [B, 3] with B = {s.shape[0]}, got "
                f"{tuple(poses_t.shape)}, {tuple(poses_t1.shape)}"
            )

    def rollout(
        self, s0: torch.Tensor, poses: torch.Tensor, pusher: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Predictions fed back along ``poses [B, T+1, 3]``: ``[B, T, H, W]``. ``pusher``:
        ``render(poses)`` if the caller has it already (the planners score it too)."""
        if poses.dim() != 3 or poses.shape[0] != s0.shape[0] or poses.shape[1] < 2:
            raise ValueError(
                f"poses must be [B, T+1, 3] with B = {s0.shape[0]} and T >= 1, got {tuple(poses.shape)}"
            )
        s, out = s0, []
        for t in range(poses.shape[1] - 1):
            self._check(s, poses[:, t], poses[:, t + 1])
            r = None if pusher is None else pusher[:, t : t + 2]
            s = self.predict(s, poses[:, t], poses[:, t + 1], r)
            out.append(s)
        return torch.stack(out, 1)


__all__ = ["CHECKPOINT_FORMAT", "DVFModel"]
