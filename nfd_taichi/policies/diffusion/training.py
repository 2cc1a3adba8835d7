"""Imitation of the expert's pushes by denoising: the noise schedule, the loss, sampling and
the training loop of the policy.

As in Diffusion Policy: DDPM training (``diffusers.DDPMScheduler``, squared-cosine betas,
the noise predicted) with an exponential moving average of the weights
(``diffusers.training_utils.EMAModel``) that validates and ships; sampling by DDIM
(``diffusers.DDIMScheduler``, deterministic given the starting noise) in
``DiffusionConfig.sample_steps`` steps. Every sample is turned by a random angle
(``labels.training_batch``) and noised ``noise_draws`` times, the scene encoded once.
Validation: the noise-prediction MSE of the validation scenes' pushes at noise and levels
fixed by the seed, so epochs compare exactly; early stopping on it; deterministic for a
seed. The record also gives, for the best weights, how far sampled pushes land from the
expert's at several DDIM step counts (``sample_errors``).
"""

from __future__ import annotations

import functools
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F

from ...models.checkpoint import read_checkpoint, save_atomic
from ..transporter.checkpoint import json_ready
from .labels import dataset_tensors, training_batch
from .network import DiffusionConfig, DiffusionNet, num_parameters

if TYPE_CHECKING:
    from ...data.expert import ExpertDataset

CLIP_RANGE = 1.5  # |action| the denoised push is clipped to: the grid is [-1, 1]
SAMPLE_STEP_COUNTS = (2, 5, 10, 25, 100)  # DDIM step counts the record compares


@dataclass(frozen=True)
class DiffusionTrainConfig:
    """AdamW at ``lr`` (cosine decay to 0 over ``epochs``), ``batch_size`` pushes a step
    each noised ``noise_draws`` times, at most ``epochs`` epochs (or ``max_steps`` steps),
    stopped once the validation loss has not improved for ``patience`` epochs; EMA decay at
    most ``ema_decay``; ``val_fraction`` of the scenes held out; ``augment``: rotations."""

    epochs: int = 300
    batch_size: int = 64
    noise_draws: int = 4
    lr: float = 1e-3
    weight_decay: float = 1e-6
    ema_decay: float = 0.999
    val_fraction: float = 0.1
    patience: int = 30
    augment: bool = True
    seed: int = 0
    max_steps: int | None = None

    def __post_init__(self) -> None:
        if min(self.epochs, self.batch_size, self.noise_draws, self.patience) < 1:
            raise ValueError("epochs, batch_size, noise_draws and patience must be >= 1")
        if not (self.lr > 0 and 0 <= self.ema_decay < 1):
            raise ValueError(
                f"need lr > 0 and ema_decay in [0, 1), got {self.lr}, {self.ema_decay}"
            )
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be None or >= 1, got {self.max_steps}")


def train_scheduler(config: DiffusionConfig):
    """The DDPM noise schedule the policy trains on."""
    from diffusers import DDPMScheduler

    return DDPMScheduler(
        num_train_timesteps=config.train_steps, beta_schedule="squaredcos_cap_v2",
        prediction_type="epsilon", clip_sample=True, clip_sample_range=CLIP_RANGE,
    )  # fmt: skip


@functools.lru_cache(maxsize=16)
def ddim_scheduler(config: DiffusionConfig, steps: int):
    """The DDIM sampler of ``config``'s noise schedule in ``steps`` steps (kept: it holds no
    state between samples, and building it imports ``diffusers``, seconds on a first call)."""
    from diffusers import DDIMScheduler

    sched = DDIMScheduler.from_config(train_scheduler(config).config)
    sched.set_timesteps(int(steps))
    return sched


def sample_actions(
    net: DiffusionNet, x: torch.Tensor, n: int, g: torch.Generator, steps: int | None = None
) -> torch.Tensor:
    """``n`` pushes ``[B, n, ctrl, 2]`` (policy coordinates) for each scene of ``x [B, 3, H,
    W]``: DDIM from noise drawn from ``g`` in ``steps`` steps (None: the config's)."""
    cfg = net.config
    sched = ddim_scheduler(cfg, cfg.sample_steps if steps is None else int(steps))
    b = x.shape[0]
    with torch.no_grad():
        code = net.encode(x).repeat_interleave(n, 0)
        a = torch.randn(b * n, cfg.ctrl, 2, generator=g)
        for t in sched.timesteps:
            eps = net.noise(a, t.reshape(1), code)
            a = sched.step(eps, int(t), a).prev_sample
    return a.view(b, n, cfg.ctrl, 2)


