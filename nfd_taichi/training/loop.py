"""Training of field dynamics models on a ``TransitionDataset``: split by episode, MSE, Adam.

Everything runs in the main process (Taichi is not thread-safe): the transitions chosen for
training are read once into memory as float32 tensors (20k transitions at 64² ≈ 0.7 GB) and
batches are cut from them in a seeded order. Any model with ``step(s, x_t, x_t1)`` trains here
(the NFD U-Net and the DVF baselines alike).

Determinism: the epoch order and the augmentation draws come from a generator seeded with
``(seed, epoch)``, so a run resumed at an epoch boundary repeats the uninterrupted run.
Checkpoints (``last.pt`` every epoch, ``best.pt`` on the best validation loss) are written
atomically.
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

from ..grid import Grid
from ..models.nfd import ModelConfig
from .augment import augment_batch, d4_fields_each, d4_poses_each
from .data import (
    Transitions,
    check_same_data,
    concat_transitions,
    digest,
    load_transitions,
    offset_ids,
    strided,
    subset_by_episode,
    whole_pushes,
)

LR_SCHEDULES = ("constant", "cosine")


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
    dataset_rows: int | None = None  # split and train on the file's first rows only
    max_steps: int | None = None  # stop after this many gradient steps (fixed budgets)
    # "cosine": the learning rate decays from ``lr`` to 0 over all epochs (half a cosine)
    lr_schedule: str = "constant"
    # train on rollouts of this many consecutive steps of a push, each prediction fed back
    # (1: single transitions); the loss and the validation score are the mean MSE over them
    unroll: int = 1
    # start from these weights (a checkpoint of the same architecture) instead of random ones
    init: str | None = None
    # predict this many recorded steps of a push at once (``strided``): a planned push then
    # takes 1/stride as many predictions, its waypoints stride times as far apart
    stride: int = 1
    # early stopping: end the run once this many epochs pass without a better validation
    # score (None: run every epoch); best.pt holds the best either way
    patience: int | None = None
    # one prediction a push, from its start to its end ("single prediction"; ``whole_pushes``)
    whole_push: bool = False
    # more transition files (same grid, pusher and spacing) whose episodes join the main
    # file's, split into training and validation the same way
    extra_data: tuple[str, ...] = ()
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "unroll", "stride"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ValueError(f"lr must be positive, got {self.lr}")
        if not 0 < self.val_fraction < 1:
            raise ValueError(f"val_fraction must lie in (0, 1), got {self.val_fraction}")
        if self.patience is not None and self.patience < 1:
            raise ValueError(f"patience must be positive, got {self.patience}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be positive, got {self.max_steps}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        if self.whole_push and (self.unroll > 1 or self.stride > 1):
            raise ValueError("whole_push predicts a push in one step: no unroll, no stride")


def unroll_starts(data: Transitions, steps: int) -> torch.Tensor:
    """Rows ``i`` of ``data`` whose next ``steps - 1`` rows continue the same push step by step."""
    n = len(data) - steps + 1
    if n <= 0:
        return torch.zeros(0, dtype=torch.long)
    ok = np.ones(n, dtype=bool)
    for j in range(1, steps):
        ok &= (data.episode[j : n + j] == data.episode[:n]) & (
            data.push[j : n + j] == data.push[:n]
        )
        ok &= data.step[j : n + j] == data.step[:n] + j
    return torch.from_numpy(np.flatnonzero(ok))


def unrolled_loss(
    model: nn.Module,
    data: Transitions,
    starts: torch.Tensor,
    steps: int,
    symmetry: tuple[torch.Tensor, Grid] | None = None,
):
    """Mean squared error of ``steps``-step rollouts from ``data.s_t[starts]``, fed back.

    ``symmetry`` ``(ks, grid)``: window ``b`` under D4 element ``ks[b]``, the same element for
    its start field, every pose and every target, so a window stays one consistent push.
    """

    rows = starts[:, None] + torch.arange(steps)  # [B, steps]: each window's transitions
    s, x, x1, s1 = data.s_t[starts], data.x_t[rows], data.x_t1[rows], data.s_t1[rows]
    o = obstacle_of(model, data, starts)
    if symmetry is not None:  # one transform a window, not one a step
        ks, grid = symmetry
        s, s1 = d4_fields_each(s, ks), d4_fields_each(s1, ks)
        x, x1 = d4_poses_each(x, ks, grid), d4_poses_each(x1, ks, grid)
        o = None if o is None else d4_fields_each(o, ks)
    loss = 0.0
    for j in range(steps):
        s = model_step(model, s, x[:, j], x1[:, j], o)
        loss = loss + ((s - s1[:, j]) ** 2).mean()
    return loss / steps


def obstacle_of(model: nn.Module, data: Transitions, rows) -> torch.Tensor | None:
    """The obstacle masks of ``rows`` (float) where the data has them and ``model`` takes
    them (it sees obstacles, or conserves mass and walls them off); None otherwise."""
    if data.obstacle is None or not getattr(model, "takes_obstacle", False):
        return None
    return data.obstacle[rows].float()


def model_step(model: nn.Module, s, x, x1, obstacle: torch.Tensor | None) -> torch.Tensor:
    """``model.step``, with the obstacle mask where there is one."""
    return model.step(s, x, x1) if obstacle is None else model.step(s, x, x1, obstacle)


@torch.no_grad()
def unrolled_mse(model: nn.Module, data: Transitions, steps: int, batch_size: int = 256) -> float:
    """``unrolled_loss`` over every start of ``data`` (mean over starts)."""
    model.eval()
    starts = unroll_starts(data, steps)
    if len(starts) == 0:
        raise ValueError(f"no run of {steps} consecutive steps of one push in the data")
    total = 0.0
    for part in starts.split(batch_size):
        total += float(unrolled_loss(model, data, part, steps)) * len(part)
    return total / len(starts)


@torch.no_grad()
def single_step_mse(model: nn.Module, data: Transitions, batch_size: int = 256) -> float:
    """Mean squared error per pixel of one-step predictions over ``data``; for a particle
    model (``transition_loss``) its loss, the squared displacement error of each object."""
    model.eval()
    if hasattr(model, "transition_loss"):
        total = 0.0
        for part in torch.arange(len(data)).split(batch_size):
            total += float(model.transition_loss(data, part)) * len(part)
        return total / len(data)
    total, count = 0.0, 0
    for a in range(0, len(data), batch_size):
        sl = slice(a, a + batch_size)
        pred = model_step(model, data.s_t[sl], data.x_t[sl], data.x_t1[sl],
                          obstacle_of(model, data, sl))  # fmt: skip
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
    continues from ``last.pt``, ``ValueError`` where it was trained on other transitions
    (``data.digest`` of ``train`` and ``val``, also in ``model.training_info``).
    """
    from tqdm import tqdm

    from ..models.checkpoint import read_checkpoint, save_atomic

    torch.manual_seed(config.seed)
    grid = model.grid
    if config.augment and not grid.is_square:  # a 90° turn maps a rectangle onto another
        raise ValueError(
            f"augment applies the 8 symmetries of a square; the {grid.shape[0]}×{grid.shape[1]} "
            "grid is not one: train it without augment"
        )
    opt = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    history: list[dict] = []
    start_epoch, global_step, best_val = 0, 0, math.inf
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    data = {"train": digest(train), "val": None if val is None else digest(val)}
    model.training_info = {**getattr(model, "training_info", {}), "data_digest": data}
    if resume:
        if out is None or not (out / "last.pt").exists():
            raise ValueError(f"--resume: no last.pt in {out}")
        state = read_checkpoint(out / "last.pt")
        # more epochs is fine (not under a schedule that spans them); notes may differ
        free = ("extra",) if config.lr_schedule != "constant" else ("epochs", "extra")
        theirs = {k: v for k, v in state.get("config", {}).items() if k not in free}
        mine = {k: v for k, v in _config_record(config).items() if k not in free}
        if theirs != mine:
            diff = sorted(k for k in mine if mine[k] != theirs.get(k))
            raise ValueError(f"--resume: the training config differs from last.pt in {diff}")
        # fully convolutional weights load for any grid: the record says what they were made for
        for key, ours in (("grid", grid.to_dict()), ("pusher", _pusher_record(model))):
            if key in state and state[key] != ours:
                raise ValueError(
                    f"--resume: last.pt was trained with another {key} ({state[key]}, not {ours})"
                )
        try:
            model.load_state_dict(state["model_state"])
        except RuntimeError as e:
            raise ValueError(f"--resume: last.pt holds another architecture: {e}") from e
        # a last.pt that records no data digest is not checked
        if state.get("data", data) != data:
            raise ValueError(
                f"--resume: last.pt was trained on other transitions (digests {state['data']}, "
                f"these {data}): the data was regenerated or changed, so start a new run"
            )
        opt.load_state_dict(state["optimizer"])
        start_epoch, global_step = int(state["epoch"]), int(state["global_step"])
        best_val, history = float(state["best_val"]), list(state["history"])
    particles = hasattr(model, "transition_loss")
    if particles and (config.unroll > 1 or config.augment):
        raise ValueError("a particle model trains on single steps: no unroll, no augment")
    starts = unroll_starts(train, config.unroll) if config.unroll > 1 else None
    n = len(train) if starts is None else len(starts)
    if n == 0:
        raise ValueError(f"no run of {config.unroll} consecutive steps of one push to train on")
    steps_per_epoch = math.ceil(n / config.batch_size)
    for epoch in range(start_epoch, config.epochs):
        if config.max_steps is not None and global_step >= config.max_steps:
            break
        if config.patience is not None and _epochs_since_best(history) >= config.patience:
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
            if particles:
                loss = model.transition_loss(train, idx)
            elif starts is not None:
                sym = None
                if config.augment:
                    sym = (torch.randint(0, 8, (len(idx),), generator=gen), grid)
                loss = unrolled_loss(model, train, starts[idx], config.unroll, sym)
            else:
                s, s1, x, x1 = train.s_t[idx], train.s_t1[idx], train.x_t[idx], train.x_t1[idx]
                o = obstacle_of(model, train, idx)
                if config.augment:  # the mask under each sample's transform, with its field
                    both = s if o is None else torch.stack([s, o], 1)
                    both, s1, x, x1 = augment_batch(both, s1, x, x1, grid, gen)
                    s, o = (both, None) if o is None else both.unbind(1)
                loss = ((model_step(model, s, x, x1, o) - s1) ** 2).mean()
            if config.lr_schedule == "cosine":
                fraction = global_step / (config.epochs * steps_per_epoch)
                for group in opt.param_groups:
                    group["lr"] = config.lr * 0.5 * (1 + math.cos(math.pi * fraction))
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
            if config.unroll > 1:
                record["val_unrolled_mse"] = unrolled_mse(model, val, config.unroll)
        history.append(record)
        score = record.get("val_unrolled_mse", record.get("val_mse"))  # what training minimises
        improved = val is not None and score < best_val
        if improved:
            best_val = score
        if out is not None:
            if improved and hasattr(model, "save"):
                model.training_info.update(
                    config=_config_record(config),
                    epoch=epoch + 1,
                    **{k: record[k] for k in ("val_mse", "val_unrolled_mse") if k in record},
                )
                model.save(out / "best.pt")
            save_atomic(
                {
                    "config": _config_record(config),
                    "grid": grid.to_dict(),
                    "pusher": _pusher_record(model),
                    "model_state": model.state_dict(),
                    "optimizer": opt.state_dict(),
                    "epoch": epoch + 1,
                    "global_step": global_step,
                    "best_val": best_val,
                    "history": history,
                    "data": data,
                },
                out / "last.pt",
            )
            (out / "history.json").write_text(json.dumps(history, indent=1))
        if progress:
            print(json.dumps(record), flush=True)
        if on_epoch is not None:
            on_epoch(record)
    return {"history": history, "best_val_mse": best_val, "global_step": global_step}


