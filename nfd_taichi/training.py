"""Training of field dynamics models on a ``TransitionDataset``: split by episode, MSE, Adam.

Everything runs in the main process (Taichi is not thread-safe): the transitions chosen for
training are read once into memory as float32 tensors (20k transitions at 64² ≈ 0.7 GB) and
batches are cut from them in a seeded order. Any model with ``step(s, x_t, x_t1)`` trains here
(the NFD U-Net and the DVF baselines alike).

Determinism: the epoch order and the augmentation draws come from a generator seeded with
``(seed, epoch)``, so a run resumed at an epoch boundary repeats the uninterrupted run.
Checkpoints (``last.pt`` every epoch, ``best.pt`` on the best validation loss) are written
atomically.

Symmetry augmentation: the 8 symmetries of the square (dihedral group D4: 90° rotations and
mirror flips) applied to fields and poses together. Element ``k`` (0..7) is: transpose if
bit 0, then flip axis -2 (world x) if bit 1, then flip axis -1 (world y) if bit 2.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from .grid import Grid

# -- the symmetries of the square workspace -----------------------------------------------


def _check_element(k: int) -> None:
    if int(k) != k or not 0 <= k < 8:
        raise ValueError(f"D4 element must be an integer in 0..7, got {k}")


def d4_fields(fields: torch.Tensor, k: int) -> torch.Tensor:
    """Fields ``[..., H, W]`` under symmetry ``k`` of the square (see module docstring)."""
    _check_element(k)
    if fields.dim() < 2 or fields.shape[-1] != fields.shape[-2]:
        raise ValueError(f"fields must end in a square [n, n], got {tuple(fields.shape)}")
    if k & 1:
        fields = fields.transpose(-1, -2)
    if k & 2:
        fields = fields.flip(-2)
    if k & 4:
        fields = fields.flip(-1)
    return fields


def d4_poses(poses: torch.Tensor, k: int, grid: Grid) -> torch.Tensor:
    """Poses ``[..., 3]`` under the symmetry ``k`` that ``d4_fields`` applies to images.

    Offsets from the grid centre: transpose swaps (dx, dy) and maps yaw → π/2 − yaw (the blade
    normal's components swap); a flip of x maps dx → −dx, yaw → π − yaw; of y, dy → −dy,
    yaw → −yaw.
    """
    _check_element(k)
    if poses.shape[-1] != 3:
        raise ValueError(f"poses must be [..., 3], got {tuple(poses.shape)}")
    dx = poses[..., 0] - grid.center[0]
    dy = poses[..., 1] - grid.center[1]
    yaw = poses[..., 2]
    if k & 1:
        dx, dy, yaw = dy, dx, math.pi / 2 - yaw
    if k & 2:
        dx, yaw = -dx, math.pi - yaw
    if k & 4:
        dy, yaw = -dy, -yaw
    yaw = torch.remainder(yaw + math.pi, 2 * math.pi) - math.pi
    return torch.stack([dx + grid.center[0], dy + grid.center[1], yaw], -1)


# -- data ----------------------------------------------------------------------------------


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


# -- training ------------------------------------------------------------------------------


@dataclass
class TrainConfig:
    """Hyper-parameters of one training run (recorded in every checkpoint)."""

    epochs: int = 10
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.0
    seed: int = 0
    val_fraction: float = 0.1
    augment: bool = False
    max_transitions: int | None = None
    max_steps: int | None = None  # stop after this many gradient steps (fixed budgets)
    channels: tuple[int, int, int] = (6, 12, 24)
    head: str = "gated"
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ValueError(f"lr must be positive, got {self.lr}")
        if not 0 < self.val_fraction < 1:
            raise ValueError(f"val_fraction must lie in (0, 1), got {self.val_fraction}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be positive, got {self.max_steps}")
        self.channels = tuple(int(c) for c in self.channels)


def augment_batch(
    s: torch.Tensor,
    s1: torch.Tensor,
    x: torch.Tensor,
    x1: torch.Tensor,
    grid: Grid,
    generator: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each sample under a random D4 element (drawn from ``generator``)."""
    ks = torch.randint(0, 8, (s.shape[0],), generator=generator)
    s, s1, x, x1 = s.clone(), s1.clone(), x.clone(), x1.clone()
    for k in range(1, 8):
        m = ks == k
        if m.any():
            s[m], s1[m] = d4_fields(s[m], k), d4_fields(s1[m], k)
            x[m], x1[m] = d4_poses(x[m], k, grid), d4_poses(x1[m], k, grid)
    return s, s1, x, x1


@torch.no_grad()
def single_step_mse(model: nn.Module, data: Transitions, batch_size: int = 256) -> float:
    """Mean squared error per pixel of one-step predictions over ``data``."""
    model.eval()
    total, count = 0.0, 0
    for a in range(0, len(data), batch_size):
        sl = slice(a, a + batch_size)
        pred = model.step(data.s_t[sl], data.x_t[sl], data.x_t1[sl])
        total += float(((pred - data.s_t1[sl]) ** 2).sum())
        count += pred.numel()
    return total / count


def _epoch_generator(seed: int, epoch: int) -> torch.Generator:
    return torch.Generator().manual_seed(int(seed) * 100_003 + int(epoch))


def train_model(
    model: nn.Module,
    train: Transitions,
    val: Transitions | None,
    config: TrainConfig,
    out_dir: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    on_epoch: Callable[[dict], None] | None = None,
) -> dict[str, Any]:
    """Train ``model`` in place with Adam on the MSE; returns the history and best validation.

    With ``out_dir``, writes ``last.pt`` (model, optimiser, history) after every epoch and
    ``best.pt`` (``model.save`` format) on a new best validation loss; ``resume=True``
    continues from ``last.pt``.
    """
    from tqdm import tqdm

    from .model import read_checkpoint, save_atomic

    torch.manual_seed(config.seed)
    grid = model.grid
    opt = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    history: list[dict] = []
    start_epoch, global_step, best_val = 0, 0, math.inf
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    if resume:
        if out is None or not (out / "last.pt").exists():
            raise ValueError(f"--resume: no last.pt in {out}")
        state = read_checkpoint(out / "last.pt")
        free = ("epochs", "extra")  # more epochs is fine; notes (the command line) may differ
        theirs = {k: v for k, v in state.get("config", {}).items() if k not in free}
        mine = {k: v for k, v in _config_record(config).items() if k not in free}
        if theirs != mine:
            diff = sorted(k for k in mine if mine[k] != theirs.get(k))
            raise ValueError(f"--resume: the training config differs from last.pt in {diff}")
        model.load_state_dict(state["model_state"])
        opt.load_state_dict(state["optimizer"])
        start_epoch, global_step = int(state["epoch"]), int(state["global_step"])
        best_val, history = float(state["best_val"]), list(state["history"])
    n = len(train)
    steps_per_epoch = math.ceil(n / config.batch_size)
    for epoch in range(start_epoch, config.epochs):
        if config.max_steps is not None and global_step >= config.max_steps:
            break
        model.train()
        gen = _epoch_generator(config.seed, epoch)
        order = torch.randperm(n, generator=gen)
        todo = steps_per_epoch
        if config.max_steps is not None:
            todo = min(todo, config.max_steps - global_step)
        running, t0, loss_sum = None, time.perf_counter(), 0.0
        bar = tqdm(range(todo), desc=f"epoch {epoch + 1}/{config.epochs}", disable=not progress)
        for b in bar:
            idx = order[b * config.batch_size : (b + 1) * config.batch_size]
            s, s1, x, x1 = train.s_t[idx], train.s_t1[idx], train.x_t[idx], train.x_t1[idx]
            if config.augment:
                s, s1, x, x1 = augment_batch(s, s1, x, x1, grid, gen)
            loss = ((model.step(s, x, x1) - s1) ** 2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            global_step += 1
            value = loss.item()
            loss_sum += value
            running = value if running is None else 0.95 * running + 0.05 * value
            bar.set_postfix(loss=f"{running:.3e}")
        bar.close()
        record = {
            "epoch": epoch + 1,
            "global_step": global_step,
            "train_loss": loss_sum / max(todo, 1),
            "seconds": time.perf_counter() - t0,
        }
        if val is not None:
            record["val_mse"] = single_step_mse(model, val)
        history.append(record)
        improved = val is not None and record["val_mse"] < best_val
        if improved:
            best_val = record["val_mse"]
        if out is not None:
            if improved and hasattr(model, "save"):
                model.training_info.update(
                    config=_config_record(config), epoch=epoch + 1, val_mse=best_val
                )
                model.save(out / "best.pt")
            save_atomic(
                {
                    "config": _config_record(config),
                    "model_state": model.state_dict(),
                    "optimizer": opt.state_dict(),
                    "epoch": epoch + 1,
                    "global_step": global_step,
                    "best_val": best_val,
                    "history": history,
                },
                out / "last.pt",
            )
            (out / "history.json").write_text(json.dumps(history, indent=1))
        if progress:
            print(json.dumps(record), flush=True)
        if on_epoch is not None:
            on_epoch(record)
    return {"history": history, "best_val_mse": best_val, "global_step": global_step}


def _config_record(config: TrainConfig) -> dict[str, Any]:
    d = asdict(config)
    d["channels"] = list(d["channels"])
    return d


def train_nfd(
    data_path: str | Path,
    config: TrainConfig,
    out_dir: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
):
    """Train an ``NFDModel`` on the HDF5 dataset at ``data_path``; returns (model, result)."""
    from .dataset import TransitionDataset
    from .model import ModelConfig, NFDModel

    torch.manual_seed(config.seed)  # the model's initial weights
    ds = TransitionDataset(data_path)
    train_idx, val_idx = ds.split_by_episode(config.val_fraction, config.seed)
    train_idx = subset_by_episode(ds, train_idx, config.max_transitions, config.seed)
    pusher = ds.meta.get("pusher", {}) if isinstance(ds.meta, dict) else {}
    model = NFDModel(
        ds.grid,
        ModelConfig(config.channels, config.head),
        pusher_length=float(pusher.get("length", 0.05)),
        pusher_thickness=float(pusher.get("thickness", 0.01)),
    )
    train = load_transitions(ds, train_idx)
    val = load_transitions(ds, val_idx)
    # which episodes it saw, so an evaluation on a grown dataset can hold out all the others
    model.training_info = {
        "dataset": str(data_path),
        "dataset_rows": len(ds),
        "data_pusher": dict(pusher),  # incl. waypoint_spacing, which the planner reads
        "train_episodes": [int(e) for e in np.unique(train.episode)],
    }
    if progress:
        print(
            f"train: {len(train)} transitions, val: {len(val)} (episodes "
            f"{len(np.unique(train.episode))}/{len(np.unique(val.episode))}), "
            f"params {model.num_parameters()}",
            flush=True,
        )
    result = train_model(model, train, val, config, out_dir, resume, progress)
    return model, result


__all__ = [
    "TrainConfig",
    "Transitions",
    "augment_batch",
    "d4_fields",
    "d4_poses",
    "load_transitions",
    "single_step_mse",
    "subset_by_episode",
    "train_model",
    "train_nfd",
]
