"""Pile tasks (gather / split / spread, each optionally with obstacles) behind one cost interface.

A :class:`Task` turns predicted fields and rendered pusher fields into the planning objective
of the paper's Eq. 2–3 (pixel units, see ``nfd_taichi.costs``)::

    J = ℓ_task(s_T) + α3 Σ_{i=1..T} ⟨O, s_i⟩ + α4 Σ_{i=0..T} ⟨O, r(x_i)⟩

with ``ℓ_task`` = ``gather_cost`` (one goal), ``split_cost`` (several goals balanced by Voronoi
cell) or ``spread_cost`` (uniform over a coarse grid). It also gives the evaluation metrics:
``eval_cost`` (the paper's ⟨EDF(G), s⟩, or the spread cost for spread) and ``success`` from
object positions (``nfd_taichi.metrics``).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np
import torch

from .. import metrics
from ..fields import costs
from ..grid import Grid
from ..scene import TASKS, check_goal


@dataclass(frozen=True)
class Weights:
    """Cost weights α1..α4 (paper: 1, 2, 1, 2) and the spread grid."""

    alpha1: float = 1.0
    alpha2: float = 2.0
    alpha3: float = 1.0
    alpha4: float = 2.0
    spread_cells: tuple[int, int] = (4, 4)
    # Plan against goal zones shrunk by this much (m) on every side: success counts object
    # centres, and mass in the zone's outer band may belong to an object whose centre is
    # outside, so the planner aims mass at least one object size (1 cm cubes) inside.
    goal_inset: float = 0.01
    # Score s_T against the start's mass: mass the model creates is charged at
    # ``created_mass_price`` and mass it loses at ``lost_mass_price``, so that neither can
    # look like progress (a model that does not conserve mass otherwise buys pushes that
    # invent mass in the goal, and mass that vanishes at the workspace edge, where the model
    # never saw objects leave, lowers the cost).
    conserve_mass: bool = True
    # With obstacles, measure the planning distance to the goal around them (geodesic) rather
    # than straight through: mass held behind an obstacle then costs what it takes to get it
    # round, so pushes that free it pay off. Evaluation keeps the paper's Euclidean EDF.
    geodesic: bool = True
    # A value of the pushes still needed, added to ℓ_task: each unit of mass costs
    # ``value_weight`` × the reach in pixels × ⌈its planning distance / value_reach⌉, so a
    # single push already prefers to leave less mass more than one more push away (gather
    # and split; 0: off, the paper's objective). ``value_reach``: one push's reach (m), the
    # longest push of the shipped planner. ``value_free``: pushes not charged (1: only the
    # pushes still needed after the next, so mass one push from the goal costs nothing more
    # and the term is silent wherever one push can finish the task).
    value_weight: float = 0.0
    value_reach: float = 0.24
    value_free: float = 0.0
    # Mass within ``side_band`` (m) of a workspace side, outside the inset goals, costs
    # ``side_weight`` more a unit for gather and split (pixels; 0: off) and
    # ``spread_side_weight`` for spread (the spread cost's units). The field ends at the
    # sides and the model never saw an object cross one, so it predicts mass pushed at a
    # side to stop there, where real objects slide on beyond it, out of every later field.
    side_weight: float = 0.0
    spread_side_weight: float = 0.1
    side_band: float = 0.01

    def __post_init__(self) -> None:
        if not (self.value_weight >= 0 and self.value_reach > 0 and self.value_free >= 0):
            raise ValueError(
                "Weights need value_weight >= 0, value_reach > 0 and value_free >= 0, got "
                f"{self.value_weight}, {self.value_reach} and {self.value_free}"
            )
        if not (self.side_weight >= 0 and self.spread_side_weight >= 0 and self.side_band > 0):
            raise ValueError(
                "Weights need side_weight >= 0, spread_side_weight >= 0 and side_band > 0 m, "
                f"got {self.side_weight}, {self.spread_side_weight} and {self.side_band}"
            )

    @staticmethod
    def side_field(kind: str) -> str:
        """The name of the side term's weight a task of ``kind`` reads."""
        return "spread_side_weight" if kind == "spread" else "side_weight"

    def side_weight_for(self, kind: str) -> float:
        """The side term's weight a unit of mass for a task of ``kind``."""
        return getattr(self, self.side_field(kind))


