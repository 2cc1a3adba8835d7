"""Transitions held in memory for training, and nested subsets by episode."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class Transitions:
    """Transitions held in memory: fields ``[N, H, W]``, poses ``[N, 3]``, ids ``[N]``."""

    s_t: torch.Tensor
    s_t1: torch.Tensor
    x_t: torch.Tensor
    x_t1: torch.Tensor
    episode: np.ndarray
    push: np.ndarray
    step: np.ndarray

    def __len__(self) -> int:
        return int(self.s_t.shape[0])


def load_transitions(dataset, indices: np.ndarray) -> Transitions:
    """Read the transitions ``indices`` of a ``TransitionDataset`` into memory (sorted reads)."""
    idx = np.sort(np.asarray(indices, dtype=np.int64))
    if idx.size == 0:
        raise ValueError("no transitions selected")

    def take(name: str) -> np.ndarray:
        return np.asarray(getattr(dataset, name)[idx])

    return Transitions(
        s_t=torch.from_numpy(take("s_t").astype(np.float32)),
        s_t1=torch.from_numpy(take("s_t1").astype(np.float32)),
        x_t=torch.from_numpy(take("x_t").astype(np.float32)),
        x_t1=torch.from_numpy(take("x_t1").astype(np.float32)),
        episode=take("episode").astype(np.int64),
        push=take("push").astype(np.int64),
        step=take("step").astype(np.int64),
    )


def subset_by_episode(
    dataset, train_idx: np.ndarray, max_transitions: int | None, seed: int
) -> np.ndarray:
    """Episodes of ``train_idx`` in a seeded order until ``max_transitions`` rows are reached.

    All are whole but the last, which contributes its first rows (whole pushes but one).

    Nested: the 2k subset is contained in the 6k subset for one seed, so a data-size sweep
    only adds data.
    """
    train_idx = np.asarray(train_idx, dtype=np.int64)
    if max_transitions is None or max_transitions >= len(train_idx):
        return np.sort(train_idx)
    if max_transitions < 1:
        raise ValueError(f"max_transitions must be positive, got {max_transitions}")
    episodes = np.asarray(dataset.episode[np.sort(train_idx)])
    order = np.random.default_rng(seed).permutation(np.unique(episodes))
    sorted_idx = np.sort(train_idx)
    chosen, total = [], 0
    for ep in order:
        members = sorted_idx[episodes == ep][: max_transitions - total]  # last one: a prefix
        chosen.append(members)
        total += len(members)
        if total >= max_transitions:
            break
    return np.sort(np.concatenate(chosen))
