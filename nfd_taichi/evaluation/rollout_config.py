"""What a rollout evaluation runs and how its trials are named: the settings, the scene
options and presets, ``RolloutConfig``, and the run keys and budget labels that identify a
trial in the store and a row in the report."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace

from ..planning import ALL_PLANNERS, PLANNERS, PlannerConfig, Weights, search_of
from ..policies import check_task
from ..scene import FAR_FRACTION, TASKS
from ..sim.env import EnvConfig
from . import seeds

# the EnvConfig fields a rollout may change: objects, pusher, physics and what is observed
SCENE_OPTIONS = (
    "objects", "num_objects", "object_size", "size_range", "pusher_length", "mass", "friction",
    "observation", "settle_after_push", "drop_friction", "push_speed",
)  # fmt: skip
# and the workspace: [size_x, size_y] metres at the model's resolution and centre (absent:
# the model's own grid), a scene option that is not an EnvConfig field
WORKSPACE = "workspace"
# zero-shot scenes of the paper's Table 5 and beyond it: name -> EnvConfig overrides
PRESETS = {
    "generalization": {
        "50 cubes (training)": {},
        "200 octahedra": {"objects": "octahedra", "num_objects": 200},
        "1 disk": {"objects": "disk", "num_objects": 1},
        "pusher x1.5": {"pusher_length": 0.075},
        "pusher x0.8": {"pusher_length": 0.04},
    },
    # a table slipperier than the training 0.5 is pushed at 0.1 × friction / 0.5 m/s, so a
    # released cube slides (v²/2μg) as far as on the training table (docs/design.md,
    # "Slippery tables"); `--friction F` alone runs one at the training 10 cm/s
    "physics": {
        "friction 0.2, blade 4 cm/s": {"friction": 0.2, "push_speed": 0.04},
        "friction 1.0": {"friction": 1.0},
        "mass x0.1": {"mass": 0.001},
        "mass x10": {"mass": 0.1},
        "25 cubes": {"num_objects": 25},
        "100 cubes": {"num_objects": 100},
        "friction 0.1, blade 2 cm/s": {"friction": 0.1, "push_speed": 0.02},
        "mass x0.1, friction 0.2, blade 4 cm/s": {"mass": 0.001, "friction": 0.2, "push_speed": 0.04},
        "150 cubes": {"num_objects": 150},
        "mixed sizes 0.6-1.5 cm": {"size_range": [0.006, 0.015]},
        "300 beans 6-10 mm": {"objects": "beans", "num_objects": 300, "size_range": [0.006, 0.01]},
    },
    # the fully convolutional model zero-shot on other tables at its resolution
    "workspaces": {
        "0.4 m square (training)": {},
        "0.6 m square": {WORKSPACE: [0.6, 0.6]},
        "0.5 x 1.0 m": {WORKSPACE: [0.5, 1.0]},
    },
}

# setting -> (task, with an obstacle, least pile-goal distance as a fraction of the
# workspace's shorter side); split/spread run the ``other_planners``. "far": long transport,
# pile and goal in opposite corners or halves of the workspace.
SETTINGS = {
    "gather": ("gather", False, 0.0),
    "gather+obstacle": ("gather", True, 0.0),
    "split": ("split", False, 0.0),
    "spread": ("spread", False, 0.0),
    "far": ("gather", False, FAR_FRACTION),
}
# the paper's table: what a rollout evaluation runs unless told
DEFAULT_SETTINGS = ("gather", "gather+obstacle", "split", "spread")


def rollout_scenes(scene: dict, preset: str | None = None) -> list[dict]:
    """The scenes a rollout runs: ``scene`` (options that differ from ``EnvConfig``'s), or
    with ``preset`` each of its scenes, which ``scene`` may then only add a ``drop_friction``
    to. A pile dropped at its scene's own friction is the plain scene: no option is added."""
    scene = dict(scene)
    formed = {"drop_friction": scene.pop("drop_friction")} if "drop_friction" in scene else {}
    if preset is not None:
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}: expected one of {sorted(PRESETS)}")
        if scene:
            raise ValueError(f"--preset {preset} sets the scene; drop {sorted(scene)}")
    scenes = [dict(sc) for sc in PRESETS[preset].values()] if preset is not None else [scene]
    if formed:
        base = EnvConfig().friction
        scenes = [sc if formed["drop_friction"] == sc.get("friction", base)
                  else {**sc, **formed} for sc in scenes]  # fmt: skip
    return scenes


