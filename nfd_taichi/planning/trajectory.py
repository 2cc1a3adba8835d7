"""Pusher trajectories as curves over planar control points, batched over samples.

A curve with ``M`` control points ``P [..., M, 2]`` is sampled at ``T`` fixed parameters
``u_0..u_{T-1}`` in [0, 1]; the basis matrix ``B [T, M]`` is computed once, so the waypoints
are a matrix product ``B @ P`` and gradients reach the control points through it. The yaw of
each waypoint is the direction of the curve's tangent (``B' @ P``), so the blade stays
perpendicular to its motion. A straight push is the degree-1 Bezier curve (start, end).

Bezier curves use the Bernstein basis; clamped B-splines (open uniform knots) take their basis
from ``scipy.interpolate.BSpline``. A clamped B-spline with ``M = degree + 1`` is the Bezier
curve of that degree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.interpolate import BSpline
from scipy.special import comb

# Waypoint spacing of the training pushes when a dataset/model does not record it (metres).
DEFAULT_SPACING = 0.015


@dataclass(frozen=True)
class CurveBasis:
    """Precomputed basis of a curve family sampled at fixed parameters.

    ``position[t, m]`` and ``velocity[t, m]`` are the basis functions and their derivatives
    (with respect to u) at ``u[t]``; both are ``[T, M]``.
    """

    kind: str
    degree: int
    u: torch.Tensor
    position: torch.Tensor
    velocity: torch.Tensor

    @property
    def num_ctrl(self) -> int:
        return self.position.shape[1]

    @property
    def num_points(self) -> int:
        return self.position.shape[0]

    def to(
        self, dtype: torch.dtype | None = None, device: torch.device | str | None = None
    ) -> CurveBasis:
        """This basis in ``dtype`` and on ``device`` (each unchanged where None)."""
        move = lambda t: t.to(device=device, dtype=dtype)  # noqa: E731
        return CurveBasis(
            self.kind, self.degree, move(self.u), move(self.position), move(self.velocity)
        )

    def _check_ctrl(self, ctrl: torch.Tensor) -> None:
        if (
            not torch.is_tensor(ctrl)
            or ctrl.dim() < 2
            or tuple(ctrl.shape[-2:]) != (self.num_ctrl, 2)
        ):
            shape = tuple(ctrl.shape) if torch.is_tensor(ctrl) else type(ctrl).__name__
            raise ValueError(
                f"control points must be a tensor [..., {self.num_ctrl}, 2], got {shape}"
            )

    def points(self, ctrl: torch.Tensor) -> torch.Tensor:
        """Waypoint positions ``[..., T, 2]`` of control points ``[..., M, 2]``."""
        self._check_ctrl(ctrl)
        return self.position.to(ctrl) @ ctrl

    def tangents(self, ctrl: torch.Tensor) -> torch.Tensor:
        """Curve derivatives ``dC/du`` ``[..., T, 2]`` at the waypoints."""
        self._check_ctrl(ctrl)
        return self.velocity.to(ctrl) @ ctrl

    def poses(self, ctrl: torch.Tensor) -> torch.Tensor:
        """Waypoint poses ``[..., T, 3]`` (x, y, yaw), yaw along the tangent."""
        return torch.cat([self.points(ctrl), tangent_yaw(self.tangents(ctrl))[..., None]], dim=-1)


def tangent_yaw(tangent: torch.Tensor) -> torch.Tensor:
    """``atan2(ty, tx)`` of tangents ``[..., 2]``; a zero tangent gives yaw 0 with zero gradient
    (plain atan2 has a NaN gradient at the origin)."""
    tx, ty = tangent[..., 0], tangent[..., 1]
    degenerate = (tx.abs() + ty.abs()) < 1e-12
    return torch.atan2(
        torch.where(degenerate, torch.zeros_like(ty), ty),
        torch.where(degenerate, torch.ones_like(tx), tx),
    )


def _check_counts(degree: int, num_points: int) -> None:
    if int(degree) != degree or degree < 1:
        raise ValueError(f"curve degree must be an integer >= 1, got {degree}")
    if int(num_points) != num_points or num_points < 2:
        raise ValueError(f"a trajectory needs at least 2 waypoints, got {num_points}")


def bernstein(degree: int, u: np.ndarray) -> np.ndarray:
    """Bernstein polynomials ``[len(u), degree + 1]`` of the given degree at ``u``."""
    i = np.arange(degree + 1)
    u = np.asarray(u, dtype=np.float64)[:, None]
    return comb(degree, i) * u**i * (1.0 - u) ** (degree - i)


def bezier_basis(degree: int, num_points: int, dtype: torch.dtype = torch.float32) -> CurveBasis:
    """Bezier basis of ``degree`` (``degree + 1`` control points) at ``num_points`` uniform u."""
    _check_counts(degree, num_points)
    u = np.linspace(0.0, 1.0, num_points)
    pos = bernstein(degree, u)
    # d/du B_{i,n} = n (B_{i-1,n-1} - B_{i,n-1})
    lower = bernstein(degree - 1, u)
    vel = degree * (np.pad(lower, ((0, 0), (1, 0))) - np.pad(lower, ((0, 0), (0, 1))))
    as_t = lambda a: torch.as_tensor(a, dtype=dtype)  # noqa: E731
    return CurveBasis("bezier", int(degree), as_t(u), as_t(pos), as_t(vel))


def clamped_knots(num_ctrl: int, degree: int) -> np.ndarray:
    """Open uniform knot vector on [0, 1]: ends repeated ``degree + 1`` times."""
    inner = np.linspace(0.0, 1.0, num_ctrl - degree + 1)
    return np.concatenate([np.zeros(degree), inner, np.ones(degree)])


def bspline_basis(
    num_ctrl: int, degree: int, num_points: int, dtype: torch.dtype = torch.float32
) -> CurveBasis:
    """Clamped B-spline basis (``num_ctrl`` control points) at ``num_points`` uniform u."""
    _check_counts(degree, num_points)
    if int(num_ctrl) != num_ctrl or num_ctrl < degree + 1:
        raise ValueError(
            f"a degree-{degree} B-spline needs at least {degree + 1} control points, got {num_ctrl}"
        )
    knots = clamped_knots(num_ctrl, degree)
    u = np.linspace(0.0, 1.0, num_points)
    pos = np.empty((num_points, num_ctrl))
    vel = np.empty((num_points, num_ctrl))
    for m in range(num_ctrl):
        spline = BSpline(knots, np.eye(num_ctrl)[m], degree, extrapolate=True)
        pos[:, m] = spline(u)
        vel[:, m] = spline.derivative()(u)
    as_t = lambda a: torch.as_tensor(a, dtype=dtype)  # noqa: E731
    return CurveBasis("bspline", int(degree), as_t(u), as_t(pos), as_t(vel))


def path_length(points: torch.Tensor) -> torch.Tensor:
    """Polyline length ``[...]`` of waypoints ``[..., T, 2]``."""
    return (points[..., 1:, :] - points[..., :-1, :]).norm(dim=-1).sum(-1)


def waypoint_spacing(points: torch.Tensor) -> torch.Tensor:
    """Distances ``[..., T-1]`` between consecutive waypoints ``[..., T, 2]``."""
    return (points[..., 1:, :] - points[..., :-1, :]).norm(dim=-1)


def num_waypoints(max_length: float, spacing: float = DEFAULT_SPACING) -> int:
    """Waypoints (including the start) so that a push of ``max_length`` is spaced ≤ ``spacing``."""
    if not (max_length > 0 and spacing > 0):
        raise ValueError(f"push length and spacing must be positive, got {max_length}, {spacing}")
    return int(math.ceil(max_length / spacing - 1e-9)) + 1


def straight_push(start: torch.Tensor, end: torch.Tensor, num_points: int) -> torch.Tensor:
    """Poses ``[..., T, 3]`` of a straight push from ``start`` to ``end`` (each ``[..., 2]``)."""
    basis = bezier_basis(1, num_points, start.dtype)
    return basis.poses(torch.stack([start, end], dim=-2))
