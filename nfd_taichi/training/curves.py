"""Learning curves of training runs, read back from what training wrote: a dynamics run's
folder (``history.json`` and ``config.json``, written by ``train_dynamics``) or a policy
checkpoint's record (``train.py transporter`` writes ``OUT`` with ``.json`` for its suffix).

A curve is the validation score training keeps (the unrolled MSE where the run trains on
rollouts, else the single-step MSE; the policy's cross-entropy) against the epoch. Whether a
run has converged is read from its own early-stopping rule: it stopped because ``patience``
epochs brought no better validation score.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

# the stretch of a curve its tail change is measured over (epochs)
TAIL = 10


@dataclass(frozen=True)
class Curve:
    """One run's learning curve and the rule it stopped by."""

    name: str
    model: str
    score: str  # the validation score's name
    epochs: list[int]
    val: list[float]
    train: list[float]
    epoch_seconds: list[float]  # training time of each epoch
    max_epochs: int | None
    patience: int | None
    # the index of the epoch whose weights the run kept, where its record says (a policy
    # counts an improvement only beyond a threshold); None: the least validation score
    kept: int | None = None

    @property
    def seconds(self) -> float:
        """Training time, all epochs."""
        return float(sum(self.epoch_seconds))

    @property
    def _best_index(self) -> int:
        return self.val.index(min(self.val)) if self.kept is None else self.kept

    @property
    def best_epoch(self) -> int:
        return self.epochs[self._best_index]

    @property
    def best(self) -> float:
        return self.val[self._best_index]

    @property
    def status(self) -> str:
        """``early-stopped`` (patience ran out), ``all epochs``, or ``unfinished`` (still running,
        or stopped before either)."""
        since = len(self.val) - 1 - self._best_index
        if self.patience is not None and since >= self.patience:
            return "early-stopped"
        if self.max_epochs is not None and len(self.epochs) >= self.max_epochs:
            return "all epochs"
        return "unfinished"

    def tail_change(self, window: int = TAIL) -> float | None:
        """Relative change of the best validation score over the last ``window`` epochs
        (best of all epochs against best of those before them; negative: still improving);
        None for a curve no longer than the window."""
        if len(self.val) <= window:
            return None
        before = min(self.val[:-window])
        return min(self.val) / before - 1.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name, "model": self.model, "score": self.score,
            "epochs": self.epochs, "val": self.val, "train": self.train,
            "epoch_seconds": self.epoch_seconds, "seconds": self.seconds,
            "max_epochs": self.max_epochs, "patience": self.patience, "kept": self.kept,
            "best_epoch": self.best_epoch, "best": self.best, "status": self.status,
            "tail_change": self.tail_change(),
        }  # fmt: skip


def read_curve(path: str | Path) -> Curve:
    """The learning curve of a dynamics run folder or of a policy checkpoint (its ``.json``
    record, else the record inside the checkpoint); ``ValueError`` naming what is missing."""
    path = Path(path)
    if path.is_dir():
        hist, conf = path / "history.json", path / "config.json"
        for f in (hist, conf):
            if not f.is_file():
                raise ValueError(f"{path}: no {f.name} (not a train.py run folder)")
        history = json.loads(hist.read_text())
        config = json.loads(conf.read_text())
        train = config.get("train", {})
        unrolled = bool(history) and "val_unrolled_mse" in history[0]
        key = "val_unrolled_mse" if unrolled else "val_mse"
        return _curve(
            path.name,
            config.get("model_name", "nfd"),
            key,
            history,
            key,
            "train_loss",
            [float(r["seconds"]) for r in history],
            train.get("epochs"),
            train.get("patience"),
        )
    from ..policies.learned import load_learned, policy_kind

    record_path = path.with_suffix(".json")
    # the checkpoint names its policy; a record read alone, only that it is one
    kind = policy_kind(path) if path.is_file() else "policy"
    if record_path.is_file():
        record = json.loads(record_path.read_text())
    elif path.is_file():  # a shipped policy: its checkpoint holds the same record
        record = load_learned(kind, path)[1]
    else:
        raise ValueError(f"{path}: neither a run folder nor a policy record ({record_path})")
    history, train = record.get("history", []), record.get("train", {})
    return _curve(
        path.stem,
        kind,
        "val_loss",
        history,
        "val_loss",
        "train_loss",
        # the policy's record counts seconds from the start of the run
        np.diff([0.0] + [float(r["seconds"]) for r in history]).tolist(),
        train.get("epochs"),
        train.get("patience"),
        record.get("best_epoch"),
    )


def _curve(
    name, model, score, history, val_key, train_key, epoch_seconds, max_epochs, patience,
    kept_epoch=None,
):  # fmt: skip
    if not history:
        raise ValueError(f"{name}: the learning curve is empty (no epoch finished)")
    try:
        val = [float(r[val_key]) for r in history]
        train = [float(r[train_key]) for r in history]
        # the policy counts epochs from 0, dynamics runs from 1: shown from 1 for both
        first = 1 - int(history[0]["epoch"])
        epochs = [int(r["epoch"]) + first for r in history]
    except KeyError as e:
        raise ValueError(f"{name}: an epoch record lacks {e}") from e
    if not all(math.isfinite(v) for v in val):
        raise ValueError(f"{name}: the validation score is not finite at every epoch")
    kept = None
    if kept_epoch is not None:  # the record's epoch number, as its history counts them
        numbers = [int(r["epoch"]) for r in history]
        kept = numbers.index(int(kept_epoch)) if int(kept_epoch) in numbers else None
    return Curve(name, model, score, epochs, val, train, epoch_seconds, max_epochs, patience, kept)


