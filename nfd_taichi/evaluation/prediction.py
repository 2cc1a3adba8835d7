"""Prediction accuracy on held-out episodes: NFD vs DVF vs DVF-improved (paper Fig. 4a, Table 5).

    python scripts/evaluate.py --prediction --data data/train.h5 --checkpoint nfd_taichi/checkpoints/nfd_default.pt
    python scripts/evaluate.py --prediction --data data/train.h5 --sizes 2000 6000 20000 --steps 600 --out runs/prediction.json

Single-step MSE: every held-out transition predicted from its true ``s_t``. Sequential MSE:
every held-out push rolled out from its first field along its recorded poses, every predicted
field compared with the simulated one (mean over all steps and pixels).

The comparison trains each model on the first ``size`` training transitions (whole episodes,
nested subsets) for the same fixed number of gradient steps, batch and learning rate; results
are appended to ``--out`` as they finish, and a rerun with the same settings skips finished
entries (resumable).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from ..atomic_io import atomic_write_json

MODELS = ("nfd", "dvf", "dvf_improved")
LABELS = {"nfd": "NFD (ours)", "dvf": "DVF", "dvf_improved": "DVF-improved"}


@torch.no_grad()
def sequential_mse(model, dataset, rows: np.ndarray, max_batch: int = 128) -> dict[str, float]:
    """Roll out every push among ``rows`` from its first field; MSE over all predicted fields.

    Returns ``{"seq_mse", "final_mse", "pushes", "fields"}`` (``final_mse``: last field of
    each push only). For models with ``drift`` (NFD) also: ``seq_mse_drift_corrected`` (the
    no-pusher rollout subtracted, as the planner does), ``drift_l1`` (mean Σ|drift| at the
    last step) and ``change_l1`` (mean Σ|s_T − s_0| of the simulated pushes), in pixels of mass.
    """
    model.eval()
    pushes = dataset.pushes(rows)
    if not pushes:
        raise ValueError("no pushes among the given rows")
    by_len: dict[int, list[np.ndarray]] = {}
    for p in pushes:
        by_len.setdefault(len(p), []).append(p)
    s_t, s_t1, x_t, x_t1 = dataset.s_t, dataset.s_t1, dataset.x_t, dataset.x_t1
    total, count, final, n_push = 0.0, 0, 0.0, 0
    has_drift = hasattr(model, "drift")
    corrected, drift_l1, change_l1 = 0.0, 0.0, 0.0
    for _, group in sorted(by_len.items()):
        for a in range(0, len(group), max_batch):
            idx = np.stack(group[a : a + max_batch])  # [B, T] rows in step order
            s0 = torch.from_numpy(s_t[idx[:, 0]].astype(np.float32))
            poses = np.concatenate([x_t[idx[:, :1]], x_t1[idx]], 1)  # [B, T+1, 3]
            pred = model.rollout(s0, torch.from_numpy(poses.astype(np.float32)))
            target = torch.from_numpy(s_t1[idx].astype(np.float32))
            err = (pred - target) ** 2
            total += float(err.sum())
            count += err.numel()
            final += float(err[:, -1].mean((-1, -2)).sum())
            n_push += len(idx)
            if has_drift:
                drift = model.drift(s0, idx.shape[1])
                corrected += float(((pred - drift - target) ** 2).sum())
                drift_l1 += float(drift[:, -1].abs().sum())
                change_l1 += float((target[:, -1] - s0).abs().sum())
    out = {
        "seq_mse": total / count,
        "final_mse": final / n_push,
        "pushes": n_push,
        "fields": count // (s0.shape[-1] * s0.shape[-2]),
    }
    if has_drift:
        out.update(
            seq_mse_drift_corrected=corrected / count,
            drift_l1=drift_l1 / n_push,
            change_l1=change_l1 / n_push,
        )
    return out


def build_model(name: str, dataset, channels=(6, 12, 24), head: str = "gated"):
    """A fresh model ``name`` (one of ``MODELS``) for the dataset's grid and pusher."""
    from ..baselines import DVFModel
    from ..model import ModelConfig, NFDModel

    pusher = dataset.meta.get("pusher", {})
    kw = {
        "pusher_length": float(pusher.get("length", 0.05)),
        "pusher_thickness": float(pusher.get("thickness", 0.01)),
    }
    if name == "nfd":
        return NFDModel(dataset.grid, ModelConfig(tuple(channels), head), **kw)
    if name == "dvf":
        return DVFModel(dataset.grid, "vector", **kw)
    if name == "dvf_improved":
        return DVFModel(dataset.grid, "field", **kw)
    raise ValueError(f"unknown model {name!r}; expected one of {MODELS}")


def evaluate_model(model, dataset, val_rows: np.ndarray, val) -> dict[str, float]:
    """Single-step and sequential MSE of ``model`` on the held-out rows."""
    from ..training import single_step_mse

    out = {"single_mse": single_step_mse(model, val)}
    out.update(sequential_mse(model, dataset, val_rows))
    return out


