"""Cropped rollouts of the NFD model: each step run on a window round the blade and written
back less a margin, kept as its windows (``WindowedRollout``) so planners score a push
without a whole-field tensor a step."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..fields.rasterize import render_pusher
from ..grid import Grid


@dataclass
class WindowedRollout:
    """A cropped rollout as its windows (``NFDModel.rollout_windows``), for ``B`` pushes of
    ``T`` steps on ``crop × crop`` windows.

    ``final [B, H, W]`` is the last field; step ``t`` added ``change[:, t]`` (zero in the
    margin it does not write back) at the flat pixels ``index[:, t]`` of window ``t``, and
    ``blade[:, t]`` is the pusher before and after step ``t`` rendered in that window. The
    blade fits in its window (the crop is many blade lengths), so the pusher's overlap with
    a map equals the whole-field rendering's."""

    final: torch.Tensor  # [B, H, W]
    index: torch.Tensor  # [B, T, crop²] long
    change: torch.Tensor  # [B, T, crop²]
    blade: torch.Tensor  # [B, T, 2, crop, crop]

    def frames(self, s0: torch.Tensor) -> torch.Tensor:
        """Every field ``[B, T, H, W]``, as ``NFDModel.rollout`` returns them."""
        s, out = s0.flatten(1), []
        for idx, change in zip(self.index.unbind(1), self.change.unbind(1), strict=True):
            s = s.scatter_add(1, idx, change)
            out.append(s.view_as(s0))
        return torch.stack(out, 1)

    def state_dots(self, s0: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        """``⟨weight, s_t⟩`` for ``t = 1..T``, ``[B, T]``, from ``s0 [B or 1, H, W]`` and the
        changes alone (``s_t`` is ``s_{t-1}`` plus step ``t``'s change); ``weight`` is one map
        ``[H, W]`` for every push."""
        w = weight.flatten().to(self.change.dtype)
        return (s0.flatten(1) @ w)[:, None] + ((w[self.index] * self.change).sum(2)).cumsum(1)

    def _at(self, weight: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """``weight`` at the flat pixels ``index [B, ...]``: one map ``[H, W]`` (or
        ``[1, H, W]``) for every push, or a map per push ``[B, H, W]``."""
        w = weight.to(self.blade.dtype)
        if w.dim() == 2 or w.shape[0] == 1:
            return w.flatten()[index]
        return w.flatten(1).gather(1, index.flatten(1)).view_as(index)

    def start_dot(self, weight: torch.Tensor) -> torch.Tensor:
        """``⟨weight, r(x_0)⟩`` ``[B]``: the blade where it is lowered, from window 0."""
        return (self._at(weight, self.index[:, 0]) * self.blade[:, 0, 0].flatten(1)).sum(1)

    def pusher_dots(self, weight: torch.Tensor) -> torch.Tensor:
        """``⟨weight, r(x_i)⟩`` for the waypoints ``i = 0..T``, ``[B, T+1]``: waypoint ``t``
        from window ``t``, the last from the last window. ``weight``: ``[H, W]`` or one map
        a push ``[B, H, W]``."""
        before = (self._at(weight, self.index) * self.blade[:, :, 0].flatten(2)).sum(2)
        last = (self._at(weight, self.index[:, -1]) * self.blade[:, -1, 1].flatten(1)).sum(1)
        return torch.cat([before, last[:, None]], 1)


def check_crop(alignment: int, crop: int, margin: int) -> None:
    """``ValueError`` unless ``crop`` is a positive multiple of ``alignment`` and ``margin``
    an integer in ``[0, crop/2)``."""
    a = alignment
    if int(crop) != crop or crop < a or crop % a:
        raise ValueError(f"crop must be a positive multiple of the net's alignment {a}, got {crop}")
    if int(margin) != margin or not 0 <= margin < crop / 2:
        raise ValueError(f"crop_margin must be an integer in [0, crop/2), got {margin}")


def crop_windows(model, poses: torch.Tensor, crop: int) -> torch.Tensor:
    """Window origins ``[B, T, 2]`` (pixel ``(i, j)``, long) of a cropped rollout of
    ``model`` along ``poses [B, T+1, 3]``: centred between each step's two poses, snapped to
    the model's ``alignment``, kept inside the field."""
    a, (h, w) = model.alignment, model.grid.shape
    centre = model.grid.world_to_pixel((poses[:, :-1, :2] + poses[:, 1:, :2]).detach() / 2)
    origin = torch.round((centre - crop / 2) / a) * a
    last = origin.new_tensor([(h - crop) // a * a, (w - crop) // a * a])
    return torch.minimum(origin.clamp(min=0), last).long()


def rollout_windows(
    model,
    s0: torch.Tensor,
    poses: torch.Tensor,
    crop: int,
    crop_margin: int = 0,
    blocked: torch.Tensor | None = None,
) -> WindowedRollout:
    """``NFDModel.rollout_windows``: the cropped rollout of ``model`` from ``s0 [B, H, W]``
    along ``poses [B, T+1, 3]`` (``s0`` checked by the caller)."""
    check_crop(model.alignment, crop, crop_margin)
    crop, margin = int(crop), int(crop_margin)
    b, (h, w) = s0.shape[0], model.grid.shape
    if crop > min(h, w):
        raise ValueError(f"crop {crop} is larger than the field {h}×{w}")
    origin = crop_windows(model, poses, crop)  # [B, T, 2]
    span = torch.arange(crop, device=s0.device)

    def inner(o, n):  # the part of the window written back: margin off the inner sides
        lo = torch.where(o > 0, margin, 0)[..., None]
        hi = torch.where(o + crop < n, crop - margin, crop)[..., None]
        return (span >= lo) & (span < hi)

    keep = inner(origin[..., 0], h)[..., :, None] & inner(origin[..., 1], w)[..., None, :]
    keep = keep.flatten(2).to(s0.dtype).unbind(1)
    walls = None  # the obstacle mask, flat: the transport head's walls, an input to see
    if blocked is not None and model.takes_obstacle:
        walls = blocked.to(s0.dtype).reshape(-1, h * w).expand(b, -1).reshape(-1)
    # the blade before and after each step rendered straight into that step's window:
    # the pose moved by the window's offset, on a crop-sized grid at the field's corner
    # (the same pixel centres as the full rendering, cropped)
    size = crop * model.grid.resolution
    corner = Grid(
        size=size, n=crop, center=(model.grid.x_min + size / 2, model.grid.y_min + size / 2)
    )
    shift = torch.zeros(*origin.shape[:2], 3, dtype=poses.dtype, device=poses.device)
    shift[..., :2] = origin.to(poses.dtype) * model.grid.resolution
    pair = torch.stack([poses[:, :-1] - shift, poses[:, 1:] - shift], 2).to(s0.dtype)
    blade = render_pusher(pair, corner, model.pusher_length, model.pusher_thickness, model.softness)
    # the state is updated in place through flat indices: indexing saves only the index,
    # so no step copies the whole [B, H·W] field forward
    base = (torch.arange(b, device=s0.device) * (h * w))[:, None]
    s, index, change = s0.reshape(-1).clone(), [], []
    for t, (o, r) in enumerate(zip(origin.unbind(1), blade.unbind(1), strict=True)):
        rows, cols = o[:, 0, None] + span, o[:, 1, None] + span  # [B, crop]
        idx = (base + (rows[:, :, None] * w + cols[:, None, :]).flatten(1)).flatten()
        window = s[idx].view(b, crop, crop)
        # the transport head moves no mass across the unwritten margin (it conserves the
        # field's mass through the windows too), nor into an obstacle
        wall = None
        obstacle = None if walls is None else walls[idx].view(b, crop, crop)
        if model.config.head == "transport":
            wall = 1 - keep[t].view(b, crop, crop)
            if obstacle is not None:
                wall = torch.maximum(wall, obstacle)
        step = (model(window, r[:, 0], r[:, 1], wall, obstacle) - window).flatten(1) * keep[t]
        s.index_add_(0, idx, step.flatten())
        index.append(idx.view(b, -1) - base)
        change.append(step)
    return WindowedRollout(
        final=s.view(b, h, w),
        index=torch.stack(index, 1),
        change=torch.stack(change, 1),
        blade=blade,
    )
