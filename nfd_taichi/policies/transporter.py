"""A Transporter-style push policy learned from the scripted expert's pushes (Zeng et al.
2020, Ravens' TransporterAgent, with push start and end in the place of pick and place).

Input: three channels on the workspace grid, the observed density field, the goal mask and
the obstacle mask (``[3, H, W]``). Two fully convolutional heads, each a small U-Net:

- attention: logits over push-start pixels ``[H, W]``; with ``TransporterConfig.symmetric``
  averaged over the four right-angle rotations of the input (rotated back), so rotating the
  input by 90° rotates the heatmap by 90° exactly; without (the default, a quarter of the
  cost) only rotation augmentation teaches it the symmetry;
- transport: key features of the scene ``[C, H, W]`` and query features cropped
  ``crop × crop`` around the start, rotated by each of ``rotations`` angles ``2πr/R``; their
  cross-correlation is logits over push-end pixels per rotation ``[R, H, W]``. Rotation ``r``
  is the push's heading (start to end) binned to ``R`` angles.

Training (``train_transporter``) is imitation as in Ravens: cross-entropy over start pixels
and over (rotation, end pixel), the transport fed the expert's start; every sample rotated
about the image centre by a random angle (field bilinear, masks nearest, labels with it;
the nearest right angle where a label would leave the image); early stopping on the
validation scenes' loss; deterministic for a seed. The checkpoint (``save_policy``,
``load_policy``) holds the config, the best weights, the learning curve and the data's
settings.

The planner (``TransporterPlanner``) plans gather, and split on the union of the goal zones
as its goal channel: a task the policy never saw, run to measure whether a model-free policy
transfers across tasks (spread has no goal mask to give it). It scores the top start pixels × the top end
pixels of each by log p(start) + log p(end | start), p(end | start) summed over the
rotations. A straight push's heading is its chord's, so the rotation shapes the score but
adds no choice; and with features that turn with the scene, turning the scene carries each
rotation's heatmap along without changing its index, so the index cannot follow an
absolute heading anyway (in Ravens it is the relative rotation of pick and place, zero for
a straight push). It executes the best
straight push from start to end whose waypoints pass the expert's constraints: inside the
workspace less the edge margin, length in the short or long group's range (lengthened by
starting farther back, cut at ``max_length``), spacing within ``PlannerConfig.spacing_range``,
yaw along the path and the blade (grown by the expert's clearance) never over an obstacle
pixel. ``proposals`` gives the top-k such pushes as start/end pairs: the draws that seed
NFD-Opt / NFD-Curve (``PlannerConfig.init = "transporter"``).
"""

from __future__ import annotations

import hashlib
import math
import os
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..grid import Grid
from ..planning import Plan, PlannerConfig, Task
from ..planning.config import planning_margin
from .base import Observation
from .expert import ExpertPlanner, _least_length, _Scene

CHECKPOINT_FORMAT = "nfd_taichi.transporter"
CHECKPOINT_VERSION = 1


@dataclass(frozen=True)
class TransporterConfig:
    """Architecture: ``rotations`` push headings, a ``crop``-pixel (odd) query crop,
    ``width`` channels at full resolution in each U-Net (twice that below), ``features``
    channels of the key and query features; ``symmetric``: the attention averaged over the
    four right-angle rotations."""

    rotations: int = 16
    crop: int = 13
    width: int = 12
    features: int = 8
    # off by default: four U-Net passes a step (measured 2.2x a training step's time on CPU)
    symmetric: bool = False

    def __post_init__(self) -> None:
        if self.rotations < 1 or self.crop < 1 or self.crop % 2 == 0:
            raise ValueError(
                f"need rotations >= 1 and an odd crop, got {self.rotations}, {self.crop}"
            )
        if self.width < 1 or self.features < 1:
            raise ValueError(f"need width, features >= 1, got {self.width}, {self.features}")


def _block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, 1),
        nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, 1, 1),
        nn.ReLU(inplace=True),
    )


