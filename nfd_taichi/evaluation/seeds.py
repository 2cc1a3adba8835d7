"""Scene-seed splits: ``dev`` seeds for tuning and ablations, ``test`` seeds for every
reported table. Trial ``k`` of a split uses scene seed ``first + k`` and planner seed ``k``;
the ranges never overlap."""

from __future__ import annotations

SPLIT_SIZE = 1000
SPLITS = {"dev": 1000, "test": 2000}  # first scene seed of each split


def scene_seed(split: str, trial: int) -> int:
    """The scene seed of trial ``trial`` (0-based) of ``split``."""
    if split not in SPLITS:
        raise ValueError(f"unknown seed split {split!r}: expected one of {sorted(SPLITS)}")
    if not 0 <= int(trial) < SPLIT_SIZE:
        raise ValueError(f"trial {trial} outside [0, {SPLIT_SIZE}) of the {split!r} split")
    return SPLITS[split] + int(trial)


def describe(split: str, first_trial: int, trials: int) -> dict:
    """The seed record of a report: split name, trial range and scene-seed range."""
    lo, hi = scene_seed(split, first_trial), scene_seed(split, trials - 1)
    return {
        "split": split,
        "trials": [int(first_trial), int(trials)],
        "scene_seeds": [lo, hi],
        "description": f"{split} split, trials {first_trial}-{trials - 1} "
        f"(scene seeds {lo}-{hi}, planner seeds {first_trial}-{trials - 1})",
    }
