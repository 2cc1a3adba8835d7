"""The NFD U-Net's architecture settings (``ModelConfig``), as checkpoints record them."""

from __future__ import annotations

from dataclasses import dataclass

HEADS = ("absolute", "gated", "transport")
SKIPS = ("concat", "add")


@dataclass(frozen=True)
class ModelConfig:
    """Width of each U-Net level, from full resolution to the bottleneck (each level halves
    the resolution), and the output head."""

    channels: tuple[int, ...] = (8, 16)
    head: str = "gated"
    stem: int = 2
    skip: str = "add"
    max_shift: float = 8.0  # the transport head's largest shift a prediction (pixels)
    spill_steps: int = 0  # the transport head's rounds of spilling density above 1
    # the transport head moves the share g = σ(z_g) of each pixel's mass and leaves the rest
    # exactly in place (a pixel half under the blade splits; a still one does not blur)
    stay_gate: bool = False
    # a fourth input: the obstacle mask, so the net sees where mass must stop
    obstacle_input: bool = False

    def __post_init__(self) -> None:
        if len(self.channels) < 2 or any(int(c) != c or c < 1 for c in self.channels):
            raise ValueError(f"channels must be two or more positive integers, got {self.channels}")
        if self.head not in HEADS:
            raise ValueError(f"head must be one of {HEADS}, got {self.head!r}")
        if int(self.stem) != self.stem or self.stem < 1:
            raise ValueError(f"stem must be a positive integer, got {self.stem}")
        if self.skip not in SKIPS:
            raise ValueError(f"skip must be one of {SKIPS}, got {self.skip!r}")
        if int(self.spill_steps) != self.spill_steps or self.spill_steps < 0:
            raise ValueError(f"spill_steps must be a non-negative integer, got {self.spill_steps}")
        if not (0 < self.max_shift < 1e3):
            raise ValueError(f"max_shift must be a positive number of pixels, got {self.max_shift}")
        object.__setattr__(self, "channels", tuple(int(c) for c in self.channels))
        object.__setattr__(self, "stem", int(self.stem))
        object.__setattr__(self, "max_shift", float(self.max_shift))
        object.__setattr__(self, "spill_steps", int(self.spill_steps))
        object.__setattr__(self, "stay_gate", bool(self.stay_gate))
        object.__setattr__(self, "obstacle_input", bool(self.obstacle_input))

    def to_dict(self) -> dict:
        return {
            "channels": list(self.channels),
            "head": self.head,
            "stem": self.stem,
            "skip": self.skip,
            "max_shift": self.max_shift,
            "spill_steps": self.spill_steps,
            "stay_gate": self.stay_gate,
            **({"obstacle_input": True} if self.obstacle_input else {}),
        }

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        """The config of a checkpoint (``stem``/``skip`` absent: the classic U-Net)."""
        return cls(
            tuple(d["channels"]),
            d["head"],
            d.get("stem", 1),
            d.get("skip", "concat"),
            d.get("max_shift", 8.0),
            d.get("spill_steps", 0),
            d.get("stay_gate", False),
            d.get("obstacle_input", False),
        )
