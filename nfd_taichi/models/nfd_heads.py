"""The NFD U-Net's output heads: the last 1×1 convolution's channels turned into
``s_{t+1}`` (absolute, gated, or mass-conserving transport; ``nfd`` describes each)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..fields.transport import spill_overflow, transport_maps
from .nfd_config import ModelConfig


def head_channels(config: ModelConfig) -> int:
    """Output channels a sub-pixel of the stem's block: the head's maps."""
    heads = {"absolute": 1, "gated": 2, "transport": 3 if config.stay_gate else 2}
    return heads[config.head]


def init_head(out: nn.Conv2d, config: ModelConfig) -> None:
    """Start the output convolution near the identity: most pixels do not change."""
    with torch.no_grad():
        if config.head == "gated":
            out.bias[0::2] = -4.0  # every sub-pixel's gate
        elif config.head == "transport":
            out.weight.zero_()  # no shift anywhere (half of the mass gated to move)
            out.bias.zero_()


def apply_head(
    config: ModelConfig,
    s: torch.Tensor,
    z: torch.Tensor,
    blocked: torch.Tensor | None,
    h: int,
    w: int,
) -> torch.Tensor:
    """``s_{t+1}`` ``[B, h, w]`` from the (padded) field ``s [B, hp, wp]`` and the output
    convolution's ``z [B, heads·k², hp/k, wp/k]``; ``blocked``: the transport head's walls."""
    if config.head == "transport":
        return transport_head(config, s, z, blocked, h, w)
    b, hp, wp = s.shape
    k = config.stem
    # outputs per sub-pixel: channel (i·k + j)·heads + head; the head is applied on the
    # blocks and depth-to-space is the one copy back to [B, H, W]
    z = torch.sigmoid(z).permute(0, 2, 3, 1)
    z = z.reshape(b, hp // k, wp // k, k, k, -1)
    if config.head == "absolute":
        out = z[..., 0]
    else:
        blocks = s.view(b, hp // k, k, wp // k, k).transpose(2, 3)  # each pixel's k × k block
        out = torch.lerp(blocks, z[..., 1], z[..., 0])  # (1 − g)·s + g·c
    return out.transpose(2, 3).reshape(b, hp, wp)[:, :h, :w]


def transport_head(
    config: ModelConfig,
    s: torch.Tensor,
    z: torch.Tensor,
    blocked: torch.Tensor | None,
    h: int,
    w: int,
) -> torch.Tensor:
    """Move the (padded) field ``s`` by the shifts ``z`` encodes: channel ``(i·k + j)·n +
    a`` holds sub-pixel ``(i, j)``'s shift along axis ``a`` (``n`` = 2), then its gate
    (``n`` = 3, ``stay_gate``). The padding is blocked, so no mass leaves the ``h × w``
    field."""
    b, hp, wp = s.shape
    k, n = config.stem, z.shape[1] // config.stem**2
    # shift max_shift·tanh(z) as max_shift·(2σ(2z) − 1), the same map to float rounding
    # (torch's CPU sigmoid is several times faster than its tanh), and the gate σ(z): one
    # sigmoid over the maps in their own block layout, read there by the transport kernel
    scale = z.new_tensor([2.0, 2.0, 1.0][:n]).repeat(k * k)
    maps = torch.sigmoid(z * scale[:, None, None]).permute(0, 2, 3, 1)
    wall = s.new_zeros(1, h, w) if blocked is None else blocked.to(s.dtype)
    wall = F.pad(wall.reshape(-1, h, w), (0, wp - w, 0, hp - h), value=1.0)
    out = transport_maps(s, maps, wall, k, config.max_shift)
    if config.spill_steps:
        out = spill_overflow(out, wall, config.spill_steps)
    return out[:, :h, :w]
