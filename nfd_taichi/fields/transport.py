"""Differentiable mass transport: a density field moved by a per-pixel shift, mass conserved.

``transport(s, shift, blocked)`` moves each pixel's mass by its shift (pixels, ``[B, 2, H,
W]``, axis 0 along the image's ``i``, axis 1 along ``j``) and splats it bilinearly onto the
four pixels round its new position (``nfd_taichi.kernels.transport``, forward and backward
in Taichi). Pixels where ``blocked`` is 1 (an obstacle, the border of a rollout window)
neither send nor receive mass; mass offered to them or off the image stays where it was. So
the total mass of every field is conserved to float rounding and nothing turns negative;
where shifts converge the density may exceed 1 (mass piled up). ``transport_reference`` is
the same map in plain torch (the tests' reference).

``spill_overflow(s, blocked, steps)`` is the capacity bound: each step, every pixel above 1
hands its excess to its eight neighbours in proportion to the room they have below 1 (none
to a blocked pixel or off the image), so mass pushed together spreads sideways as objects
do, and the total stays exact (what is handed out is what is received).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from ..ti_runtime import cpu_threads, ensure_taichi
from .rasterize import taichi_float


def _check(s: torch.Tensor, shift: torch.Tensor, blocked: torch.Tensor | None) -> torch.Tensor:
    if s.dim() != 3:
        raise ValueError(f"s must be [B, H, W], got shape {tuple(s.shape)}")
    if shift.shape != (s.shape[0], 2, *s.shape[1:]):
        raise ValueError(
            f"shift must be [B, 2, H, W] = {(s.shape[0], 2, *s.shape[1:])}, got {tuple(shift.shape)}"
        )
    if s.dtype not in (torch.float32, torch.float64) or shift.dtype != s.dtype:
        raise ValueError(
            f"s and shift must share a float32/float64 dtype, got {s.dtype}, {shift.dtype}"
        )
    return _blocked_map(s, blocked)


def _blocked_map(s: torch.Tensor, blocked: torch.Tensor | None) -> torch.Tensor:
    """``blocked`` as the kernels read it: ``[1 or B, H, W]`` in [0, 1], contiguous."""
    if blocked is None:
        return s.new_zeros(1, *s.shape[1:])
    if blocked.dim() == 2:
        blocked = blocked[None]
    if (
        blocked.dim() != 3
        or blocked.shape[1:] != s.shape[1:]
        or blocked.shape[0] not in (1, s.shape[0])
    ):
        raise ValueError(
            f"blocked must be [H, W], [1, H, W] or [B, H, W] for s {tuple(s.shape)}, got {tuple(blocked.shape)}"
        )
    return blocked.detach().to(s.dtype).clamp(0.0, 1.0).contiguous()


def transport(
    s: torch.Tensor, shift: torch.Tensor, blocked: torch.Tensor | None = None
) -> torch.Tensor:
    """``s [B, H, W]`` with each pixel's mass moved by ``shift [B, 2, H, W]`` (pixels);
    ``blocked`` ``[H, W]``, ``[1, H, W]`` or ``[B, H, W]`` in [0, 1] (None: nothing blocked).
    Differentiable w.r.t. ``s`` and ``shift``; ``blocked`` is a constant."""
    b = _check(s, shift, blocked)
    if not (torch.isfinite(shift).all()):
        raise ValueError("shift contains NaN or inf")
    ensure_taichi()
    # the shifts as maps of one-pixel blocks [B, H, W, 2], read as they are (span 1, offset 0)
    return _TransportMaps.apply(s, shift.permute(0, 2, 3, 1), b, 1, 1.0, 0.0)


class _TransportMaps(torch.autograd.Function):
    @staticmethod
    def forward(ctx, s, maps, blocked, stem: int, span: float, offset: float) -> torch.Tensor:
        from nfd_taichi.kernels import transport as kernel

        s_, u_ = s.detach().contiguous(), maps.detach().contiguous()
        out = torch.zeros_like(s_)
        b, h, w = s_.shape
        n = u_.shape[-1] // stem**2
        if s_.numel():
            kernel.transport_maps_forward(
                s_.view(-1), u_.view(-1), blocked.view(-1), out.view(-1), b, h, w,
                span, offset, kernel.forward_spread(b, cpu_threads()), stem, n,
                taichi_float(s_.dtype),
            )  # fmt: skip
        ctx.save_for_backward(s_, u_, blocked)
        ctx.stem, ctx.span, ctx.offset = stem, span, offset
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: torch.Tensor):
        from nfd_taichi.kernels import transport as kernel

        s_, u_, blocked = ctx.saved_tensors
        grad_s, grad_u = torch.empty_like(s_), torch.empty_like(u_)
        if s_.numel():
            g = grad_out.detach().to(s_.dtype).contiguous()
            b, h, w = s_.shape
            kernel.transport_maps_backward(
                s_.view(-1), u_.view(-1), blocked.view(-1), g.view(-1), grad_s.view(-1),
                grad_u.view(-1), b, h, w, ctx.span, ctx.offset, ctx.stem, u_.shape[-1] // ctx.stem**2,
                taichi_float(s_.dtype),
            )  # fmt: skip
        return grad_s, grad_u, None, None, None, None


def transport_maps(
    s: torch.Tensor,
    maps: torch.Tensor,
    blocked: torch.Tensor | None,
    stem: int,
    max_shift: float,
) -> torch.Tensor:
    """The transport head's move in one kernel: ``s [B, H, W]`` moved by the head's squashed
    maps ``maps [B, H/k, W/k, k²·n]`` (``k = stem``; values in [0, 1]), sub-pixel ``(i, j)``
    of each ``k × k`` block reading channels ``(i·k + j)·n + a``: ``u_0``, ``u_1`` give the
    shift ``max_shift·(2u − 1)`` along each axis and, with ``n = 3``, ``u_2`` the share of
    the pixel's mass that moves (the rest stays in place). The same map as ``(s − u_2·s) +
    transport(u_2·s, shift, blocked)`` without the maps' copy to pixel order or a pass a
    term; differentiable w.r.t. ``s`` and ``maps``."""
    if s.dim() != 3 or maps.dim() != 4:
        raise ValueError(f"s must be [B, H, W] and maps [B, H/k, W/k, k²·n], got "
                         f"{tuple(s.shape)}, {tuple(maps.shape)}")  # fmt: skip
    b, h, w = s.shape
    k = int(stem)
    if k < 1 or h % k or w % k or maps.shape[:3] != (b, h // k, w // k) or (
        maps.shape[3] not in (2 * k * k, 3 * k * k)
    ):
        raise ValueError(
            f"maps must be [B, H/k, W/k, k²·n] with n 2 or 3 for s {tuple(s.shape)} and "
            f"stem {stem}, got {tuple(maps.shape)}"
        )
    if s.dtype not in (torch.float32, torch.float64) or maps.dtype != s.dtype:
        raise ValueError(
            f"s and maps must share a float32/float64 dtype, got {s.dtype}, {maps.dtype}"
        )
    fixed = _blocked_map(s, blocked)
    ensure_taichi()
    return _TransportMaps.apply(s, maps, fixed, k, 2.0 * float(max_shift), float(max_shift))


def transport_reference(
    s: torch.Tensor, shift: torch.Tensor, blocked: torch.Tensor | None = None
) -> torch.Tensor:
    """The same map as ``transport`` in plain torch (dense scatter over the four corners)."""
    blocked = _check(s, shift, blocked).expand(s.shape[0], -1, -1)
    bsz, h, w = s.shape
    ii, jj = torch.meshgrid(
        torch.arange(h, dtype=s.dtype), torch.arange(w, dtype=s.dtype), indexing="ij"
    )
    pi, pj = ii + shift[:, 0], jj + shift[:, 1]
    i0, j0 = torch.floor(pi), torch.floor(pj)
    fi, fj = pi - i0, pj - j0
    move = s * (1 - blocked)
    out = (s * blocked).flatten(1)
    src = (ii * w + jj).long().flatten()[None].expand(bsz, -1)
    for a in (0, 1):
        for c in (0, 1):
            wgt = (fi if a else 1 - fi) * (fj if c else 1 - fj)
            ti, tj = i0 + a, j0 + c
            inside = (ti >= 0) & (ti < h) & (tj >= 0) & (tj < w)
            tgt = (ti.clamp(0, h - 1) * w + tj.clamp(0, w - 1)).long().flatten(1)
            o = torch.where(inside, 1 - blocked.flatten(1).gather(1, tgt).view_as(ti), 0.0)
            offered = move * wgt
            out = out.scatter_add(1, tgt, (offered * o).flatten(1))
            out = out.scatter_add(1, src, (offered * (1 - o)).flatten(1))
    return out.view(bsz, h, w)


_RING = torch.tensor([[1.0, 1.0, 1.0], [1.0, 0.0, 1.0], [1.0, 1.0, 1.0]])


def spill_overflow(
    s: torch.Tensor, blocked: torch.Tensor | None = None, steps: int = 4
) -> torch.Tensor:
    """``s [B, H, W]`` after ``steps`` rounds of handing each pixel's mass above 1 to its
    eight neighbours, in proportion to their room below 1 (blocked pixels, ``[H, W]`` /
    ``[1 or B, H, W]``, have none). Mass-conserving and differentiable; a pixel whose
    neighbours are all full keeps its excess."""
    if s.dim() != 3:
        raise ValueError(f"s must be [B, H, W], got shape {tuple(s.shape)}")
    if int(steps) != steps or steps < 0:
        raise ValueError(f"steps must be a non-negative integer, got {steps}")
    ring = _RING.to(s.dtype).to(s.device)[None, None]
    open_ = 1.0 if blocked is None else 1.0 - blocked.to(s.dtype).reshape(-1, *s.shape[1:])
    for _ in range(int(steps)):
        excess = torch.relu(s - 1.0)
        room = torch.relu(1.0 - s) * open_
        around = F.conv2d(room[:, None], ring, padding=1)[:, 0]  # room of each pixel's ring
        given = torch.where(around > 0, excess, torch.zeros_like(excess))
        share = given / torch.where(around > 0, around, torch.ones_like(around))
        s = s - given + room * F.conv2d(share[:, None], ring, padding=1)[:, 0]
    return s


__all__ = ["spill_overflow", "transport", "transport_maps", "transport_reference"]
