"""The object-centric analytic baseline (OC) behind the field dynamics model interface.

OC is the non-learned model of Suh & Tedrake 2020 ("The Surprising Effectiveness of Linear
Models for Visual Foresight in Object Pile Manipulation"), the "Object-centric (OC)" row of
the NFD paper's rollout table (Table 2: RS, cost 0.1265, success 0.459), which describes it
as "a non-learning method ... that approximates the particle pushing dynamics with an
analytical model" and groups it with the particle-based methods, which read the true
particle positions in simulation.

Reading of the model (Suh & Tedrake treat every occupied pixel as a particle; here, as the
NFD paper's particle-based rows, the particles are the true object centres):

- a straight push sweeps the blade over a rectangle; every particle in it is carried along
  with the blade and left at the blade's front edge, keeping its position along the blade;
  every other particle stays where it is. There is no particle-particle interaction:
  particles carried by the blade do not push others, do not spread sideways, and may end up
  on top of each other;
- the prediction is the particles rendered back into a density field.

Here the rule is applied at every step of the pusher's pose sequence ``[B, T+1, 3]`` (the
poses the NFD planners roll out), so that a multi-step push carries what it meets on the
way: for the step from pose ``a`` to pose ``b``, in the frame of the blade at ``b`` (normal
``n`` along its yaw, ``t`` along its length; ``L``, ``T`` blade length and thickness, ``r``
an object's footprint radius, ``d = max(0, (b - a)·n)`` the step's travel), an object whose
centre has lateral offset ``|u| ≤ L/2 + r`` and normal offset ``v ∈ [-(d + T/2 + r),
T/2 + r)`` (the rectangle swept by the blade, grown by the footprint radius) moves along
``n`` to ``v = T/2 + r``: touching the front face. Blade turns between waypoints (curved
pushes) are treated as the straight step into ``b``'s frame; the OC planner pushes straight.

Rendering (``object_render``): the segmentation camera's sample points over each footprint
for the hard model, the box-filtered footprint for the soft one.

Gradients: the carried positions follow the blade, but which objects are carried is a step
function of the poses and the rendered coverage is piecewise constant in the object
positions, so the hard rollout's gradient w.r.t. the poses is zero almost everywhere: the
paper plans OC by random shooting (``oc-rs``). The soft OC (``carry_softness``, for Adam:
``oc-opt``, an extension beyond the paper) weights the swept rectangle's lateral and back
edges by sigmoids over ``SOFT_CARRY`` = 2 mm, shifts an object by a softplus of its distance
behind the front face (so nothing is pulled backwards), and renders each object's
box-filtered footprint (``render_area``: the axis-aligned square of its area, yaw dropped),
which is continuous and piecewise linear in the centres; its field is not the camera's
pixel for pixel, only in mass and to within the footprint's blur and turn.

``OCModel`` exposes the interface the planners score models through (``render``,
``rollout``, ``step``, ``drift``, ``grid``, the pusher shape) on fields, with the object
positions set per observation by ``observe``; ``rollout`` starts from those objects and so
accepts only the observed field as its start (a chained rollout from a predicted field has
no objects to start from: one push a plan).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..fields.rasterize import default_softness, render_pusher
from ..grid import Grid
from .object_render import CAMERA_SAMPLE, OVERLAPS, SHAPES, SUPERSAMPLE, render_area, render_objects

# the soft OC's carry edges (m): a fifth of a 1 cm cube
SOFT_CARRY = 0.002


def carry_step(
    xy: torch.Tensor,
    pose_a: torch.Tensor,
    pose_b: torch.Tensor,
    length: float,
    thickness: float,
    radius: float,
) -> torch.Tensor:
    """Object centres ``[B, K, 2]`` after the blade moves from ``pose_a`` to ``pose_b``
    ``[B, 3]``: those inside the swept rectangle (grown by ``radius``) moved along the
    blade's normal to touch its front face at ``pose_b``, the rest unchanged (module
    docstring)."""
    yaw = pose_b[:, 2]
    n = torch.stack([yaw.cos(), yaw.sin()], -1)[:, None]  # [B, 1, 2]
    t = torch.stack([-yaw.sin(), yaw.cos()], -1)[:, None]
    rel = xy - pose_b[:, None, :2]
    v, u = (rel * n).sum(-1), (rel * t).sum(-1)  # [B, K]
    travel = ((pose_b[:, :2] - pose_a[:, :2]) * n[:, 0]).sum(-1).clamp(min=0)[:, None]
    front = thickness / 2 + radius
    inside = (u.abs() <= length / 2 + radius) & (v >= -(travel + front)) & (v < front)
    shift = torch.where(inside, front - v, torch.zeros_like(v))
    return xy + shift[..., None] * n


def carry(
    xy: torch.Tensor, poses: torch.Tensor, length: float, thickness: float, radius: float
) -> torch.Tensor:
    """Object centres ``[B, T, K, 2]`` after each step of ``poses [B, T+1, 3]`` from ``xy
    [B or 1, K, 2]`` (``carry_step`` applied step by step)."""
    xy = xy.to(poses.dtype).expand(poses.shape[0], *xy.shape[-2:])
    out = []
    for k in range(poses.shape[1] - 1):
        xy = carry_step(xy, poses[:, k], poses[:, k + 1], length, thickness, radius)
        out.append(xy)
    return torch.stack(out, 1)


def soft_carry_step(
    xy: torch.Tensor,
    pose_a: torch.Tensor,
    pose_b: torch.Tensor,
    length: float,
    thickness: float,
    radius: float,
    softness: float,
) -> torch.Tensor:
    """``carry_step`` with its edges softened over ``softness`` metres: the swept
    rectangle's lateral and back sides are sigmoid weights, and the shift to the front face
    ``softness · softplus((front − v) / softness)`` (never backwards; the hard shift where
    the object lies well behind the front face). Differentiable in the poses and centres."""
    yaw = pose_b[:, 2]
    n = torch.stack([yaw.cos(), yaw.sin()], -1)[:, None]
    t = torch.stack([-yaw.sin(), yaw.cos()], -1)[:, None]
    rel = xy - pose_b[:, None, :2]
    v, u = (rel * n).sum(-1), (rel * t).sum(-1)
    travel = ((pose_b[:, :2] - pose_a[:, :2]) * n[:, 0]).sum(-1).clamp(min=0)[:, None]
    front, half, tau = thickness / 2 + radius, length / 2 + radius, float(softness)
    weight = (
        torch.sigmoid((half + u) / tau)
        * torch.sigmoid((half - u) / tau)
        * torch.sigmoid((v + travel + front) / tau)
    )
    shift = weight * tau * F.softplus((front - v) / tau)
    return xy + shift[..., None] * n


def soft_carry(
    xy: torch.Tensor,
    poses: torch.Tensor,
    length: float,
    thickness: float,
    radius: float,
    softness: float,
) -> torch.Tensor:
    """``carry`` with ``soft_carry_step``: centres ``[B, T, K, 2]``."""
    xy = xy.to(poses.dtype).expand(poses.shape[0], *xy.shape[-2:])
    out = []
    for k in range(poses.shape[1] - 1):
        xy = soft_carry_step(xy, poses[:, k], poses[:, k + 1], length, thickness, radius, softness)
        out.append(xy)
    return torch.stack(out, 1)


class OCModel(nn.Module):
    """The OC analytic model (module docstring) behind the field dynamics interface.

    ``observe(field, object_poses, object_radius)`` sets the objects of the observation the
    next plan starts from; ``rollout``/``step`` then predict fields from that observed field
    only. ``shape`` and ``size`` give the footprint ``render_objects`` draws (cubes:
    "square" of the cube's edge). No parameters: the planners run it on the CPU.

    ``carry_softness`` (m; None: the hard model) makes it the soft OC: ``soft_carry`` and
    ``render_area`` (the footprint as the axis-aligned square of its area), differentiable
    in the poses for Adam (``oc-opt``), in the poses' dtype."""

    def __init__(
        self,
        grid: Grid | None = None,
        pusher_length: float = 0.05,
        pusher_thickness: float = 0.01,
        waypoint_spacing: float | None = None,
        supersample: int = SUPERSAMPLE,
        carry_softness: float | None = None,
    ) -> None:
        super().__init__()
        self.grid = Grid() if grid is None else grid
        if carry_softness is not None and not (
            carry_softness > 0 and math.isfinite(carry_softness)
        ):
            raise ValueError(f"carry_softness must be None or positive, got {carry_softness}")
        self.carry_softness = None if carry_softness is None else float(carry_softness)
        if not (pusher_length > 0 and pusher_thickness > 0):
            raise ValueError(
                f"pusher length and thickness must be positive, got {pusher_length}, "
                f"{pusher_thickness}"
            )
        self.pusher_length = float(pusher_length)
        self.pusher_thickness = float(pusher_thickness)
        self.softness = default_softness(self.grid)
        self.supersample = int(supersample)
        # the planner's waypoint spacing is checked against this (config.model_spacing)
        self.training_info = (
            {} if waypoint_spacing is None else {"waypoint_spacing": float(waypoint_spacing)}
        )
        self._field: torch.Tensor | None = None
        self._xy: torch.Tensor | None = None
        self._yaw: torch.Tensor | None = None
        self.radius = 0.0
        self.shape, self.size = "square", 0.0

    label = "OC (analytic)"

    # -- the observation ------------------------------------------------------------------
    def observe(
        self,
        field: np.ndarray | torch.Tensor,
        object_poses: np.ndarray | torch.Tensor,
        object_radius: float,
        objects: str = "cubes",
    ) -> OCModel:
        """Set the observed field ``[H, W]`` and the true object poses ``[K, 3]`` (x, y, yaw)
        with their footprint radius (m) that rollouts start from; ``objects`` the env's kind
        (cubes: squares of edge ``radius·√2``; others: discs of the footprint radius)."""
        f = torch.as_tensor(np.asarray(field), dtype=torch.float32)
        self.grid.check_field(f, "field")
        poses = torch.as_tensor(np.asarray(object_poses), dtype=torch.float64).reshape(-1, 3)
        if not torch.isfinite(poses).all():
            raise ValueError("object poses contain NaN or inf")
        self._field, self._xy, self._yaw = f, poses[:, :2], poses[:, 2]
        return self.use_footprint(object_radius, objects)

    def use_footprint(self, object_radius: float, objects: str = "cubes") -> OCModel:
        """Carry and render objects of footprint radius ``object_radius`` (m) of the env's
        kind ``objects`` (cubes: squares of edge ``radius·√2``; others: discs of that radius)."""
        if not (object_radius > 0 and math.isfinite(object_radius)):
            raise ValueError(f"object_radius must be positive and finite, got {object_radius}")
        self.radius = float(object_radius)
        if objects == "cubes":
            self.shape, self.size = "square", self.radius * math.sqrt(2)
        else:
            self.shape, self.size = "disc", 2 * self.radius
        return self

    def _start(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The observed objects' centres ``[1, K, 2]`` and yaws ``[1, K]`` (float64);
        ``ValueError`` unless every start field of ``s [B, H, W]`` is the observed one."""
        if self._xy is None:
            raise ValueError("OCModel has no objects: call observe(field, object_poses, radius)")
        if s.dim() != 3:
            raise ValueError(f"s0 must be [B, H, W], got shape {tuple(s.shape)}")
        self.grid.check_field(s, "s0")
        if not bool((s == self._field.to(s.device, s.dtype)).all()):
            raise ValueError(
                "OCModel predicts from the observed objects only: the start field must be the "
                "observed one (no rollouts chained from a predicted field)"
            )
        return self._xy[None].to(s.device), self._yaw[None].to(s.device)

    # -- poses -> fields ------------------------------------------------------------------
    def render(self, poses: torch.Tensor) -> torch.Tensor:
        """The pusher rendered at ``poses [..., 3]`` on this model's grid, ``[..., H, W]``
        (the rasterizer NFD renders it with, for the planners' blade terms)."""
        return render_pusher(
            poses, self.grid, self.pusher_length, self.pusher_thickness, self.softness
        )

    def render_objects(self, xy: torch.Tensor, yaw: torch.Tensor | None = None) -> torch.Tensor:
        """The observed kind of objects at ``xy [..., K, 2]`` as a density field (``sum``;
        the soft model: ``render_area`` of the square of the footprint's area)."""
        if self.carry_softness is not None:
            side = self.size if self.shape == "square" else self.size * math.sqrt(math.pi) / 2
            return render_area(xy, self.grid, side)
        return render_objects(xy, self.grid, yaw, self.size, self.shape, "sum", self.supersample)

    def carry(self, poses: torch.Tensor) -> torch.Tensor:
        """The observed objects' centres ``[B, T, K, 2]`` (float64) after each step of
        ``poses [B, T+1, 3]``."""
        if self._xy is None:
            raise ValueError("OCModel has no objects: call observe(field, object_poses, radius)")
        return self.move_objects(self._xy[None].to(poses.device), poses)

    def move_objects(self, xy: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
        """Centres ``[B, T, K, 2]`` after each step of ``poses [B, T+1, 3]`` from the centres
        ``xy [B or 1, K, 2]`` (objects of ``use_footprint``'s radius; float64 for the hard
        model): the model's prediction without the field around it."""
        if self.radius <= 0:
            raise ValueError("OCModel has no object footprint: call observe or use_footprint")
        if self.carry_softness is not None:
            return soft_carry(
                xy.to(poses.dtype),
                poses,
                self.pusher_length,
                self.pusher_thickness,
                self.radius,
                self.carry_softness,
            )
        return carry(xy, poses.double(), self.pusher_length, self.pusher_thickness, self.radius)

    def rollout(
        self,
        s0: torch.Tensor,
        poses: torch.Tensor,
        crop: int | None = None,
        crop_margin: int = 0,
        pusher: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Every predicted field ``[B, T, H, W]`` along ``poses [B, T+1, 3]`` from the observed
        field ``s0 [B, H, W]`` (each row the observed one): the carried objects rendered
        after each step, in ``s0``'s dtype. ``crop`` is not supported (the whole field is
        exact and cheap); ``pusher`` is accepted for the interface and unused. The hard
        model's frames carry no gradient; the soft model's are differentiable in ``poses``."""
        if crop is not None:
            raise ValueError("OCModel rolls out whole fields: plan it with crop=None")
        _, yaw = self._start(s0)  # float64: see render_objects
        if poses.dim() != 3 or poses.shape[0] != s0.shape[0] or poses.shape[2] != 3:
            raise ValueError(
                f"poses must be [B, T+1, 3] with B = {s0.shape[0]}, got {tuple(poses.shape)}"
            )
        if poses.shape[1] < 2:
            raise ValueError(f"poses needs at least 2 waypoints (T >= 1), got {poses.shape[1]}")
        xy = self.carry(poses)
        frames = [self.render_objects(xy[:, t], yaw) for t in range(xy.shape[1])]
        return torch.stack(frames, 1).to(s0.dtype)

    def step(self, s: torch.Tensor, poses_t: torch.Tensor, poses_t1: torch.Tensor) -> torch.Tensor:
        """One prediction ``[B, H, W]`` from the observed field ``s [B, H, W]``: the step from
        ``poses_t`` to ``poses_t1`` ``[B, 3]``."""
        if poses_t.shape != (s.shape[0], 3) or poses_t1.shape != (s.shape[0], 3):
            raise ValueError(
                f"poses_t and poses_t1 must be [B, 3] with B = {s.shape[0]}, got "
                f"{tuple(poses_t.shape)}, {tuple(poses_t1.shape)}"
            )
        return self.rollout(s, torch.stack([poses_t, poses_t1], 1))[:, 0]

    def drift(self, s0: torch.Tensor, steps: int) -> torch.Tensor:
        """Zero ``[B, steps, H, W]``: nothing moves without contact in OC."""
        if s0.dim() != 3:
            raise ValueError(f"s0 must be [B, H, W], got shape {tuple(s0.shape)}")
        if int(steps) != steps or steps < 1:
            raise ValueError(f"steps must be a positive integer, got {steps}")
        return s0.new_zeros(s0.shape[0], int(steps), *s0.shape[-2:])


__all__ = [
    "CAMERA_SAMPLE",
    "OVERLAPS",
    "SHAPES",
    "SOFT_CARRY",
    "SUPERSAMPLE",
    "OCModel",
    "carry",
    "carry_step",
    "render_area",
    "render_objects",
    "soft_carry",
    "soft_carry_step",
]
