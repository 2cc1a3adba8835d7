"""The policy's network: an image encoder of the scene and a denoiser over the push.

Input: the three channels the Transporter sees (density field, goal mask, obstacle mask,
``[3, H, W]``) with two coordinate channels added, so the encoding knows where things lie.
The encoder halves the grid three times (to 1/8) and flattens it into a conditioning vector.
The action is a push in the Curve planner's parameterisation: the ``ctrl`` control points of
a Bezier curve (``[ctrl, 2]``, pixel coordinates scaled to [-1, 1] about the grid centre).
Diffusion Policy (Chi et al. 2023) denoises action sequences with a 1D temporal U-Net; a
push of four control points is too short a sequence for one, so the denoiser here is an MLP
of residual blocks, each modulated (FiLM) by the scene encoding and the diffusion step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

ENCODERS = ("keypoints", "flatten")
HALF = 6  # the encoder's layers before its 1/2-resolution features (two conv blocks)


@dataclass(frozen=True)
class DiffusionConfig:
    """Architecture and diffusion process: ``width`` encoder channels at full resolution
    (doubling at each halving), ``embed`` the scene encoding's size, ``hidden`` and ``blocks``
    the denoiser's; ``ctrl`` the push's control points; ``train_steps`` the DDPM noise levels
    trained on, ``sample_steps`` the DDIM steps a sample takes; ``samples`` drawn a plan."""

    width: int = 16
    embed: int = 256
    # "keypoints": a flattened 1/8-resolution map plus spatial-softmax keypoints at 1/2
    # resolution (Diffusion Policy's image encoder ends in a spatial softmax: where a thing
    # lies, to a fraction of a pixel); "flatten": the 1/8-resolution map alone
    encoder: str = "flatten"
    keypoints: int = 32
    hidden: int = 256
    blocks: int = 3
    ctrl: int = 4
    train_steps: int = 100
    sample_steps: int = 10
    samples: int = 16

    def __post_init__(self) -> None:
        for name in ("width", "embed", "hidden", "blocks", "train_steps", "sample_steps",
                     "samples"):  # fmt: skip
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ValueError(f"DiffusionConfig.{name} must be a positive integer, got {v}")
        if self.encoder not in ENCODERS:
            raise ValueError(f"DiffusionConfig.encoder {self.encoder!r}: choose from {ENCODERS}")
        if self.ctrl < 2:
            raise ValueError(f"a push has at least 2 control points, got ctrl={self.ctrl}")
        if self.sample_steps > self.train_steps:
            raise ValueError(
                f"sample_steps {self.sample_steps} exceeds the {self.train_steps} trained levels"
            )

    @property
    def action_size(self) -> int:
        return 2 * self.ctrl


def coordinate_channels(h: int, w: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """``[2, H, W]``: each pixel centre's row and column scaled to [-1, 1]."""
    i = (torch.arange(h, dtype=dtype) + 0.5) / (h / 2) - 1
    j = (torch.arange(w, dtype=dtype) + 0.5) / (w / 2) - 1
    return torch.stack(torch.meshgrid(i, j, indexing="ij"))


class SceneEncoder(nn.Module):
    """``[B, 3, H, W]`` (sides divisible by 8) to ``[B, embed]`` (``DiffusionConfig.encoder``)."""

    def __init__(self, config: DiffusionConfig, shape: tuple[int, int]) -> None:
        super().__init__()
        h, w = shape
        if h % 8 or w % 8:
            raise ValueError(f"the encoder runs on grids of sides divisible by 8, not {shape}")
        c = config.width

        def conv(cin, cout, stride):
            return [nn.Conv2d(cin, cout, 3, stride, 1), nn.GroupNorm(4, cout), nn.Mish()]

        # layers [0, HALF): to 1/2 resolution; the rest to 1/8
        self.trunk = nn.Sequential(*conv(5, c, 1), *conv(c, 2 * c, 2), *conv(2 * c, 4 * c, 2),
                                   *conv(4 * c, 4 * c, 2))  # fmt: skip
        size = 4 * c * (h // 8) * (w // 8)
        self.keypoints = None
        if config.encoder == "keypoints":
            self.keypoints = nn.Sequential(
                *conv(2 * c, 2 * c, 1), nn.Conv2d(2 * c, config.keypoints, 1)
            )
            size += 2 * config.keypoints
            self.register_buffer("grid_h", coordinate_channels(h // 2, w // 2), persistent=False)
        self.head = nn.Sequential(nn.Linear(size, config.embed), nn.Mish())
        self.register_buffer("coords", coordinate_channels(h, w), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        coords = self.coords.to(x).expand(x.shape[0], -1, -1, -1)
        half = self.trunk[:HALF](torch.cat([x, coords], 1))
        parts = [self.trunk[HALF:](half).flatten(1)]
        if self.keypoints is not None:  # the expected position of each learned feature map
            attention = torch.softmax(self.keypoints(half).flatten(2), -1)  # [B, K, h·w]
            parts.append((attention @ self.grid_h.to(x).flatten(1).T).flatten(1))  # [B, 2K]
        return self.head(torch.cat(parts, 1))


def step_embedding(t: torch.Tensor, size: int) -> torch.Tensor:
    """Sinusoidal embedding ``[B, size]`` of diffusion steps ``t [B]``."""
    half = size // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / half)
    arg = t.float()[:, None] * freq[None]
    return torch.cat([arg.sin(), arg.cos()], 1)


class _FiLMBlock(nn.Module):
    def __init__(self, hidden: int, cond: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(hidden, elementwise_affine=False)
        self.film = nn.Linear(cond, 2 * hidden)
        self.mlp = nn.Sequential(nn.Linear(hidden, hidden), nn.Mish(), nn.Linear(hidden, hidden))

    def forward(self, h: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, shift = self.film(cond).chunk(2, -1)
        return h + self.mlp(self.norm(h) * (1 + scale) + shift)


class DiffusionNet(nn.Module):
    """The encoder and the noise predictor: ``noise(action [B, ctrl, 2], t [B], code [B,
    embed])`` is the predicted noise of ``action`` at step ``t`` given the scene's ``code``
    (``encode(x)``)."""

    def __init__(self, config: DiffusionConfig, shape: tuple[int, int]) -> None:
        super().__init__()
        self.config, self.shape = config, tuple(shape)
        self.encoder = SceneEncoder(config, shape)
        cond = config.embed + config.hidden
        self.step = nn.Sequential(
            nn.Linear(config.hidden, config.hidden), nn.Mish(), nn.Linear(config.hidden, config.hidden)
        )  # fmt: skip
        self.inp = nn.Linear(config.action_size, config.hidden)
        self.blocks = nn.ModuleList(_FiLMBlock(config.hidden, cond) for _ in range(config.blocks))
        self.out = nn.Sequential(
            nn.LayerNorm(config.hidden), nn.Linear(config.hidden, config.action_size)
        )

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        return self.encoder(x)

    def noise(self, action: torch.Tensor, t: torch.Tensor, code: torch.Tensor) -> torch.Tensor:
        b = action.shape[0]
        cond = torch.cat([code, self.step(step_embedding(t.expand(b), self.config.hidden))], 1)
        h = self.inp(action.reshape(b, -1))
        for block in self.blocks:
            h = block(h, cond)
        return self.out(h).view_as(action)


def num_parameters(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())