def setting_task(setting: str) -> tuple[str, bool, float]:
    """``SETTINGS[setting]``: the task, whether an obstacle is placed, and the least pile-goal
    distance (a fraction of the shorter side); ``ValueError`` naming the settings otherwise."""
    if setting not in SETTINGS:
        raise ValueError(f"unknown setting {setting!r}: expected one of {list(SETTINGS)}")
    return SETTINGS[setting]


@dataclass(frozen=True)
class RolloutConfig:
    """What a rollout evaluation runs; ``planner`` overrides ``PlannerConfig`` fields."""

    settings: tuple[str, ...] = DEFAULT_SETTINGS
    planners: tuple[str, ...] = PLANNERS  # for gather, with and without an obstacle
    other_planners: tuple[str, ...] = ("curve",)  # for split and spread
    split: str = "test"
    trials: int = 20
    first_trial: int = 0
    pushes: int = 10
    # go on pushing after full success (the loop stops there by default, as the Gymnasium
    # env terminates)
    keep_going: bool = False
    weights: Weights = field(default_factory=Weights)
    planner: dict = field(default_factory=dict)
    scene: dict = field(default_factory=dict)  # EnvConfig overrides (SCENE_OPTIONS)

    def __post_init__(self) -> None:
        bad = [s for s in self.settings if s not in SETTINGS]
        if bad or not self.settings:
            raise ValueError(f"settings {list(self.settings)}: choose from {list(SETTINGS)}")
        bad = [p for p in (*self.planners, *self.other_planners) if p not in ALL_PLANNERS]
        if bad:
            raise ValueError(f"unknown planners {bad}: choose from {list(ALL_PLANNERS)}")
        init = self.planner.get("init", "none")
        for setting in self.settings:  # e.g. the expert has no spread
            for planner in self.planners_for(setting):
                check_task(planner, SETTINGS[setting][0])
                if planner in PLANNERS and init != "none":
                    check_task(init, SETTINGS[setting][0])  # the policy proposes its tasks only
        if self.split not in seeds.SPLITS:
            raise ValueError(f"split {self.split!r}: choose from {sorted(seeds.SPLITS)}")
        if self.trials < 1 or self.pushes < 1:
            raise ValueError("trials and pushes must be at least 1")
        if not 0 <= self.first_trial < self.trials:
            raise ValueError(f"first_trial {self.first_trial} outside [0, trials={self.trials})")
        seeds.scene_seed(self.split, self.trials - 1)  # the split holds this many trials
        names = {f.name for f in fields(PlannerConfig)} - {"planner", "seed"}
        unknown = sorted(set(self.planner) - names)
        if unknown:
            raise ValueError(f"unknown planner options {unknown}: choose from {sorted(names)}")
        for planner in sorted({*self.planners, *self.other_planners}):  # for every planner
            cfg = PlannerConfig(**{**self.planner, "planner": planner})
            if cfg.uses_policy:  # a missing or damaged policy fails before anything runs
                from ..policies.learned import load_learned

                load_learned(cfg.learned_policy, cfg.policy_checkpoint)
        unknown = sorted(set(self.scene) - {*SCENE_OPTIONS, WORKSPACE})
        if unknown:
            choices = [*SCENE_OPTIONS, WORKSPACE]
            raise ValueError(f"unknown scene options {unknown}: choose from {choices}")
        scene = dict(self.scene)
        if WORKSPACE in scene:  # a JSON-ready [x, y] pair, as records store it
            scene[WORKSPACE] = list(check_workspace(scene[WORKSPACE]))
            object.__setattr__(self, "scene", scene)
        EnvConfig(**env_options(scene))  # the scene itself is valid

    def planners_for(self, setting: str) -> tuple[str, ...]:
        return self.planners if SETTINGS[setting][0] == "gather" else self.other_planners

    def to_dict(self) -> dict:
        return {**asdict(self), "weights": asdict(self.weights)}


