"""Transitions held in memory for training, and nested subsets by episode."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np
import torch

from ..array_digest import array_digest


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
    # object centres [N, K, 2] before and after each step (particle models; None: not loaded)
    o_t: torch.Tensor | None = None
    o_t1: torch.Tensor | None = None
    # the obstacle mask of each row's scene [N, H, W] uint8 (None: the data has none)
    obstacle: torch.Tensor | None = None

    def __len__(self) -> int:
        return int(self.s_t.shape[0])


def digest(data: Transitions) -> str:
    """A sha256 (16 hex digits) of every array of ``data``, bytes as held: a run resumed on
    the same transitions finds the same one, one resumed on regenerated or other data (a
    simulator's bytes differ between CPUs) does not."""
    named = ((f.name, getattr(data, f.name)) for f in fields(data))
    return array_digest((n, a) for n, a in named if a is not None)[:16]


def load_transitions(dataset, indices: np.ndarray, objects: bool = False) -> Transitions:
    """Read the transitions ``indices`` of a ``TransitionDataset`` into memory (sorted reads).

    ``objects``: with the object centres before and after each step (particle models)."""
    idx = np.sort(np.asarray(indices, dtype=np.int64))
    if idx.size == 0:
        raise ValueError("no transitions selected")
    if objects and not getattr(dataset, "records_objects", True):
        raise ValueError(
            f"{dataset.path} records no object poses (its episodes draw their scene): a "
            "particle model trains on a file of one scene"
        )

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
        o_t=_centres(dataset, "objects_t", idx) if objects else None,
        o_t1=_centres(dataset, "objects_t1", idx) if objects else None,
        obstacle=torch.from_numpy(take("obstacle").astype(np.uint8))
        if "obstacle" in getattr(dataset, "names", ())
        else None,
    )


def _centres(dataset, name: str, idx: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.asarray(getattr(dataset, name)[idx])[..., :2].astype(np.float32))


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


def stride_pairs(
    episode: np.ndarray, push: np.ndarray, step: np.ndarray, stride: int
) -> tuple[np.ndarray, np.ndarray]:
    """Row pairs ``(i, j)`` (indices into the given arrays, any order) where row ``j`` is
    ``stride - 1`` recorded steps after row ``i`` in the same push: a transition of row ``i``'s
    ``s_t`` to row ``j``'s ``s_{t+1}`` spans ``stride`` steps. Sorted by ``(episode, push,
    step)`` of ``i``; empty where no push is long enough."""
    k = int(stride)
    if k != stride or k < 1:
        raise ValueError(f"stride must be a positive integer, got {stride}")
    order = np.lexsort((step, push, episode))
    ep, pu, st = episode[order], push[order], step[order]
    n = len(order) - k + 1
    if n <= 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    ok = (ep[k - 1 :] == ep[:n]) & (pu[k - 1 :] == pu[:n]) & (st[k - 1 :] == st[:n] + k - 1)
    first = np.flatnonzero(ok)
    return order[first], order[first + k - 1]


def strided(data: Transitions, stride: int) -> Transitions:
    """Transitions over ``stride`` recorded steps of a push: ``(s_t, x_t) → (s_{t+k}, x_{t+k})``
    for every ``t`` with ``k = stride`` steps of the same push after it.

    A model trained on them predicts ``k`` steps at once (its waypoints ``k`` times as far
    apart). Rows are ordered so that each chain ``t, t+k, t+2k, …`` is consecutive with
    ``step`` counting it (``push`` numbers the chains of a push by ``t mod k``), as
    ``unroll_starts`` expects."""
    if stride == 1:
        return data
    start, end = stride_pairs(data.episode, data.push, data.step, stride)
    k = int(stride)
    if start.size == 0:
        raise ValueError(f"no push in the data has {k} consecutive steps")
    ep, step = data.episode[start], data.step[start]
    chain = data.push[start] * k + step % k
    # consecutive rows of a chain: sort by (episode, chain, step)
    resort = np.lexsort((step, chain, ep))
    start, end = start[resort], end[resort]
    return Transitions(
        s_t=data.s_t[start],
        s_t1=data.s_t1[end],
        x_t=data.x_t[start],
        x_t1=data.x_t1[end],
        episode=ep[resort],
        push=chain[resort],
        step=(step // k)[resort],
        o_t=None if data.o_t is None else data.o_t[start],
        o_t1=None if data.o_t1 is None else data.o_t1[end],
        obstacle=None if data.obstacle is None else data.obstacle[start],
    )


def whole_pushes(data: Transitions) -> Transitions:
    """One transition a push, its first ``s_t``, ``x_t`` to its last ``s_{t+1}``, ``x_{t+1}``
    (a "single prediction" model's data), for every push whose steps ``0..n-1`` are all in
    ``data``; ``step`` is 0 for all."""
    order = np.lexsort((data.step, data.push, data.episode))
    ep, pu, st = data.episode[order], data.push[order], data.step[order]
    first = np.flatnonzero(np.r_[True, (ep[1:] != ep[:-1]) | (pu[1:] != pu[:-1])])
    last = np.r_[first[1:], len(order)] - 1
    whole = (st[first] == 0) & (st[last] == last - first)  # every step of the push is here
    first, last = order[first[whole]], order[last[whole]]
    if first.size == 0:
        raise ValueError("no push of the data has all its steps")
    return Transitions(
        s_t=data.s_t[first],
        s_t1=data.s_t1[last],
        x_t=data.x_t[first],
        x_t1=data.x_t1[last],
        episode=data.episode[first],
        push=data.push[first],
        step=np.zeros(len(first), dtype=np.int64),
        o_t=None if data.o_t is None else data.o_t[first],
        o_t1=None if data.o_t1 is None else data.o_t1[last],
        obstacle=None if data.obstacle is None else data.obstacle[first],
    )


# episode and push ids of the k-th extra file of a training run start at k times this, so
# they never meet the main file's (whose ids ``training_info["train_episodes"]`` records)
EXTRA_ID_OFFSET = 10**7


def offset_ids(data: Transitions, k: int) -> Transitions:
    """``data`` with its episode and push ids moved up by ``k * EXTRA_ID_OFFSET``."""
    return replace(data, episode=data.episode + k * EXTRA_ID_OFFSET, push=data.push + k * EXTRA_ID_OFFSET)


def concat_transitions(parts: list[Transitions]) -> Transitions:
    """The rows of ``parts`` one after another (ids as they are: make them distinct first)."""
    def cat(name: str):
        values = [getattr(p, name) for p in parts]
        if name == "obstacle" and any(v is not None for v in values):  # none: an empty mask
            values = [torch.zeros(p.s_t.shape, dtype=torch.uint8) if v is None else v
                      for p, v in zip(parts, values, strict=True)]  # fmt: skip
        if any(v is None for v in values):
            return None
        return torch.cat(values) if torch.is_tensor(values[0]) else np.concatenate(values)

    return Transitions(**{f.name: cat(f.name) for f in fields(Transitions)})


def check_same_data(a, b) -> None:
    """``ValueError`` unless transition datasets ``a`` and ``b`` share the grid, the pusher
    and the waypoint spacing (one model trains on both)."""
    if a.grid != b.grid:
        raise ValueError(f"{b.path}: grid {b.grid} differs from {a.path}'s {a.grid}")
    keys = ("length", "thickness", "waypoint_spacing")
    pa, pb = ({k: p.get(k) for k in keys} for p in (a.pusher, b.pusher))
    if pa != pb:
        raise ValueError(f"{b.path}: pusher {pb} differs from {a.path}'s {pa}")