def _as_mask(mask, grid: Grid, name: str) -> torch.Tensor:
    m = torch.as_tensor(np.asarray(mask), dtype=torch.bool)
    grid.check_field(m, name)
    return m


@dataclass
class Task:
    """One planning/evaluation objective on ``grid``.

    ``goals``: list of ``{"center": (x, y), "half_size": (hx, hy)}`` (metres) — exactly one for
    gather, at least two for split, none for spread. ``obstacle_mask``: bool ``[H, W]`` or None.
    """

    kind: str
    grid: Grid
    goals: list[dict] = field(default_factory=list)
    obstacle_mask: torch.Tensor | None = None
    weights: Weights = field(default_factory=Weights)

    def __post_init__(self) -> None:
        if self.kind not in TASKS:
            raise ValueError(f"unknown task {self.kind!r}: expected one of {TASKS}")
        need = {"gather": "exactly 1", "split": "at least 2", "spread": "no"}[self.kind]
        n = len(self.goals)
        if (
            (self.kind == "gather" and n != 1)
            or (self.kind == "split" and n < 2)
            or (self.kind == "spread" and n != 0)
        ):
            raise ValueError(f"task {self.kind!r} needs {need} goal zones, got {n}")
        self.goals = [check_goal(g, self.grid) for g in self.goals]
        if self.goals:
            self.goal_masks = torch.stack(
                [self.grid.box_mask(g["center"], g["half_size"]) for g in self.goals]
            )
            inset = self.weights.goal_inset
            self.plan_goal_masks = torch.stack(
                [
                    self.grid.box_mask(g["center"], [max(h - inset, 0.0) for h in g["half_size"]])
                    for g in self.goals
                ]
            )
            # a zone too small to shrink keeps its own mask
            small = ~self.plan_goal_masks.flatten(1).any(1)
            self.plan_goal_masks[small] = self.goal_masks[small]
        else:
            self.goal_masks = torch.zeros((0, *self.grid.shape), dtype=torch.bool)
            self.plan_goal_masks = self.goal_masks
        if self.obstacle_mask is not None:
            self.obstacle_mask = _as_mask(self.obstacle_mask, self.grid, "obstacle_mask")
            if not self.obstacle_mask.any():
                self.obstacle_mask = None
        # the planning distance field (pixels), None: the Euclidean EDF of the inset goals
        self.plan_distance = None
        if self.goals and self.obstacle_mask is not None and self.weights.geodesic:
            self.plan_distance = costs.goal_geodesic_pixels(
                self.plan_goal_masks, self.obstacle_mask, self.grid
            )
        # the distance ℓ_task charges (pixels), computed once: the geodesic one, else the EDF
        # of the inset goals
        self._task_distance = self.plan_distance
        self._seed_cache = None
        if self.goals and self._task_distance is None:
            self._task_distance = costs.goal_distance_pixels(
                self.plan_goal_masks, self.grid, torch.float64
            )[0]
        # pixels × pushes still needed per unit of mass (None: no value term)
        self._value_map = None
        if self.weights.value_weight > 0:
            if not self.goals:
                raise ValueError(f"value_weight needs goal zones; task {self.kind!r} has none")
            reach = self.weights.value_reach / self.grid.resolution
            pushes = torch.ceil(self._task_distance / reach - 1e-9) - self.weights.value_free
            self._value_map = reach * pushes.clamp(min=0)
        # pixels charged per unit of mass near a side (None: no side term)
        self._side_map = None
        side = self.weights.side_weight_for(self.kind)
        if side > 0:
            centres = torch.stack(self.grid.pixel_centers(torch.float64), -1)
            band = ~self.grid.contains(centres, self.weights.side_band)
            if self.goals:
                band = band & ~self.plan_goal_masks.any(0)
            self._side_map = side * band.to(torch.float64)
        self._created_price = self._largest_decrease()

    @classmethod
    def from_info(cls, kind: str, info: dict, grid: Grid, weights: Weights | None = None) -> Task:
        """The task of a ``PileEnv`` episode from its ``info`` (goals, obstacle mask)."""
        return cls(
            kind, grid, list(info.get("goals", [])), info.get("obstacle_mask"), weights or Weights()
        )

    def to(self, device: torch.device | str) -> Task:
        """This task with its masks and distance fields on ``device``."""
        out = copy.copy(self)
        for name in (
            "goal_masks",
            "plan_goal_masks",
            "obstacle_mask",
            "plan_distance",
            "_task_distance",
            "_value_map",
            "_side_map",
        ):
            if getattr(self, name) is not None:
                setattr(out, name, getattr(self, name).to(device))
        if self.goals:  # computed here, on the CPU, where the distance kernels run
            out._seed_cache = tuple(t.to(device) for t in self._seed_distance())
        return out

    @property
    def has_obstacles(self) -> bool:
        return self.obstacle_mask is not None

    @property
    def goal_mask(self) -> torch.Tensor:
        """Union of the goal zones, bool ``[H, W]``."""
        return self.goal_masks.any(0)

    # ---- objective -----------------------------------------------------------------------

    def terminal_cost(self, s: torch.Tensor) -> torch.Tensor:
        """ℓ_task of fields ``[..., H, W]`` → ``[...]``, against the inset planning goals."""
        w = self.weights
        if self.kind == "gather":
            cost = costs.gather_cost(
                s, self.plan_goal_masks[0], self.grid, w.alpha1, w.alpha2, self._task_distance
            )
        elif self.kind == "split":
            cost = costs.split_cost(
                s, self.plan_goal_masks, self.grid, w.alpha1, w.alpha2, distance=self._task_distance
            )
        else:
            cost = costs.spread_cost(s, self.grid, w.spread_cells)
        if self._value_map is not None:
            cost = cost + w.value_weight * (s * self._value_map.to(s.dtype)).sum((-2, -1))
        if self._side_map is not None:
            cost = cost + (s * self._side_map.to(s.dtype)).sum((-2, -1))
        return cost

    def plan_cost(
        self,
        fields: torch.Tensor,
        pusher_fields: torch.Tensor | None,
        s0: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Eq. 2 of predicted fields ``[B, T, H, W]`` and pusher fields ``[B, T+1, H, W]`` → ``[B]``.

        With ``s0`` (the observed start field) and ``weights.conserve_mass``, the task term
        adds ``created_mass_price(s0) · (Σs_T − Σs0)`` where the model created mass and
        ``lost_mass_price(s0) · (Σs0 − Σs_T)`` where it lost mass (a mass-conserving model's
        planner passes no ``s0``: nothing to charge)."""
        state = pusher = None
        if self.obstacle_mask is not None:
            o = self.obstacle_mask.to(fields.dtype)
            state = costs.obstacle_cost(fields, o).sum(1)
            if pusher_fields is not None:
                pusher = costs.obstacle_cost(pusher_fields, o).sum(1)
        return self.plan_cost_of(fields[:, -1], state, pusher, s0)

    def plan_cost_of(
        self,
        s_T: torch.Tensor,
        state_overlap: torch.Tensor | None,
        pusher_overlap: torch.Tensor | None,
        s0: torch.Tensor | None = None,
        lost_price: float | None = None,
    ) -> torch.Tensor:
        """Eq. 2 from its parts: the last fields ``[B, H, W]``, ``Σ_i ⟨O, s_i⟩`` and
        ``Σ_i ⟨O, r(x_i)⟩`` ``[B]`` (None: no obstacle term), as ``plan_cost`` (which
        computes the parts from whole fields) and planners on cropped rollouts compute them.
        ``lost_price``: ``lost_mass_price(s0)`` if the caller has it (it depends on s0 only)."""
        lost_cost = 0.0
        if s0 is not None and self.weights.conserve_mass:
            change = s_T.sum((-2, -1)) - s0.sum().to(s_T.dtype)
            price = self.lost_mass_price(s0) if lost_price is None else lost_price
            lost_cost = price * (-change).clamp(min=0)
            lost_cost = lost_cost + self.created_mass_price() * change.clamp(min=0)
        cost = self.terminal_cost(s_T) + lost_cost
        if state_overlap is not None:
            cost = cost + self.weights.alpha3 * state_overlap
        if pusher_overlap is not None:
            cost = cost + self.weights.alpha4 * pusher_overlap
        return cost

    def still_cost(self, s: torch.Tensor, steps: int) -> float:
        """Eq. 2 of one observed field ``[H, W]`` standing still for ``steps`` steps (no
        pusher, no mass balancing: a real field invents no mass): the field before a push
        (what a push must improve on) and the one after it (what the push achieved)."""
        with torch.no_grad():
            s = s.to(torch.float32)
            frames = s[None, None].expand(1, int(steps), *s.shape)
            return float(self.plan_cost(frames, None)[0])

    def created_mass_price(self) -> float:
        """The largest decrease of ℓ_task one unit of mass can bring anywhere on the grid
        (≥ 0; α2 for gather: a unit inside the goal): charged per unit of mass a prediction
        creates, so that no created mass lowers the cost wherever the model puts it."""
        return self._created_price

    def _largest_decrease(self) -> float:
        """``created_mass_price``, computed once: the task term is linear in ``s`` for gather
        and split; spread's is taken at an empty field, where adding mass helps most."""
        with torch.enable_grad():
            s = torch.zeros(self.grid.shape, dtype=torch.float64, requires_grad=True)
            (grad,) = torch.autograd.grad(self.terminal_cost(s[None]).sum(), s)
        return max(-float(grad.min()), 0.0)

    def lost_mass_price(self, s0: torch.Tensor) -> float:
        """The largest marginal task cost ∂ℓ_task/∂s over the pixels holding mass in ``s0``
        (≥ 0): charged per unit of mass a prediction loses, so that no loss of mass can look
        like progress (for gather, α1 × the EDF of the farthest mass). About 1 ms at 64²."""
        with torch.enable_grad():
            s = s0.detach().to(torch.float64).clamp(min=0).requires_grad_(True)
            (grad,) = torch.autograd.grad(self.terminal_cost(s[None]).sum(), s)
        held = s0.detach() > 1e-3
        return max(float(grad[held].max()), 0.0) if bool(held.any()) else 0.0

    def pusher_overlap(self, pusher_fields: torch.Tensor) -> torch.Tensor:
        """⟨O, r(x_i)⟩ summed over waypoints ``[B, T+1, H, W]`` → ``[B]`` (0 without obstacles)."""
        if self.obstacle_mask is None:
            return pusher_fields.new_zeros(pusher_fields.shape[0])
        o = self.obstacle_mask.to(pusher_fields.dtype)
        return costs.obstacle_cost(pusher_fields, o).sum(1)

    def seed_weights(self, s: torch.Tensor) -> torch.Tensor:
        """Where mass still has to move, ``[H, W]``: mass × (1 + EDF) outside the inset goals
        (none inside them) for gather/split, the mass itself for spread. Planners draw pushes here."""
        s = s.detach().clamp(min=0)
        if self.kind == "spread":
            return s
        edf, inside = self._seed_distance()
        w = s * (1.0 + edf.to(s.dtype)) * (1.0 - inside.to(s.dtype))
        return w if float(w.sum()) > 1e-6 else s

    def movable_mass(self, s: torch.Tensor) -> torch.Tensor:
        """The mass of fields ``[..., H, W]`` where ``seed_weights`` is positive (mass still
        outside the goals; all of it where none is left outside), each field on its own."""
        s = s.detach()
        if self.kind == "spread":
            return s * (s > 0)
        edf, inside = self._seed_distance()
        held = s.clamp(min=0) * (1.0 + edf.to(s.dtype)) * (1.0 - inside.to(s.dtype))
        outside = s * (held > 0)
        empty = held.sum((-2, -1), keepdim=True) <= 1e-6
        return torch.where(empty, s * (s > 0), outside)

    def _seed_distance(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(distance in pixels, inside)`` of the inset goals that ``seed_weights`` uses,
        computed once (float64)."""
        if self._seed_cache is None:
            self._seed_cache = costs.goal_distance_pixels(
                self.plan_goal_masks, self.grid, torch.float64, self.plan_distance
            )
        return self._seed_cache

    # ---- evaluation ----------------------------------------------------------------------

    def eval_cost(self, s: torch.Tensor) -> torch.Tensor:
        """The paper's ℓ_eval = ⟨EDF(G), s⟩ (gather, split) or the spread cost, ``[...]``."""
        if self.kind == "spread":
            return costs.spread_cost(s, self.grid, self.weights.spread_cells)
        return costs.gather_cost(s, self.goal_mask, self.grid, 1.0, 0.0)

    def success(self, object_xy: np.ndarray) -> float:
        """``metrics.success`` of object centres ``[K, 2]`` for this task."""
        return metrics.success(
            self.kind, object_xy, self.goals, self.grid, self.weights.spread_cells
        )