def loss(net: DiffusionNet, sched, x, action, noise, t) -> torch.Tensor:
    """Mean squared error of the predicted noise: ``noise [B·K, ctrl, 2]`` added to each of
    ``action [B, ctrl, 2]`` ``K`` times at levels ``t [B·K]``."""
    k = noise.shape[0] // action.shape[0]
    code = net.encode(x).repeat_interleave(k, 0)
    clean = action.repeat_interleave(k, 0)
    noisy = sched.add_noise(clean, noise, t)
    return F.mse_loss(net.noise(noisy, t, code), noise)


def _validation_draws(rows, config: DiffusionConfig, k: int, seed: int):
    """Noise and levels fixed for the validation rows (the same every epoch)."""
    g = torch.Generator().manual_seed(seed + 1)
    n = len(rows) * k
    noise = torch.randn(n, config.ctrl, 2, generator=g)
    t = torch.randint(0, config.train_steps, (n,), generator=g)
    return noise, t


def _evaluate(net, sched, data, rows, draws, k: int, batch: int) -> float:
    noise, t = draws
    net.eval()
    total = 0.0
    with torch.no_grad():
        for i in range(0, len(rows), batch):
            r = torch.as_tensor(rows[i : i + batch])
            x, a = training_batch(data, r)
            sl = slice(i * k, (i + len(r)) * k)
            total += float(loss(net, sched, x, a, noise[sl], t[sl])) * len(r)
    return total / max(len(rows), 1)


def sample_errors(
    net: DiffusionNet, data: dict, rows, shape: tuple[int, int], resolution: float,
    seed: int, draws: int = 16, counts=SAMPLE_STEP_COUNTS,
) -> dict:  # fmt: skip
    """For each DDIM step count: the mean over ``rows`` of the distance (cm) from the
    expert's start and end to those of the nearest of ``draws`` sampled pushes, and of the
    mean sampled push's, and the share of samples inside the grid."""
    out = {}
    h, w = shape
    half = torch.tensor([h / 2, w / 2])
    r = torch.as_tensor(rows)
    x, a = training_batch(data, r)
    for steps in counts:
        if steps > net.config.train_steps:
            continue
        s = sample_actions(net, x, draws, torch.Generator().manual_seed(seed + 2), steps)
        ends = lambda v: torch.cat([v[..., 0, :], v[..., -1, :]], -1)  # noqa: E731
        d = (ends(s) - ends(a)[:, None]).view(len(r), draws, 2, 2) * half * resolution * 100
        dist = d.norm(dim=-1).mean(-1)  # [B, draws] cm, start and end averaged
        out[str(steps)] = {
            "nearest_cm": float(dist.min(1).values.mean()),
            "mean_cm": float(dist.mean()),
            "inside": float((s.abs() <= 1).all(-1).all(-1).float().mean()),
        }
    return out


def train_diffusion(
    ds: ExpertDataset,
    train: DiffusionTrainConfig | None = None,
    net_config: DiffusionConfig | None = None,
    out: str | os.PathLike | None = None,
    progress: bool = False,
    log: Callable[[dict], None] | None = None,
    extra: dict | None = None,
    resume: bool = False,
) -> tuple[DiffusionNet, dict]:
    """Train on an ``ExpertDataset`` (this module's docstring); returns the net with the best
    validation (EMA) weights and the run's record (``history``: one entry an epoch;
    ``extra`` merged in). ``out``: the checkpoint, rewritten (atomically) whenever the
    validation loss improves, and ``OUT.last`` after every epoch, from which ``resume``
    continues a stopped run exactly; ``log(entry)`` after each epoch. Denormals are
    flushed to zero while it trains, as for the Transporter (``transporter.train_transporter``),
    and kept again when it returns."""
    torch.set_flush_denormal(True)
    try:
        return _train(ds, train, net_config, out, progress, log, extra, resume)
    finally:  # the process's floats as they were (the flush is process-wide state)
        torch.set_flush_denormal(False)


