"""The NFD dynamics model: a shallow fully convolutional U-Net over density fields.

Input channels ``[s_t, r(x_t), r(x_{t+1})]`` (field and the rendered pusher before and after
the step), and with ``obstacle_input`` the obstacle mask as a fourth; output ``s_{t+1}``. Two output heads are available (``head``):

- ``"absolute"``: ``s_{t+1} = σ(z)``;
- ``"gated"`` (a residual form): ``s_{t+1} = (1 - g)·s_t + g·c`` with ``g = σ(z_g)``,
  ``c = σ(z_c)``; a convex combination of values in [0, 1], so the output stays in the field's
  range exactly, and "leave this pixel unchanged" is the easy ``g → 0``;
- ``"transport"`` (mass-conserving): the net predicts where each pixel's mass goes, a shift
  ``max_shift·tanh(z)`` pixels a pixel, and ``fields.transport`` moves the mass there
  (bilinear splatting, a Taichi kernel). The total mass of every prediction equals the
  input's to float rounding, mass never appears where none was within ``max_shift``, and
  pixels marked ``blocked`` (an obstacle, a rollout window's unwritten margin) neither send
  nor receive mass; where mass converges the density may exceed 1, unless ``spill_steps``
  rounds of ``fields.transport.spill_overflow`` hand the excess to neighbours with room
  (the capacity bound, mass-conserving too).

With ``L`` widths the net has ``L - 1`` 2× max-pool levels. A ``stem`` of ``k`` runs the
whole U-Net at ``1/k`` resolution (space-to-depth in, depth-to-space out: the ``k × k`` block
of each input pixel becomes channels), which cuts the work at full resolution, where a plain
U-Net spends most of it. ``skip="concat"`` joins encoder and decoder features by
concatenation and a double convolution (the classic U-Net); ``skip="add"`` projects the
coarser features by a 1×1 convolution before upsampling, adds them and applies one
convolution (a fraction of the work). The net is exactly translation equivariant for shifts
by multiples of ``alignment = stem · 2^(L-1)`` pixels (away from the zero-padded border);
inputs whose sides are not a multiple of it are padded and cropped back.

The settings live in ``nfd_config``, the output heads in ``nfd_heads`` and the cropped
rollouts (``rollout_windows``) in ``nfd_windows``.
"""

from __future__ import annotations

import copy
import os
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from ..fields.rasterize import default_softness, render_pusher
from ..grid import Grid
from .checkpoint import DEFAULT_CHECKPOINT, read_checkpoint, save_atomic, span_label
from .nfd_config import HEADS, SKIPS, ModelConfig
from .nfd_heads import apply_head, head_channels, init_head
from .nfd_windows import WindowedRollout, check_crop, crop_windows, rollout_windows

CHECKPOINT_FORMAT = "nfd_taichi.NFDModel"
CHECKPOINT_VERSION = 1


def _double_conv(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, padding=1),
        nn.ReLU(inplace=True),
        nn.Conv2d(c_out, c_out, 3, padding=1),
        nn.ReLU(inplace=True),
    )


def _conv(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1), nn.ReLU(inplace=True))