def stride_record(pusher: dict, stride: int, source: str | Path) -> dict:
    """What a model predicting ``stride`` recorded steps at once records of its steps: the
    stride, and the spacing of its own waypoints (the planner's) where the data ``source``
    records one; ``ValueError`` for a stride over data that records none."""
    if "waypoint_spacing" in pusher:
        return {"stride": stride, "waypoint_spacing": float(pusher["waypoint_spacing"]) * stride}
    if stride > 1:
        raise ValueError(f"{source} records no waypoint spacing: cannot train with a stride")
    return {"stride": stride}


def _epochs_since_best(history: list[dict]) -> int:
    """Epochs run since the one with the best validation score (the score training keeps)."""
    scores = [r.get("val_unrolled_mse", r.get("val_mse")) for r in history]
    scores = [math.inf if v is None else v for v in scores]
    return len(scores) - 1 - scores.index(min(scores)) if scores else 0


def _architecture(model: nn.Module) -> tuple[str, dict]:
    return type(model).__name__, model.checkpoint_dict()["config"]


def _gains_obstacle_input(theirs: tuple[str, dict], mine: tuple[str, dict]) -> bool:
    """Whether ``mine`` is ``theirs`` (an NFD model) with the obstacle mask as an input."""
    if theirs[0] != "NFDModel" or mine[0] != "NFDModel":
        return False
    return {**theirs[1], "obstacle_input": True} == mine[1]


