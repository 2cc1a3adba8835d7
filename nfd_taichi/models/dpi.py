"""A DPI-Net-style particle dynamics model (Li et al. 2019, "Learning Particle Dynamics for
Manipulating Rigid Bodies, Deformable Objects, and Fluids"), the paper's particle baseline.

Particles are the objects' centres ``[B, K, 2]`` and ``blade_points`` points along the
pusher's long axis at the step's start pose. Relations join every object to each particle
within ``radius`` of it (the blade and other objects); the graph is rebuilt every step.

- Node encoding: the particle type (object / blade) and its displacement over the step (the
  blade's, zero for objects: the pushes are quasi-static, so an object has no velocity of
  its own between steps).
- Relation encoding: the offset and distance to the sender over the radius, the sender's
  type and displacement.
- ``steps`` rounds of message passing with residual node updates (the propagation of
  DPI-Net), then a decoder reads each object's displacement in units of ``scale`` metres.

Relations are the pairs within the radius (found densely, computed sparsely with
``index_add_``), in plain torch: with tens to a few hundred particles a step this is a few
small matrix products, and ``torch_geometric`` would add a dependency for one scatter. Relations beyond
the radius carry nothing, so the model is translation invariant and runs on any table.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

from ..grid import Grid
from .checkpoint import (
    load_weights,
    model_checkpoint,
    read_checkpoint,
    save_atomic,
    span_label,
    unpack_checkpoint,
)
from .oc import OCModel, render_area

CHECKPOINT_FORMAT = "nfd_taichi.DPIModel"
CHECKPOINT_VERSION = 1


@dataclass(frozen=True)
class DPIConfig:
    """Architecture: MLP width, message-passing rounds, relation radius (m), blade particles
    and the displacement unit (m) the decoder outputs in."""

    hidden: int = 64
    steps: int = 3
    radius: float = 0.03
    blade_points: int = 6
    scale: float = 0.01

    def __post_init__(self) -> None:
        if self.hidden < 1 or self.steps < 1 or self.blade_points < 2:
            raise ValueError(f"hidden, steps must be ≥ 1 and blade_points ≥ 2, got {self}")
        if not (self.radius > 0 and self.scale > 0):
            raise ValueError(f"radius and scale must be positive, got {self}")


def _mlp(n_in: int, hidden: int, n_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
        nn.Linear(hidden, n_out),
    )  # fmt: skip


class DPIModel(nn.Module):
    """Object positions and a pusher step in, object positions out (``step_particles``)."""

    def __init__(
        self,
        grid: Grid | None = None,
        config: DPIConfig | None = None,
        pusher_length: float = 0.05,
        pusher_thickness: float = 0.01,
    ) -> None:
        super().__init__()
        self.grid = Grid() if grid is None else grid
        self.config = DPIConfig() if config is None else config
        self.pusher_length = float(pusher_length)
        self.pusher_thickness = float(pusher_thickness)
        self.training_info: dict[str, Any] = {}
        self.checkpoint_steps = True  # see rollout_particles; off: 1.3x faster, more memory
        h = self.config.hidden
        self.node_encoder = _mlp(4, h, h)  # type one-hot (2), displacement (2)
        self.edge_encoder = _mlp(3 + 4, h, h)  # offset (2), distance, sender type and motion
        self.message = _mlp(3 * h, h, h)  # relation, receiver, sender
        self.update = _mlp(2 * h, h, h)  # receiver, summed messages
        self.decoder = _mlp(h, h, 2)

    @property
    def label(self) -> str:
        c = self.config
        return f"DPI {c.hidden}x{c.steps} r{c.radius * 100:g}cm" + span_label(self)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def blade_particles(self, poses: torch.Tensor) -> torch.Tensor:
        """Points ``[..., P, 2]`` along the blade's long axis at ``poses [..., 3]``."""
        u = torch.linspace(-0.5, 0.5, self.config.blade_points, dtype=poses.dtype,
                           device=poses.device) * self.pusher_length  # fmt: skip
        yaw = poses[..., 2:3]
        axis = torch.stack([-torch.sin(yaw), torch.cos(yaw)], -1)  # [..., 1, 2]
        return poses[..., None, :2] + u[:, None] * axis

    def step_particles(
        self, objects: torch.Tensor, poses_t: torch.Tensor, poses_t1: torch.Tensor
    ) -> torch.Tensor:
        """Object centres ``[B, K, 2]`` after the blade moves from ``poses_t`` to ``poses_t1``
        ``[B, 3]``; differentiable w.r.t. the objects and both poses."""
        if objects.dim() != 3 or objects.shape[-1] != 2:
            raise ValueError(f"objects must be [B, K, 2], got {tuple(objects.shape)}")
        b, k = objects.shape[:2]
        if poses_t.shape != (b, 3) or poses_t1.shape != (b, 3):
            raise ValueError(
                f"poses_t and poses_t1 must be [B, 3] with B = {b}, got "
                f"{tuple(poses_t.shape)}, {tuple(poses_t1.shape)}"
            )
        c = self.config
        blade = self.blade_particles(poses_t)  # [B, P, 2]
        motion = (self.blade_particles(poses_t1) - blade) / c.scale
        p = blade.shape[1]
        pos = torch.cat([objects, blade], 1)  # [B, N, 2]
        kind = torch.zeros(b, k + p, 2, dtype=objects.dtype, device=objects.device)
        kind[:, :k, 0], kind[:, k:, 1] = 1.0, 1.0
        moving = torch.cat([torch.zeros_like(objects), motion], 1)
        senders = torch.cat([kind, moving], -1)  # [B, N, 4]
        offset = (pos[:, None] - objects[:, :, None]) / c.radius  # [B, K, N, 2]
        dist2 = (offset**2).sum(-1)
        self_edge = torch.eye(k, k + p, dtype=torch.bool, device=objects.device)
        # the relations: (sample, receiver object, sender particle) within the radius
        bi, ri, si = torch.nonzero((dist2.detach() < 1.0) & ~self_edge, as_tuple=True)
        off = offset[bi, ri, si]
        # a pair at zero offset has no gradient of its distance: keep off the sqrt's pole
        dist = torch.sqrt(dist2[bi, ri, si].clamp_min(1e-12))[:, None]
        rel = self.edge_encoder(torch.cat([off, dist, senders[bi, si]], -1))  # [E, h]
        h = self.node_encoder(senders)  # [B, N, h]
        receiver_index = bi * k + ri  # into the objects flattened [B·K]
        sender_index = bi * (k + p) + si  # into all particles flattened [B·N]
        degree = torch.bincount(receiver_index, minlength=b * k).to(objects.dtype)[:, None]
        # the message's first layer on [relation, receiver, sender] is the sum of its three
        # column blocks applied apart: the node blocks once a node, not once a relation
        first, second, last = self.message[0], self.message[2], self.message[4]
        w_rel, w_receiver, w_sender = first.weight.split(c.hidden, 1)
        rel_in = nn.functional.linear(rel, w_rel, first.bias)
        relu = nn.functional.relu
        for _ in range(c.steps):
            to_receiver = nn.functional.linear(h[:, :k], w_receiver).reshape(b * k, -1)
            to_sender = nn.functional.linear(h, w_sender).reshape(b * (k + p), -1)
            x = to_sender.index_select(0, sender_index) + to_receiver.index_select(
                0, receiver_index
            )
            x = relu(nn.functional.linear(relu(x + rel_in), second.weight, second.bias))
            # the last layer is linear: sum a receiver's relations first, then apply it once
            summed = x.new_zeros(b * k, x.shape[-1]).index_add_(0, receiver_index, x)
            total = nn.functional.linear(summed, last.weight) + degree * last.bias
            obj = h[:, :k]
            obj = obj + self.update(torch.cat([obj, total.view(b, k, -1)], -1))
            h = torch.cat([obj, h[:, k:]], 1)
        # an object no particle reaches stays exactly where it is
        touched = (degree > 0).to(objects.dtype).view(b, k, 1)
        return objects + self.decoder(h[:, :k]) * c.scale * touched

    def transition_loss(self, data, idx: torch.Tensor) -> torch.Tensor:
        """The training loss on rows ``idx`` of ``training.data.Transitions`` with object
        positions: the mean squared displacement error in units of ``config.scale``."""
        if data.o_t is None:
            raise ValueError("a particle model trains on transitions with object positions")
        pred = self.step_particles(data.o_t[idx], data.x_t[idx], data.x_t1[idx])
        return (((pred - data.o_t1[idx]) / self.config.scale) ** 2).mean()

    def rollout_particles(self, objects: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
        """Object centres ``[B, T, K, 2]`` after each step along ``poses [B, T+1, 3]``.

        Under autograd each step is checkpointed: the backward recomputes a step's relations
        instead of keeping all of them: bitwise the same gradient, one step's graph held
        instead of a whole push's, for one more forward pass a step (the compute benchmark
        measures the time and peak memory of both)."""
        if poses.dim() != 3 or poses.shape[1] < 2:
            raise ValueError(f"poses must be [B, T+1, 3] with T >= 1, got {tuple(poses.shape)}")
        out, o = [], objects
        for t in range(poses.shape[1] - 1):
            if self.checkpoint_steps and torch.is_grad_enabled():
                o = checkpoint(self.step_particles, o, poses[:, t], poses[:, t + 1],
                               use_reentrant=False)  # fmt: skip
            else:
                o = self.step_particles(o, poses[:, t], poses[:, t + 1])
            out.append(o)
        return torch.stack(out, 1)

    def flops_per_prediction(self, objects: int) -> int:
        """FLOPs (``torch.utils.flop_counter``) of one step with ``objects`` objects packed
        as a square lattice of 1 cm spacing (a settled pile of 1 cm cubes) with the blade
        at its side: the relations the radius gives a pile."""
        from torch.utils.flop_counter import FlopCounterMode

        n = int(np.ceil(np.sqrt(objects)))
        ij = np.stack(np.divmod(np.arange(objects), n), -1).astype(np.float32) * 0.01
        o = torch.tensor(self.grid.center) + torch.from_numpy(ij)[None]
        pose = torch.tensor([[self.grid.center[0] - 0.01, self.grid.center[1] + n * 0.005, 0.0]])
        with torch.no_grad(), FlopCounterMode(display=False) as counter:
            self.step_particles(o, pose, pose)
        return int(counter.get_total_flops())

    # -- checkpoints ---------------------------------------------------------------------
    def checkpoint_dict(self) -> dict[str, Any]:
        pusher = {"length": self.pusher_length, "thickness": self.pusher_thickness}
        return model_checkpoint(
            self, CHECKPOINT_FORMAT, CHECKPOINT_VERSION, asdict(self.config), pusher
        )

    def save(self, path: str | os.PathLike, extra: dict[str, Any] | None = None) -> None:
        """Write the checkpoint atomically."""
        save_atomic({**self.checkpoint_dict(), **(extra or {})}, path)

    @classmethod
    def from_checkpoint(cls, ckpt: dict[str, Any], grid: Grid | None = None) -> DPIModel:
        """Build a model from ``checkpoint_dict()`` output (any ``grid``: relations are
        local, so the weights run on any table)."""
        ck_grid, config, pusher, state, training = unpack_checkpoint(
            ckpt, CHECKPOINT_FORMAT, CHECKPOINT_VERSION, "DPIModel"
        )
        try:
            config = DPIConfig(**config)
        except TypeError as e:
            raise ValueError(f"DPIModel checkpoint has another architecture: {e}") from e
        model = cls(grid or ck_grid, config, pusher["length"], pusher["thickness"])
        model.training_info = training
        return load_weights(model, state, "DPIModel")

    @classmethod
    def load(cls, path: str | os.PathLike, grid: Grid | None = None) -> DPIModel:
        return cls.from_checkpoint(read_checkpoint(path), grid).eval()


class DPIFieldModel(OCModel):
    """A trained ``DPIModel`` behind the field interface the planners score, as OC is: the
    observed objects (``observe``) rolled out by the learned particle dynamics instead of
    the carry rule and rendered back into density fields, so the same search, budget and
    cost plan through it. ``differentiable``: render each object's box-filtered footprint
    (``oc.render_area``), continuous in the predicted centres, so Adam's gradient flows
    through the GNN to the poses (``dpi-opt``); else the camera's point-sampled footprint
    (``dpi-rs``). The observed yaws are kept: the particle model predicts centres only."""

    def __init__(self, dpi: DPIModel, grid: Grid | None = None,
                 differentiable: bool = False) -> None:  # fmt: skip
        grid = dpi.grid if grid is None else grid
        super().__init__(grid, dpi.pusher_length, dpi.pusher_thickness)
        self.dpi = dpi
        self.differentiable = bool(differentiable)
        self.training_info = dict(dpi.training_info)  # its waypoint spacing, for the planner

    @property
    def label(self) -> str:  # type: ignore[override]
        return self.dpi.label

    def carry(self, poses: torch.Tensor) -> torch.Tensor:
        """The observed centres ``[B, T, K, 2]`` after each step of ``poses [B, T+1, 3]``,
        as the particle model predicts them (float32, its weights' dtype)."""
        if self._xy is None:
            raise ValueError("DPIFieldModel has no objects: call observe(field, poses, radius)")
        return self.move_objects(self._xy[None].to(poses.device), poses)

    def move_objects(self, xy: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
        """Centres ``[B, T, K, 2]`` after each step of ``poses [B, T+1, 3]`` from ``xy [B or
        1, K, 2]``, as the particle model predicts them (float32, its weights' dtype)."""
        dtype = next(self.dpi.parameters()).dtype
        xy = xy.to(poses.device, dtype).expand(poses.shape[0], -1, -1)
        return self.dpi.rollout_particles(xy, poses.to(dtype))

    def render_objects(self, xy: torch.Tensor, yaw: torch.Tensor | None = None) -> torch.Tensor:
        if self.differentiable:
            side = self.size if self.shape == "square" else self.size * math.sqrt(math.pi) / 2
            return render_area(xy, self.grid, side)
        return super().render_objects(xy.double(), yaw)


__all__ = ["CHECKPOINT_FORMAT", "DPIConfig", "DPIFieldModel", "DPIModel"]
