"""Prediction accuracy against training-set size (paper Fig. 4a): every model trained on
nested subsets of the training transitions and scored by ``prediction.evaluate_model``.

The comparison trains each model on the first ``size`` training transitions (whole episodes,
nested subsets) for the same fixed number of gradient steps, batch and learning rate, or each
to convergence; results are written to the result file as they finish, and a rerun with the
same settings skips finished entries. A model trained to convergence checkpoints every epoch
in a run folder beside the result file, so a rerun also resumes a training that was cut off.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from ..atomic_io import atomic_write_json
from ..models import MODELS, build_model
from ..models.checkpoint import model_stride
from ..training.data import load_transitions, strided, subset_by_episode
from ..training.loop import TrainConfig, stride_record, train_model
from .prediction import evaluate_model, identity_baseline


def check_same_recording(dataset, other) -> None:
    """``ValueError`` unless ``other`` was recorded on ``dataset``'s grid with its pusher
    (a model trained on one is scored on the other)."""
    if other.grid != dataset.grid or other.pusher != dataset.pusher:
        raise ValueError(
            f"{other.path} was recorded on {other.grid} with pusher {other.pusher}, "
            f"{dataset.path} on {dataset.grid} with {dataset.pusher}"
        )


def prediction_sweep(
    dataset,
    sizes: list[int],
    models: list[str],
    train: TrainConfig,
    state_path: str | Path | None = None,
    log: Callable[[str], None] = print,
    architectures: dict | None = None,
    runs: str | Path | None = None,
    lrs: dict[str, float] | None = None,
    augmented: list[str] | None = None,
    test=None,
) -> dict:
    """Train every model of ``models`` on the first ``size`` training transitions (nested
    subsets), each prediction spanning ``train.stride`` recorded steps, and evaluate it on
    the held-out episodes: ``train.max_steps`` Adam steps each, or, with ``train.patience``,
    to convergence: a tenth of the subset's episodes held back for early stopping (never
    the evaluation's), the best of them kept, with the learning curve. ``architectures``:
    the ``build_model`` config of each model name; ``lrs``: a model's own learning rate in
    place of ``train.lr`` (the one chosen for it on validation); ``augmented``: the models
    trained with the 8 symmetries of the square (None: every model if ``train.augment``);
    ``test``: a second ``TransitionDataset`` (a file no model trained on) whose every row
    is the evaluation, in place of the held-out episodes.

    With ``state_path`` the results so far are kept there (``{"settings", "results"}``,
    atomically after each model) and a rerun with the same settings resumes; a model trained
    to convergence checkpoints each epoch in ``RUNS/MODEL@SIZE`` (``runs``; default
    ``STATE_runs`` beside ``state_path``) and a rerun continues its training from there."""
    bad = [m for m in models if m not in MODELS]
    if bad or any(n < 1 for n in sizes):
        raise ValueError(f"models must be among {MODELS} and sizes positive, got {models}, {sizes}")
    augmented = sorted(models if train.augment else []) if augmented is None else sorted(augmented)
    if any(m not in MODELS for m in augmented):
        raise ValueError(f"augmented models must be among {MODELS}, got {augmented}")
    lrs = dict(lrs or {})
    if any(m not in MODELS or not lr > 0 for m, lr in lrs.items()):
        raise ValueError(f"lrs must map models among {MODELS} to positive rates, got {lrs}")
    k = int(train.stride)
    span = stride_record(dataset.pusher, k, dataset.path)
    train_idx, val_idx = dataset.split_by_episode(train.val_fraction, train.seed)
    scored = dataset if test is None else test  # where every model is evaluated
    if test is not None:
        check_same_recording(dataset, test)
        val_idx = np.arange(len(test))
    val = load_transitions(scored, val_idx)
    settings = {
        "data": os.path.abspath(dataset.path),
        "steps": train.max_steps,
        "batch_size": train.batch_size,
        "lr": train.lr,
        "seed": train.seed,
        "val_fraction": train.val_fraction,
        **({"patience": train.patience, "epochs": train.epochs} if train.patience else {}),
        **({"augment": augmented} if augmented else {}),
        **({"test_data": os.path.abspath(test.path)} if test is not None else {}),
        **({"stride": k} if k > 1 else {}),
        **({"lrs": lrs} if lrs else {}),
        **({"architectures": architectures} if architectures else {}),
    }
    results: dict = {}
    state = Path(state_path) if state_path is not None else None
    if state is not None and state.exists():
        old = json.loads(state.read_text())
        if old.get("settings") == settings:
            results = old["results"]
            log(f"resuming: {sorted(results)} already done")
    run_root = sweep_runs(state, runs)
    if "identity" not in results:  # over the same spans as the models' predictions
        results["identity"] = identity_baseline(scored, val_idx, strided(val, k), k)
    for size in sizes:
        rows = subset_by_episode(dataset, train_idx, size, train.seed)
        data = strided(load_transitions(dataset, rows), k)
        for name in models:
            key = f"{name}@{size}"
            if key in results:
                continue
            torch.manual_seed(train.seed)
            model = build_model(name, dataset.grid, dataset.pusher, (architectures or {}).get(name))
            model.training_info = dict(span)
            cfg = replace(train, lr=lrs.get(name, train.lr), augment=name in augmented)
            curve = None
            if cfg.patience:
                run = None if run_root is None else run_root / key
                model, curve = _train_to_convergence(model, dataset, rows, cfg, run)
                seconds = sum(r["seconds"] for r in curve)  # every epoch, across reruns
            else:
                history = train_model(model, data, None, cfg, progress=False)["history"]
                seconds = sum(r["seconds"] for r in history)
            res = evaluate_model(model, scored, val_idx, val)
            if curve is not None:
                res["learning_curve"] = curve
            res.update(
                stride=model_stride(model),
                lr=cfg.lr,
                augment=cfg.augment,
                train_transitions=len(data),
                params=int(model.num_parameters()),
                train_seconds=round(seconds, 1),
            )
            results[key] = res
            log(f"{key} {json.dumps(res)}")
            if state is not None:
                atomic_write_json(state, {"settings": settings, "results": results})
    return {"settings": settings, "results": results}


def sweep_runs(state_path: str | Path | None, runs: str | Path | None) -> Path | None:
    """Where ``prediction_sweep`` keeps its models' run folders: ``runs``, else
    ``STATE_runs`` beside ``state_path`` (None without either)."""
    if runs is not None:
        return Path(runs)
    return (
        None if state_path is None else Path(state_path).with_name(f"{Path(state_path).stem}_runs")
    )


def _train_to_convergence(
    model, dataset, rows: np.ndarray, train: TrainConfig, run: Path | None = None
):
    """``model`` trained on ``rows`` less a tenth of their episodes, early-stopped on that
    tenth (``train.patience``); the best epoch's weights and the learning curve. With
    ``run``, the training checkpoints there each epoch and continues from its ``last.pt``."""
    import tempfile

    from ..models import load_model

    episodes = np.unique(np.asarray(dataset.episode[np.sort(rows)]))
    held = np.random.default_rng(train.seed).permutation(episodes)[: max(1, len(episodes) // 10)]
    stop = np.isin(np.asarray(dataset.episode[np.sort(rows)]), held)
    fit = strided(load_transitions(dataset, np.sort(rows)[~stop]), train.stride)
    check = strided(load_transitions(dataset, np.sort(rows)[stop]), train.stride)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) if run is None else Path(run)
        resume = (folder / "last.pt").exists()
        result = train_model(model, fit, check, train, folder, resume, progress=False)
        best = load_model(folder / "best.pt", dataset.grid)
    keep = ("epoch", "train_loss", "val_mse", "seconds")
    return best, [{k: r[k] for k in keep} for r in result["history"]]