def curves_table(curves: list[Curve]) -> tuple[list[str], list[list]]:
    """Headers and rows of the learning-curve table."""
    headers = [
        "run", "model", "validation score", "epochs (of max)", "best epoch", "best",
        f"change over the last {TAIL} epochs", "stopped", "s / epoch (median)", "training time",
    ]  # fmt: skip
    rows = []
    for c in curves:
        tail = c.tail_change()
        best = f"{c.best:.4g}" if c.best < 1 else f"{c.best:.3f}"  # MSEs, or cross-entropies
        rows.append([
            c.name, c.model, c.score,
            f"{len(c.epochs)} ({c.max_epochs if c.max_epochs is not None else '–'})",
            c.best_epoch, best, "–" if tail is None else f"{100 * tail:+.2f} %",
            c.status, f"{np.median(c.epoch_seconds):.0f}", f"{c.seconds / 3600:.2f} h",
        ])  # fmt: skip
    return headers, rows


def curve_from_dict(d: dict[str, Any]) -> Curve:
    """A curve back from its report record (``Curve.to_dict``)."""
    return Curve(d["name"], d["model"], d["score"], list(d["epochs"]), list(d["val"]),
                 list(d["train"]), list(d["epoch_seconds"]), d["max_epochs"],
                 d["patience"], d.get("kept"))  # fmt: skip


def save_curves_figure(curves: list[Curve], path: str | Path) -> None:
    """Validation (solid, marked) and training (thin dashed) score against epoch, log scale:
    a panel per score, a crowded one split by model into panels of at most ``MAX_LINES``
    runs; the ring marks each run's best epoch."""
    from ..evaluation.figure_style import MAX_LINES, panels_of, pyplot, save_figure, series_style

    plt = pyplot()
    panels = []
    for score in sorted({c.score for c in curves}):
        runs = [c for c in curves if c.score == score]
        parts = panels_of(runs, lambda c: c.model) if len(runs) > MAX_LINES else [([], runs)]
        for models, part in parts:
            panels.append((score + (f": {', '.join(dict.fromkeys(models))}" if models else ""),
                           score, part))  # fmt: skip
    cols = min(len(panels), 3)
    grid_rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(grid_rows, cols, squeeze=False, layout="constrained",
                             figsize=(4.6 * cols, 3.6 * grid_rows))  # fmt: skip
    for ax, (title, score, runs) in zip(axes.flat, panels, strict=False):
        for k, c in enumerate(runs):
            style = series_style(k)
            every = max(len(c.epochs) // 8, 1)
            ax.plot(c.epochs, c.val, label=c.name, lw=1.4, ms=3.5, markevery=every, **style)
            ax.plot(c.epochs, c.train, "--", color=style["color"], lw=0.8, alpha=0.6)
            ax.plot([c.best_epoch], [c.best], "o", mfc="none", mec=style["color"], ms=7)
        ax.set_yscale("log")
        ax.set_title(title)
        ax.set_xlabel("epoch")
        ax.set_ylabel(f"{score} (solid), train loss (dashed)")
        ax.legend(fontsize=6.5, loc="best")
    for ax in axes.flat[len(panels) :]:
        ax.set_visible(False)
    save_figure(fig, path)


def write_curves_report(paths: list[str | Path], stem: str | Path, command: str) -> Path:
    """``STEM.md`` / ``STEM.json`` (the table and every curve) and ``STEM.png``; returns the
    markdown's path."""
    from ..reports import markdown_table, provenance, write_report

    curves = [read_curve(p) for p in paths]
    stem = Path(stem)
    figure = stem.with_name(stem.name + ".png")
    save_curves_figure(curves, figure)
    headers, rows = curves_table(curves)
    body = (
        markdown_table(headers, rows)
        + f"\n- validation score: what the run keeps its best weights by (MSE on held-out "
        f"episodes; a policy's loss on held-out scenes: the Transporter's cross-entropy, the "
        f"diffusion policy's noise-prediction MSE at fixed noise).\n"
        f"- change over the last {TAIL} epochs: the best score of the whole run against the "
        f"best before those epochs (negative: still improving).\n"
        f"- stopped: `early-stopped` where `patience` epochs brought no better score (the "
        f"run converged by its own rule), `all epochs` where it ran its maximum, `unfinished` "
        f"where it has done neither (still running, or stopped by hand).\n\n"
        f"![learning curves]({figure.name})\n"
    )
    md, _ = write_report(
        stem, "Learning curves", body, {"runs": [c.to_dict() for c in curves]},
        provenance(command),
    )  # fmt: skip
    return md