def weight_changes(weights: Weights, setting: str | None = None) -> dict[str, object]:
    """The fields of ``weights`` that differ from the defaults, formatted for labels. With
    ``setting``, its task's side term is listed wherever it is on (spread's is on by
    default) and the other task's never: a label then names every term beyond the paper's
    objective, and a run key never matches a trial planned without it."""
    base = asdict(Weights())
    own = Weights.side_field(SETTINGS[setting][0]) if setting in SETTINGS else None
    sides = {Weights.side_field(kind) for kind in TASKS}

    def listed(k: str, v) -> bool:
        if own is not None and k in sides:
            return k == own and v > 0
        return v != base[k]

    return {
        k: (f"{v:g}" if isinstance(v, float) else int(v) if isinstance(v, bool) else v)
        for k, v in asdict(weights).items()
        if listed(k, v)
    }


def record_weights(record: dict) -> Weights:
    """The ``Weights`` a trial record was planned with. Records without
    ``spread_side_weight`` carry spread's side term in ``side_weight`` (0 where absent)."""
    given = dict(record.get("weights") or {})
    given.setdefault("spread_side_weight", given.get("side_weight", 0.0))
    known = {f.name for f in fields(Weights)}
    return Weights(**{k: tuple(v) if isinstance(v, list) else v  # JSON made tuples lists
                      for k, v in given.items() if k in known})  # fmt: skip


def check_workspace(value) -> tuple[float, float]:
    """A workspace scene option as ``(size_x, size_y)`` metres; ``ValueError`` unless two
    positive finite numbers."""
    try:
        sx, sy = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"workspace must be [size_x, size_y] in metres, got {value!r}") from None
    if not all(v > 0 and math.isfinite(v) for v in (sx, sy)):
        raise ValueError(f"workspace sides must be positive finite metres, got {value!r}")
    return sx, sy


def env_options(scene: dict) -> dict:
    """The ``EnvConfig`` fields of a scene (all but its workspace)."""
    return {k: v for k, v in scene.items() if k != WORKSPACE}


def scene_label(scene: dict) -> str:
    """The scene options that differ from ``EnvConfig``'s defaults, ``name=value,...`` ('' if
    none); a workspace whenever given, as ``workspace=XxY`` metres."""
    base = EnvConfig()
    changed = {k: v for k, v in sorted(scene.items()) if k == WORKSPACE or getattr(base, k) != v}

    def text(k: str, v) -> str:
        if k == WORKSPACE:
            return f"{k}={'x'.join(f'{float(s):g}' for s in v)}"
        if k == "size_range":
            return f"{k}={'-'.join(f'{float(s):g}' for s in v)}"
        return f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"

    return ",".join(text(k, v) for k, v in changed.items())


def run_key(
    split: str,
    setting: str,
    planner: str,
    cfg: PlannerConfig,
    trial: int,
    weights=None,
    scene: dict | None = None,
    keep_going: bool = False,
) -> str:
    """The identity of one trial in the store: split, setting, planner, budget, push shape,
    changed weights, changed scene options, a loop that goes on after success (``+go``), a
    planner that never stays (``+nostay``) or stays at another gain, and trial number. A
    planner without a search
    (``search_of`` None: the scripted expert) has no budget: its push shape alone
    (``p9+short4+edge0.008``); the crop is the learned model's (a planner through another
    model rolls out whole fields)."""
    short = f"+short{cfg.short_points}" if cfg.short_points else ""
    edge = f"+edge{cfg.edge_margin:g}" if cfg.edge_margin is not None else ""
    budget = f"p{cfg.num_points}"
    search = search_of(planner) is not None
    if search:
        budget = f"s{cfg.samples}r{cfg.refine}i{cfg.iters}" + budget
    if planner in PLANNERS and cfg.crop is not None:
        budget += f"c{cfg.crop}m{cfg.crop_margin}"
    if search and cfg.horizon > 1:
        budget += f"+h{cfg.horizon}" + (f"w{cfg.horizon_weight:g}" if cfg.horizon_weight else "")
        budget += f"d{cfg.horizon_draws}" if cfg.horizon_draws else ""
    if search and cfg.sampler != "mass":
        budget += f"+{cfg.sampler}"
    budget += policy_tag(planner, cfg)
    if search and cfg.min_gain != PlannerConfig.min_gain:
        budget += "+nostay" if cfg.min_gain is None else f"+gain{cfg.min_gain:g}"
    if planner in PLANNERS and cfg.ahead_iters is not None:
        budget += f"+ahead{cfg.ahead_iters}"
    if planner in PLANNERS and cfg.adapt_steps is not None:
        budget += f"+adapt{cfg.adapt_steps}lr{cfg.adapt_lr:g}"
    budget += "+go" if keep_going else ""
    tag = "".join(f"+{k}={v}" for k, v in weight_changes(weights or Weights(), setting).items())
    where = f"[{label}]" if (label := scene_label(scene or {})) else ""
    return f"{split}/{setting}{where}/{planner}/{budget}{short}{edge}{tag}/trial{trial}"


