"""The policy's inputs and labels from expert pushes, and the rotations that augment them.

Every sample is rotated about the image centre by a random angle: the field bilinear, the
masks nearest, the labels with it; the nearest right angle where a label would leave the
image.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F

from ...grid import Grid

if TYPE_CHECKING:
    from ...data.expert import ExpertDataset

Tensors = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]


def net_input(
    field_: np.ndarray | torch.Tensor,
    goal_mask: np.ndarray | torch.Tensor,
    obstacle_mask: np.ndarray | torch.Tensor | None,
) -> torch.Tensor:
    """``[..., 3, H, W]`` float32: field, goal mask, obstacle mask (None: none)."""
    s = torch.as_tensor(np.asarray(field_), dtype=torch.float32)
    g = torch.as_tensor(np.asarray(goal_mask)).to(torch.float32)
    o = torch.zeros_like(s) if obstacle_mask is None else torch.as_tensor(np.asarray(obstacle_mask))
    return torch.stack([s, g.expand_as(s), o.to(torch.float32).expand_as(s)], -3)


def heading_bin(heading: torch.Tensor, rotations: int) -> torch.Tensor:
    """The rotation index ``[...]`` (long) of headings (rad)."""
    step = 2 * math.pi / rotations
    return torch.round(torch.remainder(heading, 2 * math.pi) / step).long() % rotations


def push_labels(grid: Grid, start: np.ndarray, end: np.ndarray) -> dict[str, torch.Tensor]:
    """Continuous pixel coordinates of the push starts and ends ``[N, 2]`` and their
    headings ``[N]`` (start to end; the start's yaw where they nearly coincide)."""
    s = torch.as_tensor(np.asarray(start), dtype=torch.float64)
    e = torch.as_tensor(np.asarray(end), dtype=torch.float64)
    chord = e[:, :2] - s[:, :2]
    heading = torch.where(chord.norm(dim=-1) > 1e-3, torch.atan2(chord[:, 1], chord[:, 0]), s[:, 2])
    return {
        "start": grid.world_to_pixel(s[:, :2]).float(),
        "end": grid.world_to_pixel(e[:, :2]).float(),
        "heading": heading.float(),
    }


def rotate_batch(
    x: torch.Tensor,
    start: torch.Tensor,
    end: torch.Tensor,
    heading: torch.Tensor,
    angle: torch.Tensor,
) -> Tensors:
    """Inputs ``[B, 3, H, W]`` (square) and labels rotated by ``angle [B]`` (rad) about the
    image centre: the field bilinear, the masks nearest, start/end ``[B, 2]`` (continuous
    pixel coordinates) and headings with them. A right angle turns the image exactly as
    ``torch.rot90`` (``(i, j)`` to ``(-j, i)`` about the centre for +90°)."""
    shape = x.shape[-2:]
    return (rotate_inputs(x, angle), rotate_points(start, angle, shape),
            rotate_points(end, angle, shape), heading + angle.to(heading.dtype))  # fmt: skip


def rotate_inputs(x: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Inputs ``[B, C, H, W]`` (field first, masks after) rotated by ``angle [B]`` about the
    image centre: the field bilinear, the masks nearest (``rotate_batch``)."""
    b = x.shape[0]
    cos, sin = angle.cos(), angle.sin()
    # output (x=j, y=i) in normalised coordinates samples the input at R(-angle) of it
    theta = torch.zeros(b, 2, 3, dtype=x.dtype)
    theta[:, 0, 0], theta[:, 0, 1] = cos, -sin
    theta[:, 1, 0], theta[:, 1, 1] = sin, cos
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    field_ = F.grid_sample(x[:, :1], grid, mode="bilinear", align_corners=False)
    masks = F.grid_sample(x[:, 1:], grid, mode="nearest", align_corners=False)
    return torch.cat([field_, masks], 1)


def rotate_points(p: torch.Tensor, angle: torch.Tensor, shape) -> torch.Tensor:
    """Continuous pixel coordinates ``p [B, ..., 2]`` turned by ``angle [B]`` about the
    centre of an image of ``shape``, as ``rotate_inputs`` turns the image."""
    h, w = shape
    centre = torch.tensor([h / 2, w / 2], dtype=p.dtype)
    d = p - centre
    extra = (1,) * (p.dim() - 2)
    c = angle.cos().to(p.dtype).view(-1, *extra, 1)
    s = angle.sin().to(p.dtype).view(-1, *extra, 1)
    return centre + torch.cat([c * d[..., :1] - s * d[..., 1:], s * d[..., :1] + c * d[..., 1:]], -1)


def augment_angles(
    start: torch.Tensor, end: torch.Tensor, shape: tuple[int, int], g: torch.Generator
) -> torch.Tensor:
    """A random angle ``[B]`` a sample, replaced by its nearest right angle where the
    rotated start or end would leave the image (a right angle keeps both inside)."""
    b = start.shape[0]
    angle = torch.rand(b, generator=g, dtype=torch.float64) * 2 * math.pi
    h, w = shape
    centre = torch.tensor([h / 2, w / 2], dtype=torch.float64)
    inside = torch.ones(b, dtype=torch.bool)
    for p in (start.double(), end.double()):
        d = p - centre
        c, s = angle.cos()[:, None], angle.sin()[:, None]
        q = centre + torch.cat([c * d[:, :1] - s * d[:, 1:], s * d[:, :1] + c * d[:, 1:]], 1)
        inside &= ((q >= 0) & (q < torch.tensor([h, w]))).all(1)
    snapped = torch.round(angle / (math.pi / 2)) * (math.pi / 2)
    return torch.where(inside, angle, snapped).float()


def pixel_index(p: torch.Tensor, shape: tuple[int, int]) -> torch.Tensor:
    """Flat index ``[B]`` of the pixels holding continuous coordinates ``p [B, 2]``."""
    h, w = shape
    i = p[:, 0].floor().long().clamp(0, h - 1)
    j = p[:, 1].floor().long().clamp(0, w - 1)
    return i * w + j


def dataset_tensors(ds: ExpertDataset) -> dict[str, torch.Tensor]:
    """The fields, masks (bool) and labels of an ``ExpertDataset``; ``batch_input`` makes
    the inputs of some rows (masks stay a byte a pixel until then)."""
    return {
        "field": torch.as_tensor(ds.field, dtype=torch.float32),
        "goal": torch.as_tensor(ds.goal_mask, dtype=torch.bool),
        "obstacle": torch.as_tensor(ds.obstacle_mask, dtype=torch.bool),
        **push_labels(ds.grid, ds.start, ds.end),
    }


def batch_input(data: dict, rows: torch.Tensor) -> torch.Tensor:
    """Inputs ``[B, 3, H, W]`` of ``rows`` of ``dataset_tensors``."""
    f, g, o = data["field"][rows], data["goal"][rows], data["obstacle"][rows]
    return torch.stack([f, g.to(f.dtype), o.to(f.dtype)], 1)


def training_batch(data: dict, rows: torch.Tensor, g: torch.Generator | None = None) -> Tensors:
    """``(input, start, end, heading)`` of the pushes ``rows`` of ``dataset_tensors``, each
    rotated by a random angle drawn from ``g`` (``augment_angles``; none without ``g``)."""
    x, s, e, hd = (
        batch_input(data, rows),
        data["start"][rows],
        data["end"][rows],
        data["heading"][rows],
    )
    if g is None:
        return x, s, e, hd
    return rotate_batch(x, s, e, hd, augment_angles(s, e, x.shape[-2:], g))
