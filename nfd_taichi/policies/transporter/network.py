"""The policy's network: attention over push starts and transport to push ends.

Input: three channels on the workspace grid, the observed density field, the goal mask and
the obstacle mask (``[3, H, W]``). Two fully convolutional heads, each a small U-Net:

- attention: logits over push-start pixels ``[H, W]``; with ``TransporterConfig.symmetric``
  averaged over the four right-angle rotations of the input (rotated back), so rotating the
  input by 90° rotates the heatmap by 90° exactly; without (the default, a quarter of the
  cost) only rotation augmentation teaches it the symmetry;
- transport: key features of the scene ``[C, H, W]`` and query features cropped
  ``crop × crop`` around the start, rotated by each of ``rotations`` angles ``2πr/R``; their
  cross-correlation is logits over push-end pixels per rotation ``[R, H, W]``. Rotation ``r``
  is the push's heading (start to end) binned to ``R`` angles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class TransporterConfig:
    """Architecture: ``rotations`` push headings, a ``crop``-pixel (odd) query crop,
    ``width`` channels at full resolution in each U-Net (twice that below), ``features``
    channels of the key and query features; ``symmetric``: the attention averaged over the
    four right-angle rotations."""

    rotations: int = 16
    crop: int = 13
    width: int = 12
    features: int = 8
    # off by default: four U-Net passes a step (measured 2.2x a training step's time on CPU)
    symmetric: bool = False

    def __post_init__(self) -> None:
        if self.rotations < 1 or self.crop < 1 or self.crop % 2 == 0:
            raise ValueError(
                f"need rotations >= 1 and an odd crop, got {self.rotations}, {self.crop}"
            )
        if self.width < 1 or self.features < 1:
            raise ValueError(f"need width, features >= 1, got {self.width}, {self.features}")


def _block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, 1),
        nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, 1, 1),
        nn.ReLU(inplace=True),
    )


class _UNet(nn.Module):
    """Three halvings (to 1/8 resolution) and back with skips; any side divisible by 8."""

    def __init__(self, cin: int, cout: int, width: int) -> None:
        super().__init__()
        w, w2 = width, 2 * width
        self.e0, self.e1 = _block(cin, w), _block(w, w2, 2)
        self.e2, self.e3 = _block(w2, w2, 2), _block(w2, w2, 2)
        self.d2, self.d1, self.d0 = _block(2 * w2, w2), _block(2 * w2, w2), _block(w2 + w, w)
        self.out = nn.Conv2d(w, cout, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        e0 = self.e0(x)
        e1 = self.e1(e0)
        e2 = self.e2(e1)
        e3 = self.e3(e2)

        def up(a, like):
            return F.interpolate(a, size=like.shape[-2:], mode="nearest")

        d2 = self.d2(torch.cat([up(e3, e2), e2], 1))
        d1 = self.d1(torch.cat([up(d2, e1), e1], 1))
        d0 = self.d0(torch.cat([up(d1, e0), e0], 1))
        return self.out(d0)


class TransporterNet(nn.Module):
    """The attention and transport heads (this module's docstring) on inputs ``[B, 3, H,
    W]`` with ``H`` and ``W`` divisible by 8."""

    def __init__(self, config: TransporterConfig | None = None) -> None:
        super().__init__()
        self.config = config or TransporterConfig()
        c = self.config
        self.attend = _UNet(3, 1, c.width)
        self.key = _UNet(3, c.features, c.width)
        self.query = _UNet(3, c.features, c.width)

    def attention(self, x: torch.Tensor) -> torch.Tensor:
        """Start logits ``[B, H, W]``."""
        if not self.config.symmetric:
            return self.attend(x)[:, 0]
        dims = (-2, -1)
        out = [torch.rot90(self.attend(torch.rot90(x, k, dims)), -k, dims) for k in range(4)]
        return torch.stack(out).mean(0)[:, 0]

    def crops(self, q: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
        """Query features ``q [B, C, H, W]`` cropped round continuous pixel coordinates
        ``start [B, 2]`` (``(i, j)``, pixel centres at +0.5) and rotated by each angle:
        ``[B, R, C, K, K]`` (zeros outside the image)."""
        c = self.config
        b, ch, h, w = q.shape
        k = c.crop
        off = torch.arange(k, dtype=q.dtype, device=q.device) - k // 2
        du, dv = torch.meshgrid(off, off, indexing="ij")  # crop rows along i, columns along j
        theta = 2 * math.pi * torch.arange(c.rotations, dtype=q.dtype, device=q.device)
        theta = theta / c.rotations
        cos, sin = theta.cos()[:, None, None], theta.sin()[:, None, None]
        di = cos * du - sin * dv  # [R, K, K]: the crop's axes turned by theta in (i, j)
        dj = sin * du + cos * dv
        pi = start[:, 0, None, None, None] + di  # [B, R, K, K]
        pj = start[:, 1, None, None, None] + dj
        grid = torch.stack([2 * pj / w - 1, 2 * pi / h - 1], -1)  # grid_sample's (x=j, y=i)
        grid = grid.reshape(b, c.rotations * k, k, 2)
        out = F.grid_sample(q, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        return out.view(b, ch, c.rotations, k, k).transpose(1, 2)

    def transport(self, x: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
        """End logits ``[B, R, H, W]`` for starts ``start [B, 2]`` (continuous pixel
        coordinates, one a sample of ``x``)."""
        b, _, h, w = x.shape
        key, query = self.key(x), self.query(x)
        kernels = self.crops(query, start)  # [B, R, C, K, K]
        r, ch, k = kernels.shape[1], kernels.shape[2], kernels.shape[-1]
        out = F.conv2d(
            key.reshape(1, b * ch, h, w), kernels.reshape(b * r, ch, k, k), padding=k // 2, groups=b
        )
        return out.view(b, r, h, w)

    def transport_many(self, x: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
        """End logits ``[N, R, H, W]`` of ``N`` starts ``[N, 2]`` in one scene ``x [1, 3,
        H, W]`` (its features computed once)."""
        key, query = self.key(x), self.query(x)
        n = starts.shape[0]
        kernels = self.crops(query.expand(n, *query.shape[1:]), starts)
        r, ch, k = kernels.shape[1], kernels.shape[2], kernels.shape[-1]
        out = F.conv2d(key, kernels.reshape(n * r, ch, k, k), padding=k // 2)
        return out.view(n, r, *x.shape[-2:])


def num_parameters(net: nn.Module) -> int:
    """How many weights ``net`` holds."""
    return sum(p.numel() for p in net.parameters())