class NFDModel(nn.Module):
    """Shallow U-Net field dynamics ``f(s_t, r(x_t), r(x_{t+1})) -> s_{t+1}``.

    ``grid`` and the pusher shape fix how ``step``/``rollout`` render poses; ``forward`` itself
    is fully convolutional and runs on fields of any size.
    """

    def __init__(
        self,
        grid: Grid | None = None,
        config: ModelConfig | None = None,
        pusher_length: float = 0.05,
        pusher_thickness: float = 0.01,
        softness: float | None = None,
    ) -> None:
        super().__init__()
        self.grid = Grid() if grid is None else grid
        self.config = ModelConfig() if config is None else config
        if not (pusher_length > 0 and pusher_thickness > 0):
            raise ValueError(
                f"pusher length and thickness must be positive, got {pusher_length}, {pusher_thickness}"
            )
        self.pusher_length = float(pusher_length)
        self.pusher_thickness = float(pusher_thickness)
        self.softness = default_softness(self.grid) if softness is None else float(softness)
        self.training_info: dict[str, Any] = {}
        c, k2 = self.config.channels, self.config.stem**2
        self.levels = len(c) - 1  # pooling levels
        # named enc0.., mid, ..dec0 and created in this order (the weights' names and the
        # seeded initialisation do not depend on the depth's code path)
        for k in range(self.levels):
            setattr(self, f"enc{k}", _double_conv(self.inputs * k2 if k == 0 else c[k - 1], c[k]))
        self.mid = _double_conv(c[-2], c[-1])
        for k in reversed(range(self.levels)):
            if self.config.skip == "concat":
                setattr(self, f"dec{k}", _double_conv(c[k + 1] + c[k], c[k]))
            else:
                setattr(self, f"up{k}", nn.Conv2d(c[k + 1], c[k], 1))
                setattr(self, f"dec{k}", _conv(c[k], c[k]))
        self.out = nn.Conv2d(c[0], head_channels(self.config) * k2, 1)
        init_head(self.out, self.config)
        # channels-last convolutions run ~2x faster on CPU at these widths (measured, 1 thread)
        self.to(memory_format=torch.channels_last)

    # -- the network ---------------------------------------------------------------------
    def forward(
        self,
        s: torch.Tensor,
        r_t: torch.Tensor,
        r_t1: torch.Tensor,
        blocked: torch.Tensor | None = None,
        obstacle: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Predicted ``s_{t+1}`` ``[B, H, W]`` from three ``[B, H, W]`` fields (in [0, 1] for
        the absolute and gated heads); ``blocked`` ``[H, W]`` / ``[B, H, W]``: pixels the
        transport head moves no mass into or out of (the other heads ignore it);
        ``obstacle`` (same shapes; None: none): the mask a model with ``obstacle_input``
        sees (the others ignore it)."""
        if s.dim() != 3 or r_t.shape != s.shape or r_t1.shape != s.shape:
            raise ValueError(
                "forward expects s, r_t, r_t1 all [B, H, W] of one shape, got "
                f"{tuple(s.shape)}, {tuple(r_t.shape)}, {tuple(r_t1.shape)}"
            )
        h, w = s.shape[-2:]
        padded, z = self.output_maps(s, r_t, r_t1, obstacle)
        return apply_head(self.config, padded, z, blocked, h, w)

    def output_maps(
        self,
        s: torch.Tensor,
        r_t: torch.Tensor,
        r_t1: torch.Tensor,
        obstacle: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The convolutional part of ``forward``: the field padded to the alignment
        ``[B, hp, wp]`` and the output convolution's maps ``[B, heads·k², hp/k, wp/k]``,
        which the head turns into ``s_{t+1}`` (the planner benchmark times it alone)."""
        k, n = self.config.stem, self.inputs
        h, w = s.shape[-2:]
        inputs = [s, r_t, r_t1]
        if n == 4:
            o = s.new_zeros(()) if obstacle is None else obstacle.to(s.dtype)
            inputs.append(o.expand_as(s))
        ph, pw = (-h) % self.alignment, (-w) % self.alignment
        if ph or pw:
            inputs = [F.pad(f, (0, pw, 0, ph)) for f in inputs]
            s = inputs[0]
        b, hp, wp = s.shape

        # space-to-depth into channels-last memory: channel (i·k + j)·n + c for sub-pixel
        # (i, j) of input c. The inputs are interleaved first, then each k × k block moved
        # (two contiguous copies: faster, forward and backward, than one strided stack)
        x = torch.stack(inputs, -1).view(b, hp // k, k, wp // k, k, n)
        x = x.transpose(2, 3).reshape(b, hp // k, wp // k, n * k * k).permute(0, 3, 1, 2)
        skips = []
        for level in range(self.levels):
            x = getattr(self, f"enc{level}")(x if level == 0 else F.max_pool2d(x, 2))
            skips.append(x)
        d = self.mid(F.max_pool2d(x, 2))
        for level in reversed(range(self.levels)):
            if self.config.skip == "concat":
                up = F.interpolate(d, scale_factor=2.0, mode="nearest")
                d = getattr(self, f"dec{level}")(torch.cat([up, skips[level]], 1))
            else:
                up = F.interpolate(getattr(self, f"up{level}")(d), scale_factor=2.0, mode="nearest")
                d = getattr(self, f"dec{level}")(skips[level] + up)
        return s, self.out(d)

    @property
    def label(self) -> str:
        """The architecture in a few characters, for tables: ``NFD 8/16 stem2 add``, and the
        recorded steps one prediction spans where more than one (``stride2``)."""
        c = self.config
        text = "NFD " + "/".join(map(str, c.channels))
        if c.stem > 1:
            text += f" stem{c.stem}"
        if c.skip != "concat":
            text += f" {c.skip}"
        text += "" if c.head == "gated" else f" {c.head}"
        text += f" spill{c.spill_steps}" if c.head == "transport" and c.spill_steps else ""
        text += " stay-gate" if c.head == "transport" and c.stay_gate else ""
        text += " obstacles" if c.obstacle_input else ""
        return text + span_label(self)

    @property
    def inputs(self) -> int:
        """Input channels: field, blade before, blade after (and the obstacle mask)."""
        return 4 if self.config.obstacle_input else 3

    @property
    def sees_obstacles(self) -> bool:
        """Whether the net takes the obstacle mask as an input."""
        return self.config.obstacle_input

    @property
    def takes_obstacle(self) -> bool:
        """Whether rollouts use the obstacle mask (``blocked``): as walls (the transport head)
        or as an input (``sees_obstacles``); callers hand it over only then."""
        return self.sees_obstacles or self.conserves_mass

    @property
    def conserves_mass(self) -> bool:
        """Whether every prediction keeps the field's total mass (the transport head)."""
        return self.config.head == "transport"

    @property
    def alignment(self) -> int:
        """Shifts (pixels) by which the net is exactly translation equivariant."""
        return self.config.stem * 2**self.levels

    def receptive_radius(self) -> int:
        """A bound (pixels) on how far from an output pixel the inputs that affect it lie:
        each 3×3 convolution at scale ``k`` adds ``k``, each pooling, upsampling and the stem
        add one block of their scale."""
        stem, radius = self.config.stem, self.config.stem - 1
        convs_up = 2 if self.config.skip == "concat" else 1
        for k in range(self.levels):
            radius += 2 * stem * 2**k + stem * 2**k  # two convolutions, then the pooling
        radius += 2 * stem * 2**self.levels  # the bottleneck
        for k in reversed(range(self.levels)):
            radius += stem * 2**k + convs_up * stem * 2**k  # upsampling, then convolutions
        return radius

    def on_grid(self, grid: Grid) -> NFDModel:
        """This model on another workspace ``grid`` of its resolution: the same weights
        (shared, not copied), rendering and rolling out on ``grid``. The net is fully
        convolutional, so a model trained on one table runs zero-shot on a larger one;
        ``ValueError`` for another pixel size (the net learnt motions in pixels) or a side
        that is not a multiple of ``alignment`` (rollout windows tile the field in steps of
        it)."""
        if grid == self.grid:
            return self
        if not grid.same_resolution(self.grid):
            raise ValueError(
                f"the model was trained on {self.grid.resolution * 1000:g} mm pixels, the grid "
                f"{grid} has {grid.resolution * 1000:g} mm ones: run it on a grid of its "
                f"resolution (Grid.rect(size_x, size_y, {self.grid.resolution:g}))"
            )
        h, w = grid.shape
        a = self.alignment
        if h % a or w % a:
            raise ValueError(
                f"the model runs on fields whose sides are multiples of its alignment {a} "
                f"pixels ({self.levels} pooling levels after a stem of {self.config.stem}), "
                f"got {h}×{w} ({grid.size_x:g} × {grid.size_y:g} m)"
            )
        other = copy.copy(self)  # shares the parameters and submodules
        other.grid = grid
        return other

    # -- poses -> fields -----------------------------------------------------------------
    def render(self, poses: torch.Tensor) -> torch.Tensor:
        """The pusher rendered at ``poses [..., 3]`` on this model's grid, ``[..., H, W]``."""
        return render_pusher(
            poses, self.grid, self.pusher_length, self.pusher_thickness, self.softness
        )

    def _check_state(self, s: torch.Tensor, name: str) -> None:
        if s.dim() != 3:
            raise ValueError(f"{name} must be [B, H, W], got shape {tuple(s.shape)}")
        self.grid.check_field(s, name)

    def step(
        self,
        s: torch.Tensor,
        poses_t: torch.Tensor,
        poses_t1: torch.Tensor,
        blocked: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """One prediction ``[B, H, W]``: render ``poses_t``, ``poses_t1`` ``[B, 3]`` and apply;
        ``blocked`` (``[H, W]`` / ``[B, H, W]``): the obstacle mask, walls for the transport
        head and the input of a model that sees obstacles."""
        self._check_state(s, "s")
        if poses_t.shape != (s.shape[0], 3) or poses_t1.shape != (s.shape[0], 3):
            raise ValueError(
                f"poses_t and poses_t1 must be [B, 3] with B = {s.shape[0]}, got "
                f"{tuple(poses_t.shape)}, {tuple(poses_t1.shape)}"
            )
        r = self.render(torch.stack([poses_t, poses_t1], 1).to(s.dtype))
        return self(s, r[:, 0], r[:, 1], blocked, blocked)

    def rollout(
        self,
        s0: torch.Tensor,
        poses: torch.Tensor,
        crop: int | None = None,
        crop_margin: int = 0,
        pusher: torch.Tensor | None = None,
        blocked: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Every predicted field ``[B, T, H, W]`` along ``poses [B, T+1, 3]`` from ``s0 [B, H, W]``.

        Predictions are fed back; the result is differentiable w.r.t. ``poses`` and ``s0``.
        ``pusher``: ``render(poses)`` if the caller has it already (planners score it too);
        cropped rollouts render the blade into each window themselves. ``blocked [H, W]``
        (an obstacle mask; or ``[B, H, W]``): pixels the transport head moves no mass into or
        out of, and the mask a model that ``sees_obstacles`` takes as input.

        With ``crop``, each step runs the net on a ``crop × crop`` window around the pusher
        (centred between its two poses, snapped to ``alignment``, kept inside the field) and
        writes back the window less ``crop_margin`` pixels on every side that is not the
        field's border; the rest of the field stays as it was (a push changes the field near
        the blade only). Where the written region lies ``receptive_radius()`` inside the
        window this equals the full-field step up to float rounding.
        """
        self._check_state(s0, "s0")
        if poses.dim() != 3 or poses.shape[0] != s0.shape[0] or poses.shape[2] != 3:
            raise ValueError(
                f"poses must be [B, T+1, 3] with B = {s0.shape[0]}, got {tuple(poses.shape)}"
            )
        if poses.shape[1] < 2:
            raise ValueError(f"poses needs at least 2 waypoints (T >= 1), got {poses.shape[1]}")
        if crop is not None:
            check_crop(self.alignment, crop, crop_margin)
            if crop < min(self.grid.shape):
                return self.rollout_windows(s0, poses, crop, crop_margin, blocked).frames(s0)
        r = self.render(poses.to(s0.dtype)) if pusher is None else pusher  # [B, T+1, H, W]
        if r.shape != (*poses.shape[:2], *s0.shape[-2:]):
            raise ValueError(f"pusher must be [B, T+1, H, W] = render(poses), got {tuple(r.shape)}")
        # unbind once: indexing r[:, t] per step would make every step's backward write a
        # zero tensor of all T+1 frames
        frames, s, out = r.unbind(1), s0, []
        for t in range(poses.shape[1] - 1):
            s = self(s, frames[t], frames[t + 1], blocked, blocked)
            out.append(s)
        return torch.stack(out, 1)

    def crop_windows(self, poses: torch.Tensor, crop: int) -> torch.Tensor:
        """Window origins ``[B, T, 2]`` (pixel ``(i, j)``, long) of a cropped rollout."""
        return crop_windows(self, poses, crop)

    def rollout_windows(
        self,
        s0: torch.Tensor,
        poses: torch.Tensor,
        crop: int,
        crop_margin: int = 0,
        blocked: torch.Tensor | None = None,
    ) -> WindowedRollout:
        """The cropped rollout of ``rollout(s0, poses, crop, crop_margin, blocked=blocked)``
        kept in its windows: the last field, and what each step wrote where, so that planners
        score the frames and the blade without a whole-field tensor a step (see
        ``WindowedRollout``)."""
        self._check_state(s0, "s0")
        return rollout_windows(self, s0, poses, crop, crop_margin, blocked)

    def drift(
        self, s0: torch.Tensor, steps: int, blocked: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The change ``[B, steps, H, W]`` the model predicts with no pusher in the field:
        ``ŝ_t − s0`` rolled out from ``s0 [B, H, W]`` with empty pusher fields.

        In reality nothing moves without contact, so this is the model's own drift (blurring
        and mass creep that accumulate over a rollout); planners subtract it from rollouts.
        """
        self._check_state(s0, "s0")
        if int(steps) != steps or steps < 1:
            raise ValueError(f"steps must be a positive integer, got {steps}")
        empty = torch.zeros_like(s0)
        s, out = s0, []
        for _ in range(int(steps)):
            s = self(s, empty, empty, blocked, blocked)
            out.append(s - s0)
        return torch.stack(out, 1)

    # -- cost accounting -----------------------------------------------------------------
    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def flops_per_prediction(self, grid: Grid | None = None) -> int:
        """FLOPs (``torch.utils.flop_counter``: 2 per multiply-add) of one forward, batch 1."""
        from torch.utils.flop_counter import FlopCounterMode

        g = self.grid if grid is None else grid
        p = next(self.parameters())
        z = torch.zeros(1, *g.shape, dtype=p.dtype, device=p.device)
        counter = FlopCounterMode(display=False)
        with torch.no_grad(), counter:
            self(z, z, z)
        return int(counter.get_total_flops())

    # -- checkpoints ---------------------------------------------------------------------
    def checkpoint_dict(self) -> dict[str, Any]:
        """Everything ``load`` needs: weights, model config, grid, pusher and training info."""
        return {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "config": self.config.to_dict(),
            "grid": self.grid.to_dict(),
            "pusher": {
                "length": self.pusher_length,
                "thickness": self.pusher_thickness,
                "softness": self.softness,
            },
            "training": dict(self.training_info),
            "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
        }

    def save(self, path: str | os.PathLike, extra: dict[str, Any] | None = None) -> None:
        """Write the checkpoint atomically (temp file in the same folder, then ``os.replace``)."""
        ckpt = self.checkpoint_dict()
        if extra:
            ckpt.update(extra)
        save_atomic(ckpt, path)

    @classmethod
    def from_checkpoint(cls, ckpt: dict[str, Any], grid: Grid | None = None) -> NFDModel:
        """Build a model from ``checkpoint_dict()`` output; ``grid`` must match if given."""
        if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
            raise ValueError("not an NFDModel checkpoint (missing or wrong 'format' entry)")
        if ckpt.get("version") != CHECKPOINT_VERSION:
            raise ValueError(
                f"NFDModel checkpoint version {ckpt.get('version')!r}, this code reads {CHECKPOINT_VERSION}"
            )
        try:
            ck_grid = Grid.from_dict(ckpt["grid"])
            config = ModelConfig.from_dict(ckpt["config"])
            pusher = ckpt["pusher"]
            state = ckpt["state_dict"]
        except (KeyError, TypeError) as e:
            raise ValueError(f"NFDModel checkpoint is missing an entry: {e}") from e
        if grid is not None and grid != ck_grid:
            raise ValueError(
                f"checkpoint was trained for {ck_grid}, not for the requested {grid}; "
                "train a model for this grid"
            )
        model = cls(ck_grid, config, pusher["length"], pusher["thickness"], pusher["softness"])
        try:
            model.load_state_dict(state)
        except RuntimeError as e:
            raise ValueError(f"NFDModel checkpoint weights do not fit the model: {e}") from e
        model.training_info = dict(ckpt.get("training", {}))
        return model

    @classmethod
    def load(cls, path: str | os.PathLike, grid: Grid | None = None) -> NFDModel:
        """Load a checkpoint; a damaged file or one made for another ``grid`` → ``ValueError``."""
        return cls.from_checkpoint(read_checkpoint(path), grid).eval()

    @classmethod
    def pretrained(cls, grid: Grid | None = None) -> NFDModel:
        """The default model shipped in ``nfd_taichi/checkpoints/nfd_transport.pt`` (eval mode)."""
        if not DEFAULT_CHECKPOINT.exists():
            raise ValueError(f"the shipped checkpoint {DEFAULT_CHECKPOINT} is missing")
        return cls.load(DEFAULT_CHECKPOINT, grid)


__all__ = ["NFDModel", "ModelConfig", "WindowedRollout", "CHECKPOINT_FORMAT", "HEADS", "SKIPS"]