def _train(ds, train, net_config, out, progress, log, extra, resume):
    from diffusers.training_utils import EMAModel
    from tqdm import tqdm

    from .checkpoint import save_policy

    train = train or DiffusionTrainConfig()
    net_config = net_config or DiffusionConfig()
    if not ds.grid.is_square or ds.grid.shape[0] % 8:
        raise ValueError(f"the policy trains on square grids of a side divisible by 8: {ds.grid}")
    torch.manual_seed(train.seed)
    g = torch.Generator().manual_seed(train.seed)
    net = DiffusionNet(net_config, ds.grid.shape)
    ema = EMAModel(net.parameters(), decay=train.ema_decay, use_ema_warmup=True, power=0.75)
    sched = train_scheduler(net_config)
    data = dataset_tensors(ds, net_config.ctrl)
    tr_rows, val_rows = ds.split_by_episode(train.val_fraction, train.seed)
    if len(tr_rows) == 0:
        raise ValueError(f"no training pushes in {ds.path}")
    if len(val_rows) == 0:  # one scene: validate on the training pushes
        val_rows = tr_rows
    k = train.noise_draws
    val_draws = _validation_draws(val_rows, net_config, k, train.seed)
    opt = torch.optim.AdamW(net.parameters(), lr=train.lr, weight_decay=train.weight_decay)
    steps_per_epoch = math.ceil(len(tr_rows) / train.batch_size)
    total = train.epochs * steps_per_epoch
    if train.max_steps is not None:
        total = min(total, train.max_steps)
    lr_at = lambda step: 0.5 * (1 + math.cos(math.pi * min(step, total) / total))  # noqa: E731
    history, best, best_state, since, step = [], math.inf, None, 0, 0
    record = {
        "train": asdict(train),
        "net": asdict(net_config),
        "parameters": num_parameters(net),
        "train_pushes": len(tr_rows),
        "val_pushes": len(val_rows),
        "route_fit_error_m": {
            "mean": float(data["fit_error"].mean()), "max": float(data["fit_error"].max())
        },
        "data": {"path": str(ds.path), "pushes": len(ds), "meta": ds.meta},
        **(extra or {}),
    }  # fmt: skip
    t0, first = time.time(), 0
    last = None if out is None else Path(f"{out}.last")
    settings = {"train": json_ready(asdict(train)), "net": json_ready(asdict(net_config)),
                "data": str(ds.path), "pushes": len(ds)}  # fmt: skip
    if resume:
        if last is None or not last.is_file():
            raise ValueError(f"--resume: no {last} to continue from")
        state = read_checkpoint(last)
        free = ("patience",)  # a more patient run continues this one
        strip = lambda s: {**s, "train": {a: b for a, b in s["train"].items() if a not in free}}  # noqa: E731
        if strip(state["run"]) != strip(settings):
            raise ValueError(f"--resume: {last} was another run ({state['run']}, not {settings})")
        net.load_state_dict(state["net_state"])
        ema.load_state_dict(state["ema"])
        opt.load_state_dict(state["optimizer"])
        g.set_state(state["generator"])
        history, best, since, step = state["history"], state["best"], state["since"], state["step"]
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
            x, a = training_batch(data, r, g if train.augment else None)
            noise = torch.randn(len(r) * k, net_config.ctrl, 2, generator=g)
            t = torch.randint(0, net_config.train_steps, (len(r) * k,), generator=g)
            for group in opt.param_groups:
                group["lr"] = train.lr * lr_at(step)
            value = loss(net, sched, x, a, noise, t)
            opt.zero_grad()
            value.backward()
            opt.step()
            ema.step(net.parameters())
            running += value.item() * len(r)
            count += len(r)
            step += 1
            if train.max_steps is not None and step >= train.max_steps:
                break
        ema.store(net.parameters())
        ema.copy_to(net.parameters())
        val = _evaluate(net, sched, data, val_rows, val_draws, k, 4 * train.batch_size)
        averaged = {name: v.detach().clone() for name, v in net.state_dict().items()}
        ema.restore(net.parameters())
        entry = {
            "epoch": epoch,
            "steps": step,
            "train_loss": running / max(count, 1),
            "val_loss": val,
            "seconds": round(time.time() - t0, 1),
        }
        history.append(entry)
        if log is not None:
            log(entry)
        if val < best - 1e-7:
            best, since, best_state = val, 0, averaged
            record.update(best_epoch=epoch, best_val_loss=best)
            if out is not None:
                save_policy(
                    out, net_config, ds.grid.shape, best_state, {**record, "history": history}
                )
        else:
            since += 1
        if last is not None:
            save_atomic(
                {"run": settings, "net_state": net.state_dict(), "ema": ema.state_dict(),
                 "optimizer": opt.state_dict(), "generator": g.get_state(), "history": history,
                 "best": best, "since": since, "step": step, "best_state": best_state,
                 "record_best": {key: record[key] for key in ("best_epoch", "best_val_loss")
                                 if key in record}},
                last,
            )  # fmt: skip
    if best_state is None:
        raise ValueError(f"the validation loss never became finite ({history[-1]['val_loss']})")
    net.load_state_dict(best_state)
    net.eval()
    record["history"] = history
    record["sample_errors"] = sample_errors(
        net, data, val_rows, ds.grid.shape, ds.grid.resolution, train.seed
    )
    if out is not None:  # the full learning curve with the best weights
        save_policy(out, net_config, ds.grid.shape, best_state, record)
    return net, record
