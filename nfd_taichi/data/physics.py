"""Scene physics drawn per episode: the data a model trained across scenes learns from.

``PhysicsRanges.draw(rng, base)`` is the episode's ``EnvConfig``: friction and object mass
log-uniform, an object kind, its count and sizes. Each row of such a file carries the
episode's ``physics`` vector (``PHYSICS_COLUMNS``), for a model conditioned on the physics
or fitted to it online. The blade length is not drawn: the model renders whichever blade a
scene uses.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from ..sim.env import DEFAULT_SIZES, EnvConfig

# what each row's physics vector holds: lateral friction, log10 of the mass of an object of
# the kind's size over the training scene's 0.01 kg, object count, the kind (KINDS index),
# the mean object size (m)
PHYSICS_COLUMNS = ("friction", "log10_mass_scale", "num_objects", "kind", "mean_size")
TRAINING_MASS = 0.01


@dataclass(frozen=True)
class KindRange:
    """One object kind's share of the episodes, counts and sizes (m)."""

    weight: float
    count: tuple[int, int]
    size: tuple[float, float]


def _kinds() -> dict[str, KindRange]:
    return {
        "cubes": KindRange(0.5, (10, 200), (0.006, 0.015)),
        "octahedra": KindRange(0.2, (50, 200), (0.005, 0.008)),
        "beans": KindRange(0.3, (150, 400), (0.006, 0.010)),
    }


KINDS = ("cubes", "octahedra", "beans", "disk")  # the physics vector's kind index


@dataclass(frozen=True)
class PhysicsRanges:
    """Per-episode ranges; ``mixed_fraction`` of the episodes draw every object's size in
    the kind's range, the others one size for all."""

    friction: tuple[float, float] = (0.1, 1.0)
    mass_scale: tuple[float, float] = (0.1, 10.0)
    kinds: dict[str, KindRange] = field(default_factory=_kinds)
    mixed_fraction: float = 0.5

    def __post_init__(self) -> None:
        for name in ("friction", "mass_scale"):
            lo, hi = getattr(self, name)
            if not (0 < lo <= hi and math.isfinite(hi)):
                raise ValueError(f"PhysicsRanges.{name} must hold 0 < lo <= hi, got {(lo, hi)}")
        if not self.kinds or set(self.kinds) - set(DEFAULT_SIZES):
            raise ValueError(f"kinds must be some of {sorted(DEFAULT_SIZES)}, got {list(self.kinds)}")
        for kind, k in self.kinds.items():
            if not (k.weight > 0 and 1 <= k.count[0] <= k.count[1] and 0 < k.size[0] <= k.size[1]):
                raise ValueError(f"bad range for {kind}: {k}")
        if not 0 <= self.mixed_fraction <= 1:
            raise ValueError(f"mixed_fraction must be in [0, 1], got {self.mixed_fraction}")

    def draw(self, rng: np.random.Generator, base: EnvConfig) -> EnvConfig:
        """The episode's scene: ``base`` with friction, mass, kind, count and sizes drawn.
        Scalars go through ``math`` (numpy's vector exp rounds by CPU)."""
        names = list(self.kinds)
        weights = np.array([self.kinds[n].weight for n in names], dtype=np.float64)
        kind = names[int(rng.choice(len(names), p=weights / weights.sum()))]
        k = self.kinds[kind]
        friction = _log_uniform(rng, *self.friction)
        mass = TRAINING_MASS * _log_uniform(rng, *self.mass_scale)
        count = int(rng.integers(k.count[0], k.count[1] + 1))
        if rng.uniform() < self.mixed_fraction:
            size, size_range = k.size[1], (float(k.size[0]), float(k.size[1]))
        else:
            size, size_range = float(rng.uniform(*k.size)), None
        # mass is an object's of the kind's default size; drawn sizes scale it by volume
        return replace(
            base, objects=kind, num_objects=count, friction=friction, size_range=size_range,
            object_size=size, mass=mass * (size / DEFAULT_SIZES[kind]) ** 3,
        )  # fmt: skip

    def to_dict(self) -> dict:
        d = asdict(self)
        d["kinds"] = {n: asdict(k) for n, k in self.kinds.items()}
        return json_ready(d)


def json_ready(value):
    """Tuples as lists, recursively (what a JSON round trip gives back)."""
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    return value


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return math.exp(float(rng.uniform(math.log(lo), math.log(hi))))


def physics_vector(cfg: EnvConfig, sizes: np.ndarray) -> np.ndarray:
    """``PHYSICS_COLUMNS`` of a scene whose objects have ``sizes``, float32."""
    scale = cfg.mass / TRAINING_MASS * (DEFAULT_SIZES[cfg.objects] / cfg.object_size) ** 3
    return np.array(
        [cfg.friction, math.log10(scale), cfg.num_objects, KINDS.index(cfg.objects),
         float(np.mean(sizes))], dtype=np.float32,
    )  # fmt: skip