def identity_baseline(dataset, val_rows: np.ndarray, val) -> dict[str, float]:
    """The "nothing moves" predictor (s_{t+1} = s_t), the floor any model must beat."""
    single = float(((val.s_t - val.s_t1) ** 2).mean())
    total, count = 0.0, 0
    for p in dataset.pushes(val_rows):
        s0 = dataset.s_t[p[0]]
        err = (dataset.s_t1[p] - s0[None]) ** 2
        total += float(err.sum())
        count += err.size
    return {"single_mse": single, "seq_mse": total / count}


def format_table(results: dict, sizes: list[int], models: list[str]) -> str:
    """Markdown table: one row per model, single/sequential MSE per training-set size."""
    head = "| model | " + " | ".join(f"single @{s} | seq @{s}" for s in sizes) + " |"
    rule = "|---|" + "---|---|" * len(sizes)
    lines = [head, rule]
    for m in models:
        cells = []
        for s in sizes:
            r = results.get(f"{m}@{s}")
            cells += [f"{r['single_mse']:.2e}", f"{r['seq_mse']:.2e}"] if r else ["–", "–"]
        lines.append(f"| {LABELS.get(m, m)} | " + " | ".join(cells) + " |")
    ident = results.get("identity")
    if ident:
        cells = [f"{ident['single_mse']:.2e}", f"{ident['seq_mse']:.2e}"] * len(sizes)
        lines.append("| identity (s_t+1 = s_t) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="HDF5 transition dataset")
    parser.add_argument("--checkpoint", help="evaluate this NFD checkpoint only (no training)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[2000, 6000, 20000])
    parser.add_argument("--models", nargs="+", choices=MODELS, default=list(MODELS))
    parser.add_argument("--steps", type=int, default=600, help="gradient steps per model")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--val-fraction", type=float, default=0.1)
    parser.add_argument("--threads", type=int, help="torch CPU threads")
    parser.add_argument("--out", help="JSON file for the results (resumable)")


def main(args: argparse.Namespace) -> int:
    from ..dataset import TransitionDataset
    from ..model import NFDModel
    from ..training import TrainConfig, load_transitions, subset_by_episode, train_model

    if args.threads:
        torch.set_num_threads(args.threads)
    ds = TransitionDataset(args.data)
    train_idx, val_idx = ds.split_by_episode(args.val_fraction, args.seed)
    val = load_transitions(ds, val_idx)
    print(
        f"{args.data}: {len(ds)} transitions; held out {len(val_idx)} "
        f"({len(np.unique(val.episode))} episodes, {len(ds.pushes(val_idx))} pushes)",
        flush=True,
    )
    if args.checkpoint:
        model = NFDModel.load(args.checkpoint, grid=ds.grid)
        seen = model.training_info.get("train_episodes")
        if seen is not None:  # hold out every episode the model never trained on
            val_idx = np.flatnonzero(~np.isin(ds.episode, np.asarray(seen)))
            val = load_transitions(ds, val_idx)
            print(
                f"held out: the {len(val_idx)} transitions of {len(np.unique(val.episode))} "
                "episodes the checkpoint did not train on",
                flush=True,
            )
        res = evaluate_model(model, ds, val_idx, val)
        res["identity"] = identity_baseline(ds, val_idx, val)
        print(json.dumps(res, indent=1))
        if args.out:
            atomic_write_json(args.out, res)
        return 0
    settings = {
        "data": os.path.abspath(args.data),
        "steps": args.steps,
        "batch_size": args.batch_size,
        "lr": args.lr,
        "seed": args.seed,
        "val_fraction": args.val_fraction,
    }
    out = Path(args.out) if args.out else None
    results: dict = {}
    if out is not None and out.exists():
        old = json.loads(out.read_text())
        if old.get("settings") == settings:
            results = old["results"]
            print(f"resuming: {sorted(results)} already done", flush=True)
    if "identity" not in results:
        results["identity"] = identity_baseline(ds, val_idx, val)
    for size in args.sizes:
        rows = subset_by_episode(ds, train_idx, size, args.seed)
        train = load_transitions(ds, rows)
        for name in args.models:
            key = f"{name}@{size}"
            if key in results:
                continue
            torch.manual_seed(args.seed)
            model = build_model(name, ds)
            cfg = TrainConfig(
                epochs=10**6,
                batch_size=args.batch_size,
                lr=args.lr,
                seed=args.seed,
                max_steps=args.steps,
                val_fraction=args.val_fraction,
            )
            t0 = time.perf_counter()
            train_model(model, train, None, cfg, progress=False)
            seconds = time.perf_counter() - t0
            res = evaluate_model(model, ds, val_idx, val)
            res.update(
                train_transitions=len(train),
                params=int(model.num_parameters()),
                train_seconds=round(seconds, 1),
            )
            results[key] = res
            print(key, json.dumps(res), flush=True)
            if out is not None:
                atomic_write_json(out, {"settings": settings, "results": results})
    print(format_table(results, args.sizes, args.models))
    return 0


__all__ = ["add_arguments", "main", "sequential_mse", "format_table", "identity_baseline"]
