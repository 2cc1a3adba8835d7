"""Planner choice and budget (``PlannerConfig``), and the config that fits a model's
training pushes (``config_for_model``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from .trajectory import DEFAULT_SPACING, CurveBasis, bezier_basis

# the planners that search through the learned model (``plan_push``)
PLANNERS = ("rs", "opt", "curve")
SAMPLERS = ("mass", "uniform")
# planners that run that search through another dynamics model, built per observation by
# ``nfd_taichi.policies`` (the OC analytic model on the true object positions; oc-opt through
# its soft form): name -> the search of ``PLANNERS`` they run
MODEL_SEARCHES = {"oc-rs": "rs", "oc-opt": "opt"}
# planners other than the learned model's search (``nfd_taichi.policies``): the same loop,
# push shape and seeds; the learned policies imitate the expert's pushes
# (``policy_checkpoint``): a Transporter net, and a diffusion policy over the push's curve
LEARNED_POLICIES = ("transporter", "diffusion")
POLICIES = ("expert", *LEARNED_POLICIES, *MODEL_SEARCHES)
ALL_PLANNERS = PLANNERS + POLICIES
# what replaces some of the search's random draws: nothing, or a learned policy's proposals
INITS = ("none", *LEARNED_POLICIES)


def search_of(planner: str) -> str | None:
    """The search of ``PLANNERS`` that planner ``planner`` runs (itself for rs/opt/curve,
    ``MODEL_SEARCHES`` for a planner through another model), None for one without a search
    (the scripted expert): the budget of the ones with a search names their runs."""
    if planner in PLANNERS:
        return planner
    return MODEL_SEARCHES.get(planner)


@dataclass(frozen=True)
class PlannerConfig:
    """Planner choice and budget. Lengths in metres; ``lr`` is Adam's step in metres. A
    policy (``POLICIES``) reads the push shape (waypoints, lengths, edge margin) and ignores
    the search budget.

    Defaults (the decisions and their measured effect: ``docs/design.md``): the paper's
    budget — 256 draws (forward only for rs), every one refined for 10 Adam steps by opt and
    curve — with every step rolled out on a 32-pixel window around the blade. 17 waypoints
    (16 steps) over 12-24 cm keep the waypoint spacing at 0.75-1.5 cm, inside the training
    pushes' range. A second group of short pushes (``short_points``) competes by the same
    cost with half the budget.
    """

    planner: str = "opt"
    samples: int = 256
    refine: int = 256
    iters: int = 10
    lr: float = 0.01
    num_points: int = 17
    min_length: float = 0.12
    max_length: float = 0.24
    degree: int = 3
    chunk: int = 256
    seed: int = 0
    # subtract the model's no-pusher drift (``NFDModel.drift``) from every rollout: the model
    # changes the field a little even where nothing is touched, which would otherwise
    # outweigh the effect of pushing a few stragglers
    drift_correction: bool = True
    # roll each step out on a crop × crop window around the blade (pixels; None: the whole
    # field), writing back all but crop_margin pixels at its inner sides
    # (``NFDModel.rollout``); outside the windows the field stays as observed, so the
    # model's drift there is gone and drift_correction applies to full-field rollouts only
    crop: int | None = 32
    crop_margin: int = 4
    # waypoints of the short-push group (0: off): samples // 2 draws, refine // 2 refined,
    # the same spacing; nudges for objects just outside a goal
    short_points: int = 6
    # how far (m) waypoints stay inside the workspace sides (None: half the blade length, as
    # the training pushes' centres); 8 mm lets a blade held parallel to a side get behind
    # objects lying against it
    edge_margin: float | None = 0.008
    # pushes planned jointly through the chained rollouts, the first executed (1: the
    # paper's one-push planner); refine // horizon sequences are refined, so an Adam step
    # rolls out as many pushes as with one
    horizon: int = 1
    # weight of the task cost after each push before the last in a sequence's objective
    horizon_weight: float = 0.0
    # draws a sequence for each later push (None: samples // the sequences refined, the
    # one-push budget's count)
    horizon_draws: int | None = None
    # where the draws start: "mass" behind mass still to move, aimed at the goal
    # (``sampling.initial_controls``); "uniform" anywhere in the workspace, any direction
    # and length in range (the paper's random shooting)
    sampler: str = "mass"
    # a learned policy: its ``init_proposals`` pushes (the Transporter's best, the diffusion
    # policy's draws) replace as many of the search's random draws (each group's own count
    # unchanged; ``sampling.seeded``); "none": draws only. Policies ignore it.
    init: str = "none"
    init_proposals: int = 16
    # the learned policy's checkpoint for a learned planner or init (``policies.learned``);
    # None: the shipped one of that policy
    policy_checkpoint: str | None = None
    # stay (push nothing, ``Plan.stay``) when the best push found is predicted to lower the
    # plan cost by no more than this (plan-cost units; None: always push)
    min_gain: float | None = 0.0
    # plan each push ahead, on the field the model predicts after the push being executed,
    # then refine its best draws for this many Adam steps on the observed field (None: plan
    # on the observed field alone; ``planning.ahead``)
    ahead_iters: int | None = None
    # before each push, fit a copy of the model to the episode's executed pushes for this
    # many Adam steps at ``adapt_lr`` (None: plan through the model as given;
    # ``planning.adapt``)
    adapt_steps: int | None = None
    adapt_lr: float = 3e-5

    def __post_init__(self) -> None:
        if self.planner not in ALL_PLANNERS:
            raise ValueError(f"unknown planner {self.planner!r}: expected one of {ALL_PLANNERS}")
        if self.init not in INITS:
            raise ValueError(f"unknown init {self.init!r}: expected one of {INITS}")
        if int(self.init_proposals) != self.init_proposals or self.init_proposals < 1:
            raise ValueError(
                f"PlannerConfig.init_proposals must be a positive integer, got {self.init_proposals}"
            )
        for name in ("samples", "refine", "num_points", "degree", "chunk"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ValueError(f"PlannerConfig.{name} must be a positive integer, got {v}")
        if int(self.iters) != self.iters or self.iters < 0:
            raise ValueError(
                f"PlannerConfig.iters must be a non-negative integer, got {self.iters}"
            )
        if self.sampler not in SAMPLERS:
            raise ValueError(f"unknown sampler {self.sampler!r}: expected one of {SAMPLERS}")
        if int(self.horizon) != self.horizon or self.horizon < 1:
            raise ValueError(f"PlannerConfig.horizon must be an integer >= 1, got {self.horizon}")
        if self.horizon_draws is not None and (
            int(self.horizon_draws) != self.horizon_draws or self.horizon_draws < 1
        ):
            raise ValueError(
                f"PlannerConfig.horizon_draws must be None or >= 1, got {self.horizon_draws}"
            )
        if not self.horizon_weight >= 0:
            raise ValueError(
                f"PlannerConfig.horizon_weight must be >= 0, got {self.horizon_weight}"
            )
        if self.num_points < 2:
            raise ValueError(f"a push needs at least 2 waypoints, got num_points={self.num_points}")
        if int(self.short_points) != self.short_points or not (
            self.short_points == 0 or 2 <= self.short_points < self.num_points
        ):
            raise ValueError(
                f"PlannerConfig.short_points must be 0 (off) or in [2, num_points), got "
                f"{self.short_points} with num_points={self.num_points}"
            )
        if self.crop is not None and (int(self.crop) != self.crop or self.crop < 1):
            raise ValueError(
                f"PlannerConfig.crop must be None or a positive integer, got {self.crop}"
            )
        if int(self.crop_margin) != self.crop_margin or self.crop_margin < 0:
            raise ValueError(
                f"PlannerConfig.crop_margin must be a non-negative integer, got {self.crop_margin}"
            )
        if self.edge_margin is not None and not (0 <= self.edge_margin < 0.5):
            raise ValueError(
                f"PlannerConfig.edge_margin must be None or in [0, 0.5) m, got {self.edge_margin}"
            )
        if self.ahead_iters is not None and (
            int(self.ahead_iters) != self.ahead_iters or self.ahead_iters < 0
        ):
            raise ValueError(
                f"PlannerConfig.ahead_iters must be None or a non-negative integer, got {self.ahead_iters}"
            )
        if self.adapt_steps is not None and (
            int(self.adapt_steps) != self.adapt_steps or self.adapt_steps < 0
        ):
            raise ValueError(
                f"PlannerConfig.adapt_steps must be None or a non-negative integer, got {self.adapt_steps}"
            )
        if not (math.isfinite(self.adapt_lr) and self.adapt_lr > 0):
            raise ValueError(f"PlannerConfig.adapt_lr must be positive, got {self.adapt_lr}")
        if self.min_gain is not None and not math.isfinite(self.min_gain):
            raise ValueError(f"PlannerConfig.min_gain must be None or finite, got {self.min_gain}")
        if not (0 < self.min_length <= self.max_length) or not (self.lr > 0):
            raise ValueError(
                "need 0 < min_length <= max_length and lr > 0, got "
                f"{self.min_length}, {self.max_length}, {self.lr}"
            )

    @property
    def seeded(self) -> bool:
        """Whether the learned policy's proposals seed this config's search."""
        return self.init != "none" and self.planner in PLANNERS

    @property
    def uses_policy(self) -> bool:
        """Whether this config runs a learned policy (as the planner or as the seeds)."""
        return self.learned_policy is not None

    @property
    def learned_policy(self) -> str | None:
        """The learned policy this config runs (``LEARNED_POLICIES``: the planner, or the
        search's seeds), None where it runs none."""
        if self.planner in LEARNED_POLICIES:
            return self.planner
        return self.init if self.seeded else None

    def short_group(self) -> PlannerConfig | None:
        """The config of the short-push group (same spacing range, half the budget)."""
        if not self.short_points:
            return None
        f = (self.short_points - 1) / (self.num_points - 1)
        return replace(
            self,
            num_points=self.short_points,
            short_points=0,
            samples=max(1, self.samples // 2),
            refine=max(1, self.refine // 2),
            min_length=self.min_length * f,
            max_length=self.max_length * f,
        )

    @property
    def spacing_range(self) -> tuple[float, float]:
        """Waypoint spacing (m) of the shortest and longest straight push allowed."""
        steps = self.num_points - 1
        return self.min_length / steps, self.max_length / steps


def training_spacing(model) -> float | None:
    """The waypoint spacing recorded anywhere in ``model.training_info`` (None if absent)."""

    def find(d):
        if isinstance(d, dict):
            if "waypoint_spacing" in d:
                return float(d["waypoint_spacing"])
            for v in d.values():
                if (found := find(v)) is not None:
                    return found
        return None

    return find(getattr(model, "training_info", {}))


def model_spacing(model) -> float:
    """The spacing (m) of the model's own waypoints: ``training_spacing``, else
    ``DEFAULT_SPACING``."""
    return training_spacing(model) or DEFAULT_SPACING


def whole_push_lengths(model) -> tuple[float, float] | None:
    """For a model that predicts a whole push in one step (``TrainConfig.whole_push``, a
    "single prediction" model), the push lengths (m) it was trained on; else None."""
    info = getattr(model, "training_info", {})
    return (
        (float(info["push_lengths"][0]), float(info["push_lengths"][1]))
        if info.get("whole_push")
        else None
    )


def model_spacing_range(model) -> tuple[float, float]:
    """The waypoint spacings (m) a plan for ``model`` may have: ``[d/2, d]`` of its step
    ``d`` (``model_spacing``); a single-prediction model's trained push lengths."""
    lengths = whole_push_lengths(model)
    if lengths is not None:
        return lengths
    d = model_spacing(model)
    return d / 2, d


def config_for_model(model, **kwargs) -> PlannerConfig:
    """A config whose pushes keep the waypoint spacing in ``[1/2, 1] ×`` the model's spacing
    (read from ``model.training_info`` if recorded, else ``DEFAULT_SPACING`` = 1.5 cm).

    Unless given, ``num_points`` and ``short_points`` keep the default pushes' reach in
    metres: a model that predicts two recorded steps at once (3 cm apart) plans pushes of
    half as many waypoints. A model without cropped rollouts (``rollout_windows``: a DVF
    model, whose fully connected bottleneck sees the whole field) plans whole-field
    rollouts, and one without a no-pusher drift (``drift``) plans them uncorrected. A model
    that predicts a whole push in one step plans straight pushes of two waypoints, as long as
    the pushes it was trained on, in one group, on the whole field (a push moves mass farther
    than a window round the blade holds)."""
    if not hasattr(model, "rollout_windows"):
        kwargs.setdefault("crop", None)
    if not hasattr(model, "drift"):
        kwargs.setdefault("drift_correction", False)
    lengths = whole_push_lengths(model)
    if lengths is not None:
        defaults = {"num_points": 2, "short_points": 0, "min_length": lengths[0],
                    "max_length": lengths[1], "crop": None}  # fmt: skip
        return PlannerConfig(**{**defaults, **kwargs})
    spacing = model_spacing(model)
    scale = DEFAULT_SPACING / spacing
    for name in ("num_points", "short_points"):
        default = getattr(PlannerConfig, name)
        if name not in kwargs and default and scale != 1:
            kwargs[name] = max(2, math.ceil((default - 1) * scale - 1e-9) + 1)
    steps = int(kwargs.get("num_points", PlannerConfig.num_points)) - 1
    return PlannerConfig(
        **{"min_length": steps * spacing / 2, "max_length": steps * spacing, **kwargs}
    )


def planning_margin(model, cfg: PlannerConfig) -> float:
    """How far (m) planned waypoints stay inside the workspace sides: ``cfg.edge_margin``, or
    half the blade length (data generation keeps the training pushes' centres this far in)."""
    return model.pusher_length / 2 if cfg.edge_margin is None else float(cfg.edge_margin)


def curve_basis(cfg: PlannerConfig) -> CurveBasis:
    """Straight pushes (degree 1) for rs/opt, Bezier curves of ``cfg.degree`` for curve."""
    degree = 1 if cfg.planner in ("rs", "opt") else cfg.degree
    return bezier_basis(degree, cfg.num_points)
