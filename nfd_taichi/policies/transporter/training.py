"""Imitation of the expert's pushes: the losses and the training loop of the policy.

As in Ravens: cross-entropy over start pixels and over (rotation, end pixel), the transport
fed the expert's start; every sample rotated by a random angle (``labels.augment_angles``);
early stopping on the validation scenes' loss; deterministic for a seed. The checkpoint
(``checkpoint.save_policy``) holds the config, the best weights, the learning curve and the
data's settings.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F

from ...models.checkpoint import read_checkpoint, save_atomic
from .checkpoint import json_ready, save_policy
from .labels import batch_input, dataset_tensors, heading_bin, pixel_index, training_batch
from .network import TransporterConfig, TransporterNet, num_parameters

if TYPE_CHECKING:
    from ...data.expert import ExpertDataset


@dataclass(frozen=True)
class PolicyTrainConfig:
    """Imitation training: Adam at ``lr``, ``batch_size`` pushes, at most ``epochs`` epochs
    (or ``max_steps`` steps), stopped once the validation loss has not improved for
    ``patience`` epochs; ``val_fraction`` of the scenes held out; ``augment``: random
    rotations."""

    epochs: int = 60
    batch_size: int = 16
    lr: float = 1e-3
    weight_decay: float = 1e-5
    val_fraction: float = 0.1
    patience: int = 6
    augment: bool = True
    seed: int = 0
    max_steps: int | None = None

    def __post_init__(self) -> None:
        if min(self.epochs, self.batch_size, self.patience) < 1 or not self.lr > 0:
            raise ValueError("epochs, batch_size and patience must be >= 1 and lr > 0")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be None or >= 1, got {self.max_steps}")


def losses(
    net: TransporterNet,
    x: torch.Tensor,
    start: torch.Tensor,
    end: torch.Tensor,
    heading: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean cross-entropy of the attention over start pixels and of the transport (fed the
    expert's start, at its pixel centre) over (rotation, end pixel)."""
    h, w = x.shape[-2:]
    b = x.shape[0]
    att = net.attention(x).reshape(b, -1)
    start_idx = pixel_index(start, (h, w))
    centre = torch.stack([start_idx // w, start_idx % w], 1).to(x.dtype) + 0.5
    tr = net.transport(x, centre).reshape(b, -1)
    target = heading_bin(heading, net.config.rotations) * (h * w) + pixel_index(end, (h, w))
    return F.cross_entropy(att, start_idx), F.cross_entropy(tr, target)


def _evaluate(net: TransporterNet, data: dict, rows: np.ndarray, batch: int) -> dict:
    """Mean losses over ``rows``, the share of starts predicted to the pixel, and the mean
    distance (pixels) of the predicted start and, from the expert's start, end (argmax of
    the end probability summed over rotations) to the expert's."""
    net.eval()
    total_a = total_t = start_err = end_err = 0.0
    hits = 0
    with torch.no_grad():
        for i in range(0, len(rows), batch):
            r = torch.as_tensor(rows[i : i + batch])
            x, start, end = batch_input(data, r), data["start"][r], data["end"][r]
            h, w = x.shape[-2:]
            la, lt = losses(net, x, start, end, data["heading"][r])
            total_a += float(la) * len(r)
            total_t += float(lt) * len(r)
            pred = net.attention(x).flatten(1).argmax(1)
            label = pixel_index(start, (h, w))
            hits += int((pred == label).sum())
            start_err += float(_pixel_distance(pred, label, w).sum())
            centre = torch.stack([label // w, label % w], 1).to(x.dtype) + 0.5
            ends = torch.logsumexp(net.transport(x, centre).flatten(2), 1).argmax(1)
            end_err += float(_pixel_distance(ends, pixel_index(end, (h, w)), w).sum())
    n = max(len(rows), 1)
    return {
        "attention_loss": total_a / n,
        "transport_loss": total_t / n,
        "loss": (total_a + total_t) / n,
        "start_pixel_accuracy": hits / n,
        "start_error_px": start_err / n,
        "end_error_px": end_err / n,
    }


def _pixel_distance(a: torch.Tensor, b: torch.Tensor, w: int) -> torch.Tensor:
    """Euclidean distance (pixels) between flat pixel indices ``a`` and ``b``."""
    return torch.hypot((a // w - b // w).double(), (a % w - b % w).double())


def train_transporter(
    ds: ExpertDataset,
    train: PolicyTrainConfig | None = None,
    net_config: TransporterConfig | None = None,
    out: str | os.PathLike | None = None,
    progress: bool = False,
    log: Callable[[dict], None] | None = None,
    extra: dict | None = None,
    resume: bool = False,
) -> tuple[TransporterNet, dict]:
    """Train on an ``ExpertDataset`` (this module's docstring); returns the net with the best
    validation weights and the run's record (``history``: one entry an epoch; ``extra``
    merged in, e.g. the command). ``out``: the checkpoint, rewritten (atomically) whenever
    the validation loss improves, and ``OUT.last`` after every epoch (weights, optimiser,
    shuffling state), from which ``resume`` continues a stopped run exactly; ``log(entry)``
    after each epoch.

    Denormals are flushed to zero from here on (``torch.set_flush_denormal``), as a Taichi
    kernel leaves the thread that runs it: as the policy trains, its gradients fill with
    floats below 1.2e-38, each a slow path for the CPU (a training step from trained
    weights, both ways: ``benchmark.py --only models --policy-checkpoint``)."""
    torch.set_flush_denormal(True)
    return _train_transporter(ds, train, net_config, out, progress, log, extra, resume)


def _run_settings(
    train: PolicyTrainConfig, net_config: TransporterConfig, ds: ExpertDataset
) -> dict:
    """The settings ``OUT.last`` records and a resumed run must share (``epochs`` and
    ``patience`` aside)."""
    return {
        "train": json_ready(asdict(train)),
        "net": json_ready(asdict(net_config)),
        "data": str(ds.path),
    }


def _train_transporter(ds, train, net_config, out, progress, log, extra, resume):
    from tqdm import tqdm

    train = train or PolicyTrainConfig()
    net_config = net_config or TransporterConfig()
    if ds.grid.shape[0] != ds.grid.shape[1] or ds.grid.shape[0] % 8:
        raise ValueError(f"the policy trains on square grids of a side divisible by 8: {ds.grid}")
    torch.manual_seed(train.seed)
    g = torch.Generator().manual_seed(train.seed)
    net = TransporterNet(net_config)
    data = dataset_tensors(ds)
    tr_rows, val_rows = ds.split_by_episode(train.val_fraction, train.seed)
    if len(tr_rows) == 0:
        raise ValueError(f"no training pushes in {ds.path}")
    if len(val_rows) == 0:  # one scene: validate on the training pushes
        val_rows = tr_rows
    opt = torch.optim.Adam(net.parameters(), lr=train.lr, weight_decay=train.weight_decay)
    history, best, best_state, since, step = [], math.inf, None, 0, 0
    record = {
        "train": asdict(train),
        "net": asdict(net_config),
        "parameters": num_parameters(net),
        "train_pushes": len(tr_rows),
        "val_pushes": len(val_rows),
        "data": {"path": str(ds.path), "meta": ds.meta},
        **(extra or {}),
    }
    t0, first = time.time(), 0
    last = None if out is None else Path(f"{out}.last")
    if resume:
        if last is None or not last.is_file():
            raise ValueError(f"--resume: no {last} to continue from")
        state = read_checkpoint(last)
        mine = _run_settings(train, net_config, ds)
        free = ("epochs", "patience")  # a longer or more patient run continues this one
        theirs = {**state["run"], "train": {k: v for k, v in state["run"]["train"].items()
                                            if k not in free}}  # fmt: skip
        mine["train"] = {k: v for k, v in mine["train"].items() if k not in free}
        if theirs != mine:
            raise ValueError(f"--resume: {last} was another run ({theirs}, not {mine})")
        net.load_state_dict(state["net_state"])
        opt.load_state_dict(state["optimizer"])
        g.set_state(state["generator"])
        history, best, since, step = (
            list(state["history"]),
            state["best"],
            state["since"],
            state["step"],
        )
        best_state = state["best_state"]
        record.update(state["record_best"])
        first = len(history)
        t0 -= history[-1]["seconds"] if history else 0.0
    for epoch in range(first, train.epochs):
        if history and (since >= train.patience
                        or (train.max_steps is not None and step >= train.max_steps)):  # fmt: skip
            break
        net.train()
        order = tr_rows[torch.randperm(len(tr_rows), generator=g).numpy()]
        running, count = 0.0, 0
        bar = tqdm(range(0, len(order), train.batch_size), disable=not progress, leave=False)
        for i in bar:
            r = torch.as_tensor(order[i : i + train.batch_size])
            x, s, e, hd = training_batch(data, r, g if train.augment else None)
            la, lt = losses(net, x, s, e, hd)
            loss = la + lt
            opt.zero_grad()
            loss.backward()
            opt.step()
            running += loss.item() * len(r)
            count += len(r)
            step += 1
            if train.max_steps is not None and step >= train.max_steps:
                break
        val = _evaluate(net, data, val_rows, 4 * train.batch_size)
        entry = {
            "epoch": epoch,
            "steps": step,
            "train_loss": running / max(count, 1),
            **{f"val_{k}": v for k, v in val.items()},
            "seconds": round(time.time() - t0, 1),
        }
        history.append(entry)
        if log is not None:
            log(entry)
        if val["loss"] < best - 1e-6:
            best, since = val["loss"], 0
            best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
            record.update(best_epoch=epoch, best_val_loss=best)
            if out is not None:
                save_policy(out, net_config, best_state, {**record, "history": history})
        else:
            since += 1
        if last is not None:
            save_atomic(
                {"run": _run_settings(train, net_config, ds),
                 "net_state": net.state_dict(), "optimizer": opt.state_dict(),
                 "generator": g.get_state(), "history": history, "best": best, "since": since,
                 "step": step, "best_state": best_state,
                 "record_best": {k: record[k] for k in ("best_epoch", "best_val_loss")
                                 if k in record}},
                last,
            )  # fmt: skip
    if best_state is None:
        raise ValueError(f"the validation loss never became finite ({history[-1]['val_loss']})")
    net.load_state_dict(best_state)
    record["history"] = history
    if out is not None:  # the full learning curve with the best weights
        save_policy(out, net_config, best_state, record)
    return net.eval(), record
