"""Differentiable soft rasterization of the flat pusher into a density field.

Pose convention (every part of the project uses it): ``pose = (x, y, yaw)`` in metres and
radians; ``yaw`` is the direction the blade faces and pushes (its normal
``n = (cos yaw, sin yaw)``); the blade's length runs along ``t = (-sin yaw, cos yaw)``.

For a pixel centre ``p`` let ``u = (p - c)·t`` and ``v = (p - c)·n``. The occupancy is the
SoftRas-style sigmoid-edged rectangle

    r(p) = σ((L/2 + u)/τ) σ((L/2 - u)/τ) σ((T/2 + v)/τ) σ((T/2 - v)/τ)

with ``τ = softness`` (metres), set to exactly 0 outside the footprint box
``|u| ≤ L/2 + m, |v| ≤ T/2 + m`` with margin ``m = MARGIN_TAUS·τ`` (where r < 4e-4), so
that a kernel need only touch the pixels in that box. ``render_pusher_dense`` computes the
same formula on every pixel and is the reference.
"""

from __future__ import annotations

import torch

from .grid import Grid

MARGIN_TAUS = 8.0


def _check_poses(poses: torch.Tensor) -> None:
    if not torch.is_tensor(poses):
        raise ValueError(f"poses must be a torch.Tensor [..., 3], got {type(poses).__name__}")
    if poses.dim() < 1 or poses.shape[-1] != 3:
        raise ValueError(f"poses must have trailing shape 3 (x, y, yaw), got {tuple(poses.shape)}")
    if not torch.isfinite(poses).all():
        raise ValueError("poses contain NaN or inf")


def _check_shape_params(length: float, thickness: float, softness: float) -> None:
    for name, value in (("length", length), ("thickness", thickness), ("softness", softness)):
        if not (value > 0):
            raise ValueError(f"pusher {name} must be positive, got {value}")


def default_softness(grid: Grid) -> float:
    """Edge softness τ: half a pixel, so gradients reach a few pixels off the blade."""
    return 0.5 * grid.resolution


def render_pusher_dense(
    poses: torch.Tensor,
    grid: Grid,
    length: float = 0.05,
    thickness: float = 0.01,
    softness: float | None = None,
) -> torch.Tensor:
    """Reference rasterizer: the module's formula on every pixel, in plain torch. ``[..., H, W]``."""
    _check_poses(poses)
    tau = default_softness(grid) if softness is None else float(softness)
    _check_shape_params(length, thickness, tau)
    X, Y = grid.pixel_centers(poses.dtype)
    X, Y = X.to(poses.device), Y.to(poses.device)
    x, y, yaw = (poses[..., k, None, None] for k in range(3))
    c, s = torch.cos(yaw), torch.sin(yaw)
    dx, dy = X - x, Y - y
    u = -s * dx + c * dy
    v = c * dx + s * dy
    hl, ht = length / 2, thickness / 2
    occ = (
        torch.sigmoid((hl + u) / tau)
        * torch.sigmoid((hl - u) / tau)
        * torch.sigmoid((ht + v) / tau)
        * torch.sigmoid((ht - v) / tau)
    )
    m = MARGIN_TAUS * tau
    inside = (u.abs() <= hl + m) & (v.abs() <= ht + m)
    return torch.where(inside, occ, torch.zeros_like(occ))


def render_pusher(
    poses: torch.Tensor,
    grid: Grid,
    length: float = 0.05,
    thickness: float = 0.01,
    softness: float | None = None,
) -> torch.Tensor:
    """Soft occupancy ``[..., H, W]`` in [0, 1] of the pusher at ``poses [..., 3]``.

    Differentiable w.r.t. all three pose coordinates. (Placeholder: dense reference until the
    sparse Taichi kernel lands.)
    """
    return render_pusher_dense(poses, grid, length, thickness, softness)
