"""A fully connected field dynamics net (the locality analysis' contrast to the U-Net)."""

from __future__ import annotations

import torch
from torch import nn


class MLPDynamics(nn.Module):
    """Fully connected baseline with NFD's interface: ``[s, r_t, r_t1]`` flattened → ``s_{t+1}``.

    Only for the locality analysis: an untrained MLP couples every input pixel to every output
    pixel alike, the contrast to the FCN's local receptive field.
    """

    def __init__(self, shape: tuple[int, int], hidden: int = 256, layers: int = 2) -> None:
        super().__init__()
        if len(shape) != 2 or any(int(n) != n or n < 1 for n in shape):
            raise ValueError(f"shape must be two positive integers (H, W), got {shape}")
        h, w = int(shape[0]), int(shape[1])
        if int(hidden) != hidden or hidden < 1 or int(layers) != layers or layers < 1:
            raise ValueError(f"hidden and layers must be positive integers, got {hidden}, {layers}")
        self.shape = (h, w)
        dims = [3 * h * w] + [int(hidden)] * int(layers)
        body: list[nn.Module] = []
        for d_in, d_out in zip(dims[:-1], dims[1:], strict=True):
            body += [nn.Linear(d_in, d_out), nn.ReLU()]
        self.net = nn.Sequential(*body, nn.Linear(dims[-1], h * w))

    def forward(self, s: torch.Tensor, r_t: torch.Tensor, r_t1: torch.Tensor) -> torch.Tensor:
        if (
            s.dim() != 3
            or tuple(s.shape[-2:]) != self.shape
            or r_t.shape != s.shape
            or r_t1.shape != s.shape
        ):
            raise ValueError(
                f"forward expects s, r_t, r_t1 all [B, {self.shape[0]}, {self.shape[1]}], got "
                f"{tuple(s.shape)}, {tuple(r_t.shape)}, {tuple(r_t1.shape)}"
            )
        x = torch.cat([s.flatten(1), r_t.flatten(1), r_t1.flatten(1)], 1)
        return torch.sigmoid(self.net(x)).view_as(s)
