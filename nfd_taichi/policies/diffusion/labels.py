"""The policy's actions from expert pushes: each expert route as the control points of a
Bezier curve (the Curve planner's parameterisation), scaled to [-1, 1], and the rotations
that augment them.

An expert route is a polyline (start, at most two corners round an obstacle, end). Its
curve keeps the route's start and end and puts the interior control points where the curve,
at parameters proportional to arc length, is nearest the route in least squares: a
straight route gives evenly spaced control points on its chord, exactly.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from ...grid import Grid
from ...planning.trajectory import bernstein
from ..transporter.labels import augment_angles, rotate_inputs, rotate_points

if TYPE_CHECKING:
    from ...data.expert import ExpertDataset

FIT_POINTS = 33  # points along a route its curve is fitted to


def route_controls(vertices: np.ndarray, ctrl: int = 4) -> np.ndarray:
    """Control points ``[N, ctrl, 2]`` of the Bezier curves of routes ``[N, V, 2]`` (world
    coordinates, padded with their end point; module docstring)."""
    v = np.asarray(vertices, dtype=np.float64)
    u = np.linspace(0.0, 1.0, FIT_POINTS)
    basis = bernstein(ctrl - 1, u)  # [P, ctrl]
    out = np.empty((len(v), ctrl, 2))
    for n, route in enumerate(v):
        seg = np.diff(route, axis=0)
        lengths = np.hypot(seg[:, 0], seg[:, 1])
        cum = np.concatenate([[0.0], np.cumsum(lengths)])
        total = cum[-1]
        out[n, 0], out[n, -1] = route[0], route[-1]
        if total < 1e-9:
            out[n] = route[0]
            continue
        keep = np.concatenate([[True], lengths > 1e-12])  # the padding repeats the end
        pts = np.stack([np.interp(u * total, cum[keep], route[keep, k]) for k in (0, 1)], 1)
        if ctrl == 2:
            continue
        rhs = pts - basis[:, :1] * route[0] - basis[:, -1:] * route[-1]
        out[n, 1:-1] = np.linalg.lstsq(basis[:, 1:-1], rhs, rcond=None)[0]
    return out


def to_action(grid: Grid, xy: torch.Tensor) -> torch.Tensor:
    """World points ``[..., 2]`` as the policy's coordinates: pixels scaled to [-1, 1]."""
    h, w = grid.shape
    half = xy.new_tensor([h / 2, w / 2])
    return grid.world_to_pixel(xy) / half - 1


def from_action(grid: Grid, a: torch.Tensor) -> torch.Tensor:
    """The policy's coordinates ``[..., 2]`` as world points (inverse of ``to_action``)."""
    h, w = grid.shape
    half = a.new_tensor([h / 2, w / 2])
    return grid.pixel_to_world((a + 1) * half)


def dataset_tensors(ds: ExpertDataset, ctrl: int = 4) -> dict[str, torch.Tensor]:
    """The fields, masks (bool) and actions ``[N, ctrl, 2]`` of an ``ExpertDataset``, with
    each curve's largest distance (m) from its route (``fit_error``)."""
    controls = route_controls(ds.vertices, ctrl)
    return {
        "field": torch.as_tensor(ds.field, dtype=torch.float32),
        "goal": torch.as_tensor(ds.goal_mask, dtype=torch.bool),
        "obstacle": torch.as_tensor(ds.obstacle_mask, dtype=torch.bool),
        "action": to_action(ds.grid, torch.as_tensor(controls)).float(),
        "fit_error": torch.as_tensor(fit_errors(ds.vertices, controls)),
    }


def fit_errors(vertices: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """Largest distance ``[N]`` from the points along each route to its curve (sampled)."""
    ctrl = controls.shape[1]
    u = np.linspace(0.0, 1.0, 4 * FIT_POINTS)
    curve = bernstein(ctrl - 1, u) @ controls  # [N, P, 2]
    out = np.empty(len(vertices))
    for n, route in enumerate(np.asarray(vertices, dtype=np.float64)):
        seg = np.diff(route, axis=0)
        cum = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
        keep = np.concatenate([[True], np.diff(cum) > 1e-12])
        s = np.linspace(0.0, cum[-1], FIT_POINTS)
        pts = np.stack([np.interp(s, cum[keep], route[keep, k]) for k in (0, 1)], 1)
        out[n] = np.hypot(*(pts[:, None] - curve[n][None]).transpose(2, 0, 1)).min(1).max()
    return out


def training_batch(
    data: dict, rows: torch.Tensor, g: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(input [B, 3, H, W], action [B, ctrl, 2])`` of ``rows``, each turned by a random
    angle drawn from ``g`` about the image centre (the nearest right angle where the push's
    start or end would leave the image; none without ``g``)."""
    f, gm, o = data["field"][rows], data["goal"][rows], data["obstacle"][rows]
    x = torch.stack([f, gm.to(f.dtype), o.to(f.dtype)], 1)
    a = data["action"][rows]
    if g is None:
        return x, a
    h, w = x.shape[-2:]
    half = torch.tensor([h / 2, w / 2])
    pix = (a + 1) * half
    angle = augment_angles(pix[:, 0], pix[:, -1], (h, w), g)
    return rotate_inputs(x, angle), rotate_points(pix, angle, (h, w)) / half - 1