def policy_tag(planner: str, cfg: PlannerConfig) -> str:
    """The learned policy's part of a run key: ``+tp<8 hex digits of its checkpoint's
    SHA-256>`` for planner "transporter" (``+dp`` for "diffusion"), ``+init<name><k>tp<digits>``
    for a search seeded by its ``k`` proposals; '' otherwise (so runs without it keep their
    keys)."""
    name = replace(cfg, planner=planner).learned_policy
    if name is None:
        return ""
    from ..policies.learned import policy_tag as file_tag

    tag = f"{'dp' if name == 'diffusion' else 'tp'}{file_tag(name, cfg.policy_checkpoint)}"
    return f"+{tag}" if planner == name else f"+init{cfg.init}{cfg.init_proposals}{tag}"


def budget_label(planner: str, cfg: PlannerConfig, weights=None, setting: str | None = None) -> str:
    """The readable form of ``run_key``'s budget, push shape and changed weights (those of
    ``setting``'s task, as ``weight_changes`` lists them)."""
    search = search_of(planner)

    def group(c) -> str:
        return f"{c.samples} fwd only" if search == "rs" else f"{c.samples}/{c.refine}/{c.iters}"

    if search is not None:
        label = group(cfg)
        if (short := cfg.short_group()) is not None:
            label += f" + short {group(short)}"
        label += f", {cfg.num_points - 1} steps"
    else:  # a policy's pushes: the spacing and lengths of these groups, no search
        label = f"no search, lengths of {cfg.num_points - 1} steps"
        if cfg.short_points:
            label += f" or {cfg.short_points - 1}"
    if (name := replace(cfg, planner=planner).learned_policy) is not None:
        from ..policies.learned import policy_tag as file_tag

        tag = file_tag(name, cfg.policy_checkpoint)
        if planner == name:
            label += f", policy {tag}"
        else:
            label += f", {cfg.init_proposals} draws from {cfg.init} {tag}"
    if search is not None and cfg.min_gain != PlannerConfig.min_gain:
        label += ", never stays" if cfg.min_gain is None else f", stays at gain ≤ {cfg.min_gain:g}"
    if planner in PLANNERS and cfg.ahead_iters is not None:
        label += f", planned ahead, refined {cfg.ahead_iters} steps"
    if planner in PLANNERS and cfg.adapt_steps is not None:
        label += f", adapted {cfg.adapt_steps} steps a push (lr {cfg.adapt_lr:g})"
    if cfg.edge_margin is not None:
        label += f", edge {cfg.edge_margin:g} m"
    if planner in PLANNERS and cfg.crop is not None:
        label += f", crop {cfg.crop} px (margin {cfg.crop_margin})"
    elif planner in PLANNERS and not cfg.drift_correction:
        label += ", whole field uncorrected"
    if search is not None and cfg.sampler != "mass":
        label += f", {cfg.sampler} draws"
    if search is not None and cfg.horizon > 1:
        label += f", horizon {cfg.horizon}"
        if cfg.horizon_draws:
            label += f" ({cfg.horizon_draws} draws a later push)"
        if cfg.horizon_weight:
            label += f" (intermediate costs × {cfg.horizon_weight:g})"
    for k, v in weight_changes(weights or Weights(), setting).items():
        label += f", {k} {v}"
    return label