def with_obstacle_input(state: dict, stem: int) -> dict:
    """An NFD state dict of three inputs widened to four: the first convolution's weights
    for the obstacle channel (one a stem sub-pixel, channel ``(i·k + j)·4 + 3``) start at
    zero, so the widened model predicts exactly as the one it starts from."""
    state = dict(state)
    name = "enc0.0.weight"
    w = state[name]  # [out, 3·k², 3, 3]
    k2 = stem * stem
    wide = w.new_zeros(w.shape[0], 4 * k2, *w.shape[2:])
    for p in range(k2):
        wide[:, 4 * p : 4 * p + 3] = w[:, 3 * p : 3 * p + 3]
    state[name] = wide
    return state


def _config_record(config: TrainConfig) -> dict[str, Any]:
    return asdict(config)


def _pusher_record(model: nn.Module) -> dict[str, float]:
    return {
        "length": float(model.pusher_length),
        "thickness": float(model.pusher_thickness),
    }


def train_dynamics(
    data_path: str | Path,
    config: TrainConfig,
    model_config: ModelConfig | dict | None = None,
    out_dir: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    model_name: str = "nfd",
):
    """Train a fresh ``models.build_model(model_name, ...)`` (architecture ``model_config``:
    a ``ModelConfig`` for NFD, ``{"width", "latent"}`` for the DVF models, a ``DPIConfig``
    for the particle model, which trains on the object centres) on the HDF5 dataset at
    ``data_path``; returns (model, result)."""
    from ..data.dataset import TransitionDataset
    from ..models import PARTICLE_MODELS, build_model

    torch.manual_seed(config.seed)  # the model's initial weights
    ds = TransitionDataset(data_path)
    train_idx, val_idx = ds.split_by_episode(config.val_fraction, config.seed, config.dataset_rows)
    train_idx = subset_by_episode(ds, train_idx, config.max_transitions, config.seed)
    pusher = ds.pusher
    model = build_model(model_name, ds.grid, pusher, model_config)
    objects = model_name in PARTICLE_MODELS
    train = strided(load_transitions(ds, train_idx, objects), config.stride)
    val = strided(load_transitions(ds, val_idx, objects), config.stride)
    for k, path in enumerate(config.extra_data, start=1):
        more = TransitionDataset(path)
        check_same_data(ds, more)
        t_idx, v_idx = more.split_by_episode(config.val_fraction, config.seed)
        train = concat_transitions(
            [train, offset_ids(strided(load_transitions(more, t_idx, objects), config.stride), k)]
        )
        val = concat_transitions(
            [val, offset_ids(strided(load_transitions(more, v_idx, objects), config.stride), k)]
        )
    if config.whole_push:
        train, val = whole_pushes(train), whole_pushes(val)
    # which episodes it saw, so an evaluation on a grown dataset can hold out all the others
    model.training_info = {
        "dataset": str(data_path),
        "dataset_rows": len(ds),
        "data_pusher": dict(pusher),
        "stride": config.stride,
        "train_episodes": [int(e) for e in np.unique(train.episode)],
    }
    if config.extra_data:  # their episodes are offset_ids' (k * EXTRA_ID_OFFSET + episode)
        model.training_info["extra_datasets"] = [str(p) for p in config.extra_data]
    if config.whole_push:  # a push of any length in one step: the lengths it saw
        chord = (train.x_t1[:, :2] - train.x_t[:, :2]).norm(dim=-1)
        model.training_info.update(whole_push=True, push_lengths=[float(chord.min()),
                                                                  float(chord.max())])  # fmt: skip
    else:
        model.training_info.update(stride_record(pusher, config.stride, data_path))
    if progress:
        print(
            f"train: {len(train)} transitions, val: {len(val)} (episodes "
            f"{len(np.unique(train.episode))}/{len(np.unique(val.episode))}), "
            f"params {model.num_parameters()}",
            flush=True,
        )
    if config.init is not None:
        from ..models import load_model

        start = load_model(config.init, ds.grid)
        theirs, mine = (_architecture(m) for m in (start, model))
        if theirs == mine:
            model.load_state_dict(start.state_dict())
        elif _gains_obstacle_input(theirs, mine):
            model.load_state_dict(with_obstacle_input(start.state_dict(), model.config.stem))
        else:
            raise ValueError(f"--init {config.init}: another architecture ({theirs}, not {mine})")
    result = train_model(model, train, val, config, out_dir, resume, progress)
    return model, result