class _UNet(nn.Module):
    """Three halvings (to 1/8 resolution) and back with skips; any side divisible by 8."""

    def __init__(self, cin: int, cout: int, width: int) -> None:
        super().__init__()
        w, w2 = width, 2 * width
        self.e0, self.e1 = _block(cin, w), _block(w, w2, 2)
        self.e2, self.e3 = _block(w2, w2, 2), _block(w2, w2, 2)
        self.d2, self.d1, self.d0 = _block(2 * w2, w2), _block(2 * w2, w2), _block(w2 + w, w)
        self.out = nn.Conv2d(w, cout, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        e0 = self.e0(x)
        e1 = self.e1(e0)
        e2 = self.e2(e1)
        e3 = self.e3(e2)

        def up(a, like):
            return F.interpolate(a, size=like.shape[-2:], mode="nearest")

        d2 = self.d2(torch.cat([up(e3, e2), e2], 1))
        d1 = self.d1(torch.cat([up(d2, e1), e1], 1))
        d0 = self.d0(torch.cat([up(d1, e0), e0], 1))
        return self.out(d0)


class TransporterNet(nn.Module):
    """The attention and transport heads (module docstring) on inputs ``[B, 3, H, W]``
    with ``H`` and ``W`` divisible by 8."""

    def __init__(self, config: TransporterConfig | None = None) -> None:
        super().__init__()
        self.config = config or TransporterConfig()
        c = self.config
        self.attend = _UNet(3, 1, c.width)
        self.key = _UNet(3, c.features, c.width)
        self.query = _UNet(3, c.features, c.width)

    def attention(self, x: torch.Tensor) -> torch.Tensor:
        """Start logits ``[B, H, W]``."""
        if not self.config.symmetric:
            return self.attend(x)[:, 0]
        dims = (-2, -1)
        out = [torch.rot90(self.attend(torch.rot90(x, k, dims)), -k, dims) for k in range(4)]
        return torch.stack(out).mean(0)[:, 0]

    def crops(self, q: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
        """Query features ``q [B, C, H, W]`` cropped round continuous pixel coordinates
        ``start [B, 2]`` (``(i, j)``, pixel centres at +0.5) and rotated by each angle:
        ``[B, R, C, K, K]`` (zeros outside the image)."""
        c = self.config
        b, ch, h, w = q.shape
        k = c.crop
        off = torch.arange(k, dtype=q.dtype, device=q.device) - k // 2
        du, dv = torch.meshgrid(off, off, indexing="ij")  # crop rows along i, columns along j
        theta = 2 * math.pi * torch.arange(c.rotations, dtype=q.dtype, device=q.device)
        theta = theta / c.rotations
        cos, sin = theta.cos()[:, None, None], theta.sin()[:, None, None]
        di = cos * du - sin * dv  # [R, K, K]: the crop's axes turned by theta in (i, j)
        dj = sin * du + cos * dv
        pi = start[:, 0, None, None, None] + di  # [B, R, K, K]
        pj = start[:, 1, None, None, None] + dj
        grid = torch.stack([2 * pj / w - 1, 2 * pi / h - 1], -1)  # grid_sample's (x=j, y=i)
        grid = grid.reshape(b, c.rotations * k, k, 2)
        out = F.grid_sample(q, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        return out.view(b, ch, c.rotations, k, k).transpose(1, 2)

    def transport(self, x: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
        """End logits ``[B, R, H, W]`` for starts ``start [B, 2]`` (continuous pixel
        coordinates, one a sample of ``x``)."""
        b, _, h, w = x.shape
        key, query = self.key(x), self.query(x)
        kernels = self.crops(query, start)  # [B, R, C, K, K]
        r, ch, k = kernels.shape[1], kernels.shape[2], kernels.shape[-1]
        out = F.conv2d(
            key.reshape(1, b * ch, h, w), kernels.reshape(b * r, ch, k, k), padding=k // 2, groups=b
        )
        return out.view(b, r, h, w)

    def transport_many(self, x: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
        """End logits ``[N, R, H, W]`` of ``N`` starts ``[N, 2]`` in one scene ``x [1, 3,
        H, W]`` (its features computed once)."""
        key, query = self.key(x), self.query(x)
        n = starts.shape[0]
        kernels = self.crops(query.expand(n, *query.shape[1:]), starts)
        r, ch, k = kernels.shape[1], kernels.shape[2], kernels.shape[-1]
        out = F.conv2d(key, kernels.reshape(n * r, ch, k, k), padding=k // 2)
        return out.view(n, r, *x.shape[-2:])


def num_parameters(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


# ---- inputs, labels and augmentation ------------------------------------------------------


def net_input(field_, goal_mask, obstacle_mask) -> torch.Tensor:
    """``[..., 3, H, W]`` float32: field, goal mask, obstacle mask (None: none)."""
    s = torch.as_tensor(np.asarray(field_), dtype=torch.float32)
    g = torch.as_tensor(np.asarray(goal_mask)).to(torch.float32)
    o = torch.zeros_like(s) if obstacle_mask is None else torch.as_tensor(np.asarray(obstacle_mask))
    return torch.stack([s, g.expand_as(s), o.to(torch.float32).expand_as(s)], -3)


def heading_bin(heading: torch.Tensor, rotations: int) -> torch.Tensor:
    """The rotation index ``[...]`` (long) of headings (rad)."""
    step = 2 * math.pi / rotations
    return torch.round(torch.remainder(heading, 2 * math.pi) / step).long() % rotations


def push_labels(grid: Grid, start: np.ndarray, end: np.ndarray) -> dict[str, torch.Tensor]:
    """Continuous pixel coordinates of the push starts and ends ``[N, 2]`` and their
    headings ``[N]`` (start to end; the start's yaw where they nearly coincide)."""
    s = torch.as_tensor(np.asarray(start), dtype=torch.float64)
    e = torch.as_tensor(np.asarray(end), dtype=torch.float64)
    chord = e[:, :2] - s[:, :2]
    heading = torch.where(chord.norm(dim=-1) > 1e-3, torch.atan2(chord[:, 1], chord[:, 0]), s[:, 2])
    return {
        "start": grid.world_to_pixel(s[:, :2]).float(),
        "end": grid.world_to_pixel(e[:, :2]).float(),
        "heading": heading.float(),
    }


def rotate_batch(
    x: torch.Tensor, start: torch.Tensor, end: torch.Tensor, heading: torch.Tensor, angle
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Inputs ``[B, 3, H, W]`` (square) and labels rotated by ``angle [B]`` (rad) about the
    image centre: the field bilinear, the masks nearest, start/end ``[B, 2]`` (continuous
    pixel coordinates) and headings with them. A right angle turns the image exactly as
    ``torch.rot90`` (``(i, j)`` to ``(-j, i)`` about the centre for +90°)."""
    b, _, h, w = x.shape
    cos, sin = angle.cos(), angle.sin()
    # output (x=j, y=i) in normalised coordinates samples the input at R(-angle) of it
    theta = torch.zeros(b, 2, 3, dtype=x.dtype)
    theta[:, 0, 0], theta[:, 0, 1] = cos, -sin
    theta[:, 1, 0], theta[:, 1, 1] = sin, cos
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    field_ = F.grid_sample(x[:, :1], grid, mode="bilinear", align_corners=False)
    masks = F.grid_sample(x[:, 1:], grid, mode="nearest", align_corners=False)
    centre = torch.tensor([h / 2, w / 2], dtype=start.dtype)

    def turn(p):
        d = p - centre
        c, s = cos[:, None].to(p.dtype), sin[:, None].to(p.dtype)
        return centre + torch.cat([c * d[:, :1] - s * d[:, 1:], s * d[:, :1] + c * d[:, 1:]], 1)

    return torch.cat([field_, masks], 1), turn(start), turn(end), heading + angle.to(heading.dtype)


def augment_angles(start: torch.Tensor, end: torch.Tensor, shape, g: torch.Generator):
    """A random angle ``[B]`` a sample, replaced by its nearest right angle where the
    rotated start or end would leave the image (a right angle keeps both inside)."""
    b = start.shape[0]
    angle = torch.rand(b, generator=g, dtype=torch.float64) * 2 * math.pi
    h, w = shape
    centre = torch.tensor([h / 2, w / 2], dtype=torch.float64)
    inside = torch.ones(b, dtype=torch.bool)
    for p in (start.double(), end.double()):
        d = p - centre
        c, s = angle.cos()[:, None], angle.sin()[:, None]
        q = centre + torch.cat([c * d[:, :1] - s * d[:, 1:], s * d[:, :1] + c * d[:, 1:]], 1)
        inside &= ((q >= 0) & (q < torch.tensor([h, w]))).all(1)
    snapped = torch.round(angle / (math.pi / 2)) * (math.pi / 2)
    return torch.where(inside, angle, snapped).float()


def _pixel_index(p: torch.Tensor, shape) -> torch.Tensor:
    """Flat index ``[B]`` of the pixels holding continuous coordinates ``p [B, 2]``."""
    h, w = shape
    i = p[:, 0].floor().long().clamp(0, h - 1)
    j = p[:, 1].floor().long().clamp(0, w - 1)
    return i * w + j


def losses(net: TransporterNet, x, start, end, heading) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean cross-entropy of the attention over start pixels and of the transport (fed the
    expert's start, at its pixel centre) over (rotation, end pixel)."""
    h, w = x.shape[-2:]
    b = x.shape[0]
    att = net.attention(x).reshape(b, -1)
    start_idx = _pixel_index(start, (h, w))
    centre = torch.stack([start_idx // w, start_idx % w], 1).to(x.dtype) + 0.5
    tr = net.transport(x, centre).reshape(b, -1)
    target = heading_bin(heading, net.config.rotations) * (h * w) + _pixel_index(end, (h, w))
    return F.cross_entropy(att, start_idx), F.cross_entropy(tr, target)


# ---- training ------------------------------------------------------------------------------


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


def dataset_tensors(ds) -> dict[str, torch.Tensor]:
    """The fields, masks (bool) and labels of an ``ExpertDataset``; ``batch_input`` makes
    the inputs of some rows (masks stay a byte a pixel until then)."""
    return {
        "field": torch.as_tensor(ds.field, dtype=torch.float32),
        "goal": torch.as_tensor(ds.goal_mask, dtype=torch.bool),
        "obstacle": torch.as_tensor(ds.obstacle_mask, dtype=torch.bool),
        **push_labels(ds.grid, ds.start, ds.end),
    }


def batch_input(data: dict, rows: torch.Tensor) -> torch.Tensor:
    """Inputs ``[B, 3, H, W]`` of ``rows`` of ``dataset_tensors``."""
    f, g, o = data["field"][rows], data["goal"][rows], data["obstacle"][rows]
    return torch.stack([f, g.to(f.dtype), o.to(f.dtype)], 1)


def training_batch(data: dict, rows: torch.Tensor, g: torch.Generator | None = None):
    """``(input, start, end, heading)`` of the pushes ``rows`` of ``dataset_tensors``, each
    rotated by a random angle drawn from ``g`` (``augment_angles``; none without ``g``)."""
    x, s, e, hd = (
        batch_input(data, rows),
        data["start"][rows],
        data["end"][rows],
        data["heading"][rows],
    )
    if g is None:
        return x, s, e, hd
    return rotate_batch(x, s, e, hd, augment_angles(s, e, x.shape[-2:], g))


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
            label = _pixel_index(start, (h, w))
            hits += int((pred == label).sum())
            start_err += float(_pixel_distance(pred, label, w).sum())
            centre = torch.stack([label // w, label % w], 1).to(x.dtype) + 0.5
            ends = torch.logsumexp(net.transport(x, centre).flatten(2), 1).argmax(1)
            end_err += float(_pixel_distance(ends, _pixel_index(end, (h, w)), w).sum())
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
    ds,
    train: PolicyTrainConfig | None = None,
    net_config: TransporterConfig | None = None,
    out: str | os.PathLike | None = None,
    progress: bool = False,
    log=None,
    extra: dict | None = None,
    resume: bool = False,
) -> tuple[TransporterNet, dict]:
    """Train on an ``ExpertDataset`` (module docstring); returns the net with the best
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
        from ..models.checkpoint import read_checkpoint

        state = read_checkpoint(last)
        mine = {"train": _plain(asdict(train)), "net": _plain(asdict(net_config)),
                "data": str(ds.path)}  # fmt: skip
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
            from ..models.checkpoint import save_atomic

            save_atomic(
                {"run": {"train": _plain(asdict(train)), "net": _plain(asdict(net_config)),
                         "data": str(ds.path)},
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


# ---- checkpoints ---------------------------------------------------------------------------


def policy_costs(paths) -> list[dict]:
    """What each policy checkpoint cost to make: its tag (``checkpoint_tag``), the expert
    pushes it trained and validated on, parameters, epochs, best epoch (counted from 1, as
    the dynamics runs count theirs) and loss, seconds."""
    out = []
    for path in paths:
        _, rec = load_policy(path)
        history = rec.get("history", [])
        best = rec.get("best_epoch")
        out.append({
            "path": str(path), "tag": checkpoint_tag(path),
            "train_pushes": rec["train_pushes"], "val_pushes": rec["val_pushes"],
            "parameters": rec["parameters"], "epochs": len(history),
            "best_epoch": None if best is None else best + 1,
            "best_val_loss": rec.get("best_val_loss"),
            "seconds": history[-1]["seconds"] if history else 0.0,
        })  # fmt: skip
    return out


def save_policy(path, net_config: TransporterConfig, state: dict, record: dict) -> None:
    """Write a policy checkpoint atomically: format, version, config, weights and the
    training record (learning curve, data settings)."""
    from ..models.checkpoint import save_atomic

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    ckpt = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "config": asdict(net_config),
        "state_dict": {k: v.detach().cpu() for k, v in state.items()},
        "training": _plain(record),
    }
    save_atomic(ckpt, path)


def _plain(obj):
    """``obj`` as JSON-ready types (``torch.load(weights_only=True)`` reads them)."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, (np.integer, np.floating)):
        return obj.item()
    return obj


def load_policy(path) -> tuple[TransporterNet, dict]:
    """``(net in eval mode, training record)`` of a policy checkpoint; ``ValueError`` where
    the file is missing, damaged or not a policy checkpoint."""
    from ..models.checkpoint import read_checkpoint

    if path is None:
        raise ValueError("the transporter policy needs a checkpoint (--policy-checkpoint)")
    ckpt = read_checkpoint(path)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a transporter policy checkpoint")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise ValueError(
            f"{path}: policy checkpoint version {ckpt.get('version')!r}, this code reads "
            f"{CHECKPOINT_VERSION}"
        )
    try:
        names = {f.name for f in fields(TransporterConfig)}
        net = TransporterNet(TransporterConfig(**{k: ckpt["config"][k] for k in names}))
        net.load_state_dict(ckpt["state_dict"])
    except (KeyError, TypeError, RuntimeError) as e:
        raise ValueError(f"{path}: policy checkpoint does not fit the network: {e}") from e
    for p in net.parameters():
        p.requires_grad_(False)
    return net.eval(), dict(ckpt.get("training", {}))


_TAGS: dict[tuple, str] = {}


def checkpoint_tag(path) -> str:
    """The first 8 hex digits of the checkpoint file's SHA-256 (``ValueError`` if it is
    missing): run keys name the policy by its bytes, not its path."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"policy checkpoint {path} does not exist")
    st = p.stat()
    key = (str(p.resolve()), st.st_mtime_ns, st.st_size)
    if key not in _TAGS:
        _TAGS[key] = hashlib.sha256(p.read_bytes()).hexdigest()[:8]
    return _TAGS[key]


# ---- the planner ---------------------------------------------------------------------------


WIDENING = (1, 4, 16)  # the starts and ends scored, × the planner's, until k pushes pass


class _Scores:
    """One scene's policy scores: log p(start) over the allowed start pixels, and each
    start's log p(end | start) computed the first time a set of pairs includes it."""

    def __init__(self, net, x, xy, att, allowed: int, width: int) -> None:
        self.net, self.x, self.xy, self.att = net, x, xy, att
        self.allowed, self.width = allowed, width
        self.ends_of: dict[int, torch.Tensor] = {}  # start pixel -> log p(end | start) [H·W]

    def pairs(self, starts: int, ends: int) -> list:
        """``(log-probability, start xy, end xy)`` of the ``starts`` best start pixels × the
        ``ends`` best end pixels of each, best first."""
        w = self.width
        with torch.no_grad():
            top = torch.topk(self.att, min(starts, self.allowed or 1))
            new = [i for i in top.indices.tolist() if i not in self.ends_of]
            if new:
                idx = torch.tensor(new)
                ij = torch.stack([idx // w, idx % w], 1).to(torch.float32) + 0.5
                tr = self.net.transport_many(self.x, ij)  # [S, R, H, W]
                tr = torch.log_softmax(tr.flatten(1), 1).view(len(new), tr.shape[1], -1)
                # p(end | start): summed over the rotations (the push's heading is its chord's)
                self.ends_of.update(zip(new, torch.logsumexp(tr, 1), strict=True))
            tr = torch.stack([self.ends_of[i] for i in top.indices.tolist()])
            best = torch.topk(tr, min(ends, tr.shape[1]), dim=1)
        out = []
        for si, start in enumerate(top.indices.tolist()):
            s_xy = self.xy[start].numpy()
            for v, idx in zip(best.values[si].tolist(), best.indices[si].tolist(), strict=True):
                out.append((float(top.values[si]) + v, s_xy, self.xy[idx].numpy()))
        out.sort(key=lambda c: -c[0])
        return out


@dataclass(frozen=True)
class TransporterPlanner:
    """The learned push policy behind the planner interface (module docstring). Lengths in
    metres; ``starts`` start pixels × ``ends`` end pixels of each are scored."""

    net: TransporterNet
    pusher_length: float = 0.05
    pusher_thickness: float = 0.01
    starts: int = 8
    ends: int = 16
    record: dict = field(default_factory=dict, compare=False, repr=False)
    # split: the goal channel holds both zones (the trained task is gather)
    tasks: ClassVar[tuple[str, ...]] = ("gather", "split")
    model_label: ClassVar[str] = "none (learned policy)"

    @classmethod
    def for_model(cls, model, cfg: PlannerConfig | None = None) -> TransporterPlanner:
        """The policy of ``cfg.policy_checkpoint`` pushing the blade ``model`` renders
        (``ValueError`` without a checkpoint, or for a missing or damaged one)."""
        net, record = load_policy(None if cfg is None else cfg.policy_checkpoint)
        return cls(net, float(model.pusher_length), float(model.pusher_thickness), record=record)

    @property
    def geometry(self) -> ExpertPlanner:
        """The expert's blade geometry and push helpers for this blade."""
        return ExpertPlanner(self.pusher_length, self.pusher_thickness)

    def scores(self, obs: Observation, task: Task, cfg: PlannerConfig):
        """The policy's scores of one scene (``_Scores``: the attention computed here, each
        start's end scores when first asked for) and the scene the checks run on."""
        if task.kind not in self.tasks:
            raise ValueError(
                f"the transporter policy plans {', '.join(self.tasks)} only, not {task.kind!r}"
            )
        grid = task.grid
        h, w = grid.shape
        if h % 8 or w % 8:
            raise ValueError(f"the policy runs on grids of sides divisible by 8, not {grid}")
        margin = planning_margin(self, cfg)
        scene = _Scene.of(task, np.zeros((0, 2)), 0.0, margin)
        x = net_input(obs.field, task.goal_mask, task.obstacle_mask)[None]
        with torch.no_grad():
            att = torch.log_softmax(self.net.attention(x).flatten(), 0)
            X, Y = (a.flatten() for a in grid.pixel_centers(torch.float64))
            xy = torch.stack([X, Y], 1)
            ok = torch.as_tensor(scene.inside(xy.numpy()))
            if task.obstacle_mask is not None:
                ok &= ~task.obstacle_mask.flatten()
            att = att.masked_fill(~ok, -math.inf)
        return _Scores(self.net, x, xy, att, int(ok.sum()), w), scene

    def candidates(
        self, obs: Observation, task: Task, cfg: PlannerConfig, starts: int | None = None,
        ends: int | None = None,
    ):  # fmt: skip
        """The pushes of the ``starts`` best start pixels × the ``ends`` best end pixels of
        each (default: the planner's), scored ``(log-probability, start xy, end xy)``, best
        first, and the scene the checks run on."""
        scores, scene = self.scores(obs, task, cfg)
        return scores.pairs(self.starts if starts is None else int(starts),
                            self.ends if ends is None else int(ends)), scene  # fmt: skip

    def _straight(self, scene: _Scene, start: np.ndarray, end: np.ndarray, cfg: PlannerConfig):
        """``(vertices [2, 2], waypoints [T, 3])`` of the straight push from ``start`` towards
        ``end`` with the length in range and every check passed, or None."""
        geo = self.geometry
        d = end - start
        length = float(np.hypot(*d))
        if length < 1e-6:
            return None
        u = d / length
        least = _least_length(cfg, length)
        if length < least:  # start farther back, where the table allows
            start = end - least * u
            if not scene.inside(start[None]).all():
                start = np.clip(start, scene.lo, scene.hi)
                end = start + least * u
        length = float(np.clip(np.hypot(*(end - start)), least, cfg.max_length))
        end = start + length * u
        vertices = np.stack([start, end])
        if not scene.inside(vertices).all():
            return None
        wp = ExpertPlanner._waypoints(geo, list(vertices), cfg)
        if (
            len(scene.obstacle)
            and geo.blade_hits(geo.swept(wp), scene.obstacle, geo.clearance).any()
        ):
            return None
        return vertices, wp

    def pushes(self, obs: Observation, task: Task, cfg: PlannerConfig, k: int) -> list:
        """The ``k`` best pushes that pass the checks: ``(log-probability, vertices,
        waypoints)``, best first (fewer where fewer pass)."""
        checked: dict = {}  # (start, end) -> the push, or None where it fails the checks
        scores, scene = self.scores(obs, task, cfg)
        # where too few of the best pushes pass (a straight push round an obstacle), widen
        # the starts and ends scored: the policy's best pushes among those that pass
        for widen in WIDENING:
            found = []
            for score, s, e in scores.pairs(self.starts * widen, self.ends * widen):
                key = (*s.tolist(), *e.tolist())
                if key not in checked:
                    checked[key] = self._straight(scene, s, e, cfg)
                if checked[key] is not None:
                    found.append((score, *checked[key]))
                    if len(found) >= k:
                        return found
        return found

    def proposals(self, obs: Observation, task: Task, cfg: PlannerConfig, k: int) -> torch.Tensor:
        """Start/end points ``[n, 2, 2]`` (n ≤ k) of the ``k`` best pushes: NFD's seeds."""
        found = self.pushes(obs, task, cfg, k)
        if not found:
            return torch.zeros(0, 2, 2)
        return torch.as_tensor(np.stack([v for _, v, _ in found]), dtype=torch.float32)

    def plan(
        self, obs: Observation, task: Task, cfg: PlannerConfig, seed: int | None = None
    ) -> Plan:
        """The best push that passes the checks (deterministic: the seed is part of the
        interface only); where none does, the expert's shortest push at the centre
        (``feasible`` False)."""
        t0 = time.perf_counter()
        found = self.pushes(obs, task, cfg, 1)
        feasible = bool(found)
        if found:
            _, vertices, wp = found[0]
        else:
            scene = _Scene.of(task, np.zeros((0, 2)), 0.0, planning_margin(self, cfg))
            vertices, wp = self.geometry._fallback(scene, cfg)
        return Plan(
            waypoints=torch.as_tensor(wp, dtype=torch.float32),
            control_points=torch.as_tensor(vertices, dtype=torch.float32),
            predicted_cost=None,
            initial_cost=None,
            planning_time=time.perf_counter() - t0,
            feasible=feasible,
        )
