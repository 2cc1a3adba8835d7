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
same formula on every pixel and is the reference; ``render_pusher`` runs the Taichi
kernels of ``nfd_taichi.kernels.raster``, which visit only each pose's footprint window
(about 20 × 20 of the 64 × 64 pixels at the defaults).
"""

from __future__ import annotations

import math

import torch
from torch.autograd.function import once_differentiable

from ..grid import Grid
from ..ti_runtime import ensure_taichi

MARGIN_TAUS = 8.0


def taichi_float(dtype: torch.dtype):
    """The Taichi float type matching a torch float32/float64 dtype (kernels' ``fp`` argument)."""
    import taichi as ti

    return {torch.float32: ti.f32, torch.float64: ti.f64}[dtype]


def _check_poses(poses: torch.Tensor) -> None:
    if not torch.is_tensor(poses):
        raise ValueError(f"poses must be a torch.Tensor [..., 3], got {type(poses).__name__}")
    if poses.dim() < 1 or poses.shape[-1] != 3:
        raise ValueError(f"poses must have trailing shape 3 (x, y, yaw), got {tuple(poses.shape)}")
    if not torch.isfinite(poses).all():
        raise ValueError("poses contain NaN or inf")


def _check_shape_params(length: float, thickness: float, softness: float) -> None:
    for name, value in (("length", length), ("thickness", thickness), ("softness", softness)):
        if not (value > 0 and math.isfinite(value)):
            raise ValueError(f"pusher {name} must be positive and finite, got {value}")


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


class _RenderPusher(torch.autograd.Function):
    """Sparse Taichi forward/backward over flat poses ``[B, 3]`` -> ``[B, H, W]``."""

    @staticmethod
    def forward(ctx, poses: torch.Tensor, grid: Grid, params: tuple) -> torch.Tensor:
        from nfd_taichi.kernels import raster

        flat = poses.detach().contiguous()  # a leaf with requires_grad must not reach Taichi
        out = torch.zeros((flat.shape[0], *grid.shape), dtype=flat.dtype, device=flat.device)
        if flat.shape[0] > 0:
            h, w = grid.shape
            raster.pusher_forward(flat, out.view(-1), h, w, *params, taichi_float(flat.dtype))
        ctx.save_for_backward(flat)
        ctx.params = params
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: torch.Tensor):
        from nfd_taichi.kernels import raster

        (flat,) = ctx.saved_tensors
        grad = torch.zeros_like(flat)  # fresh each call: repeated backwards never accumulate here
        if flat.shape[0] > 0:
            g = grad_out.detach().to(flat.dtype).contiguous()
            h, w = g.shape[-2:]
            raster.pusher_backward(
                flat, g.view(-1), grad, h, w, *ctx.params, taichi_float(flat.dtype)
            )
        return grad, None, None


def render_pusher(
    poses: torch.Tensor,
    grid: Grid | None = None,
    length: float = 0.05,
    thickness: float = 0.01,
    softness: float | None = None,
) -> torch.Tensor:
    """Soft occupancy ``[..., H, W]`` in [0, 1] of the pusher at ``poses [..., 3]``.

    Same values as ``render_pusher_dense`` (up to float rounding), differentiable w.r.t. all
    three pose coordinates; float32 or float64, any batch shape. Forward and backward are
    Taichi kernels that visit only the pixels of each pose's footprint window.
    """
    grid = grid or Grid()
    _check_poses(poses)
    if poses.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"poses must be float32 or float64, got {poses.dtype}")
    tau = default_softness(grid) if softness is None else float(softness)
    _check_shape_params(length, thickness, tau)
    ensure_taichi()
    from nfd_taichi.kernels import raster

    hl, ht, m = length / 2, thickness / 2, MARGIN_TAUS * tau
    reach = math.hypot(hl + m, ht + m)
    box = raster.footprint_box(reach, grid.resolution)
    params = (grid.x_min, grid.y_min, grid.resolution, hl, ht, tau, m, reach, box)
    batch = poses.shape[:-1]
    out = _RenderPusher.apply(poses.reshape(-1, 3), grid, params)
    return out.reshape(*batch, *grid.shape)
