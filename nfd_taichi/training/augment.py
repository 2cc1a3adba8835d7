"""Symmetry augmentation: the 8 symmetries of the square (dihedral group D4: 90° rotations
and mirror flips) applied to fields and poses together. Element ``k`` (0..7) is: transpose
if bit 0, then flip axis -2 (world x) if bit 1, then flip axis -1 (world y) if bit 2.
"""

from __future__ import annotations

import math

import torch

from ..grid import Grid


def _check_element(k: int) -> None:
    if int(k) != k or not 0 <= k < 8:
        raise ValueError(f"D4 element must be an integer in 0..7, got {k}")


def d4_fields(fields: torch.Tensor, k: int) -> torch.Tensor:
    """Fields ``[..., H, W]`` under symmetry ``k`` of the square (see module docstring)."""
    _check_element(k)
    if fields.dim() < 2 or fields.shape[-1] != fields.shape[-2]:
        raise ValueError(f"fields must end in a square [n, n], got {tuple(fields.shape)}")
    if k & 1:
        fields = fields.transpose(-1, -2)
    if k & 2:
        fields = fields.flip(-2)
    if k & 4:
        fields = fields.flip(-1)
    return fields


def d4_poses(poses: torch.Tensor, k: int, grid: Grid) -> torch.Tensor:
    """Poses ``[..., 3]`` under the symmetry ``k`` that ``d4_fields`` applies to images.

    Offsets from the grid centre: transpose swaps (dx, dy) and maps yaw → π/2 − yaw (the blade
    normal's components swap); a flip of x maps dx → −dx, yaw → π − yaw; of y, dy → −dy,
    yaw → −yaw.
    """
    _check_element(k)
    if poses.shape[-1] != 3:
        raise ValueError(f"poses must be [..., 3], got {tuple(poses.shape)}")
    dx = poses[..., 0] - grid.center[0]
    dy = poses[..., 1] - grid.center[1]
    yaw = poses[..., 2]
    if k & 1:
        dx, dy, yaw = dy, dx, math.pi / 2 - yaw
    if k & 2:
        dx, yaw = -dx, math.pi - yaw
    if k & 4:
        dy, yaw = -dy, -yaw
    yaw = torch.remainder(yaw + math.pi, 2 * math.pi) - math.pi
    return torch.stack([dx + grid.center[0], dy + grid.center[1], yaw], -1)


def _each(t: torch.Tensor, ks: torch.Tensor, transform) -> torch.Tensor:
    """``t [B, ...]`` with sample ``b`` mapped by ``transform(t_b, ks[b])``, one call an element."""
    out = t.clone()
    for k in range(1, 8):
        m = ks == k
        if m.any():
            out[m] = transform(t[m], k)
    return out


def d4_fields_each(fields: torch.Tensor, ks: torch.Tensor) -> torch.Tensor:
    """Fields ``[B, ..., H, W]``, sample ``b`` under symmetry ``ks[b]``."""
    return _each(fields, ks, d4_fields)


def d4_poses_each(poses: torch.Tensor, ks: torch.Tensor, grid: Grid) -> torch.Tensor:
    """Poses ``[B, ..., 3]``, sample ``b`` under symmetry ``ks[b]``."""
    return _each(poses, ks, lambda p, k: d4_poses(p, k, grid))


def augment_batch(
    s: torch.Tensor,
    s1: torch.Tensor,
    x: torch.Tensor,
    x1: torch.Tensor,
    grid: Grid,
    generator: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each sample under a random D4 element (drawn from ``generator``)."""
    ks = torch.randint(0, 8, (s.shape[0],), generator=generator)
    return (
        d4_fields_each(s, ks),
        d4_fields_each(s1, ks),
        d4_poses_each(x, ks, grid),
        d4_poses_each(x1, ks, grid),
    )
