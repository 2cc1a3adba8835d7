"""Markdown tables of evaluation results (the bodies of the generated reports)."""

from __future__ import annotations

import math

import numpy as np

from ..reports import markdown_table
from .summary import PAPER_SIZES

MODEL_LABELS = {"nfd": "NFD", "dvf": "DVF", "dvf_improved": "DVF-improved"}


def _group_cells(r: dict) -> list:
    """The cells that name a row: split, setting, scene, model, planner, budget, trials."""
    return [r["split"], r["setting"], r.get("scene") or "training", r.get("model") or "–",
            r["planner"], r["budget"], r["trials"]]  # fmt: skip


def _pm(mean: float, se: float, digits: int = 3) -> str:
    return f"{mean:.{digits}f} ± {se:.{digits}f}" if np.isfinite(se) else f"{mean:.{digits}f}"


def _on_workspace(r: dict) -> str:
    mean = r.get("mean_on_workspace_at_start")
    return "–" if mean is None else _pm(mean, r["se_on_workspace_at_start"])


def rollout_table(rows: list[dict]) -> str:
    """One row per (split, setting, planner, budget) of ``summary.summarize``."""
    headers = [
        "split",
        "setting",
        "scene",
        "model",
        "planner",
        "budget (samples/refined/iters)",
        "trials",
        "norm. cost ± s.e.",
        "success ± s.e.",
        "objects on the workspace at reset ± s.e.",
        "plan time / push: median / p90 / max (s)",
        "loop time / push with a robot, median (s)",
        "objects left outside (≤2 cm of goal, ≤3.5 cm of side)",
        "objects on the workspace at reset, off it at the end",
        "paper cost / success",
    ]
    body = []
    for r in rows:
        paper = " / ".join(
            "–" if v is None else f"{v:.{d}f}"
            for v, d in ((r["paper_cost"], 4), (r["paper_success"], 3))
        )
        left = r.get("leftover_objects")
        left = f"{left['outside']} ({left['near_goal']}, {left['near_side']})" if left else "–"
        times = (
            f"{r['median_planning_time']:.2f} / {r['p90_planning_time']:.2f} / "
            f"{r['max_planning_time']:.2f}"
        )
        body.append(
            [
                *_group_cells(r),
                _pm(r["mean_normalized_cost"], r["se_normalized_cost"], 4),
                _pm(r["mean_success"], r["se_success"]),
                _on_workspace(r),
                times,
                "–" if r.get("median_loop_time") is None else f"{r['median_loop_time']:.2f}",
                left,
                "–" if r.get("left_workspace") is None else r["left_workspace"],
                paper,
            ]
        )
    return markdown_table(headers, body)


def by_push_table(rows: list[dict]) -> str:
    """Success after each push (mean ± standard error over trials) of every row."""
    pushes = max(len(r["mean_success_by_push"]) for r in rows)
    headers = ["split", "setting", "scene", "model", "planner", "budget", "trials"]
    headers += [f"push {k + 1}" for k in range(pushes)]
    body = []
    for r in rows:
        means, ses = r["mean_success_by_push"], r.get("se_success_by_push") or []
        cells = [_pm(m, ses[k] if k < len(ses) else float("nan")) for k, m in enumerate(means)]
        body.append([*_group_cells(r), *cells, *["–"] * (pushes - len(means))])
    return markdown_table(headers, body)


def optimism_table(rows: list[dict]) -> str:
    """Each row's predicted against realised gains and the loop's failures (rows whose
    planner predicts; ``optimism.gain_stats``)."""
    headers = ["split", "setting", "scene", "model", "planner", "budget", "trials", "pushes",
               "predicted gain ± s.e.", "realised gain ± s.e.", "realised / predicted (total)",
               "pushes realising < ½ of the prediction", "trials losing > 0.05 after success 1",
               "trials repeating a push that changed nothing", "stopped: success / stay",
               "moved after the blade stops (share)"]  # fmt: skip
    body = []
    for r in rows:
        g = r.get("gain")
        if g is None:
            continue
        stopped = r.get("stopped") or {}
        body.append(
            [*_group_cells(r), g["pushes"], _pm(g["mean_predicted"], g["se_predicted"], 1),
             _pm(g["mean_realised"], g["se_realised"], 1), f"{g['realised_share']:.3f}",
             f"{g['under_half']} ({g['share_under_half']:.3f})", r["lost_after_full"],
             r["repeated_null_push"],
             f"{stopped.get('success', 0)} / {stopped.get('stay', 0)}",
             "–" if r.get("settled_share") is None else f"{r['settled_share']:.3f}"]
        )  # fmt: skip
    return markdown_table(headers, body) if body else ""


def worst_trial_table(rows: list[dict], worst: list[tuple[dict, dict]], figures: list[str]) -> str:
    """Each row's worst trial (``summary.worst_trials``) with its episode figure."""
    headers = ["split", "setting", "scene", "model", "planner", "budget", "trials",
               "worst trial (seed)", "success", "norm. cost", "blocked pushes",
               "objects left outside (≤2 cm of goal, ≤3.5 cm of side)", "episode"]  # fmt: skip
    body = []
    for r, (rec, left), fig in zip(rows, worst, figures, strict=True):
        last = rec["pushes"][-1]
        left = f"{left['outside']} ({left['near_goal']}, {left['near_side']})" if left else "–"
        body.append(
            [*_group_cells(r), f"{rec['trial']} ({rec['seed']})", f"{last['success']:.3f}",
             f"{last['normalized_cost']:.4f}", sum(p["blocked"] for p in rec["pushes"]), left,
             f"[figure]({fig})"]
        )  # fmt: skip
    return markdown_table(headers, body)


def distance_table(rows: list[dict]) -> str:
    """Success of the nearer and the farther half of each row's trials (``summary.by_distance``)."""
    headers = ["split", "setting", "scene", "model", "planner", "budget", "trials",
               "pile-goal distance: range / median (m)", "success, nearer half",
               "success, farther half"]  # fmt: skip
    body = []
    for r in rows:
        lo, hi = r["distance_range"]
        body.append(
            [*_group_cells(r), f"{lo:.2f}–{hi:.2f} / {r['median_distance']:.2f}",
             _pm(r["near"]["mean"], r["near"]["se"]), _pm(r["far"]["mean"], r["far"]["se"])]
        )  # fmt: skip
    return markdown_table(headers, body)


def split_gap_table(gaps: list[dict]) -> str:
    """Dev against test of ``summary.split_gaps``."""
    headers = ["setting", "scene", "model", "planner", "budget", "trials dev / test",
               "success dev", "success test", "gap dev − test ± s.e.", "norm. cost dev",
               "norm. cost test"]  # fmt: skip
    body = []
    for g in gaps:
        s, c = g["success"], g["normalized_cost"]
        gap = f"{s['gap']:+.3f} ± {s['se']:.3f}" if np.isfinite(s["se"]) else f"{s['gap']:+.3f}"
        body.append(
            [g["setting"], g.get("scene") or "training", g.get("model") or "–", g["planner"],
             g["budget"], f"{g['trials'][0]} / {g['trials'][1]}", f"{s['dev']:.3f}",
             f"{s['test']:.3f}", gap, f"{c['dev']:.4f}", f"{c['test']:.4f}"]
        )  # fmt: skip
    return markdown_table(headers, body)


def paired_table(rows: list[dict]) -> str:
    """Paired success differences of ``summary.paired_comparison``."""
    headers = [
        "split",
        "setting",
        "scene",
        "model",
        "planner",
        "budget",
        "trials",
        "success base → this",
        "paired difference ± s.e.",
        "objects left outside base → this",
    ]
    body = []
    for r in rows:
        left = (
            f"{r['left_outside_before']} → {r['left_outside_after']}"
            if r["left_outside_before"] is not None and r["left_outside_after"] is not None
            else "–"
        )
        body.append(
            [
                *_group_cells(r),
                f"{r['success_before']:.3f} → {r['success_after']:.3f}",
                f"{r['difference']:+.3f} ± {r['standard_error']:.3f}",
                left,
            ]
        )
    return markdown_table(headers, body)


def sweep_table(records: list[dict]) -> str:
    """The sample-count sweep: normalized cost after one push, per planner and budget."""
    groups: dict[tuple, list[dict]] = {}
    for r in records:
        groups.setdefault((r["planner"], r["samples"], r["refine"], r["iters"]), []).append(r)
    headers = [
        "planner",
        "samples",
        "refine",
        "iters",
        "trials",
        "norm. cost after 1 push ± s.e.",
        "model-predicted norm. cost",
        "median plan time (s)",
    ]
    body = []
    for (planner, samples, refine, iters), rs in sorted(groups.items()):
        cost = np.array([r["normalized_cost"] for r in rs])
        se = cost.std(ddof=1) / np.sqrt(len(cost)) if len(cost) > 1 else float("nan")
        body.append(
            [
                planner,
                samples,
                refine,
                iters,
                len(rs),
                _pm(float(cost.mean()), float(se), 4),
                f"{np.mean([r['predicted_normalized_cost'] for r in rs]):.4f}",
                f"{np.median([r['planning_time'] for r in rs]):.2f}",
            ]
        )
    return markdown_table(headers, body)


def checkpoint_table(results: dict, crops: list[tuple[int, int]]) -> str:
    """One row per checkpoint of ``evaluate_checkpoint`` results: size, work, stride (recorded
    steps a prediction spans, "push" for a whole push), single and sequential MSE (± s.e.
    over pushes), full and cropped rollouts, and the MSE of each push's end field, the column
    single-prediction and step models share; where a particle model is among them, what its
    renderer scores on the recorded objects; "nothing moves" last."""
    floor = any("seq_mse_render_floor" in r for r in results.values())
    headers = ["checkpoint", "model", "params", "MFLOP / prediction (whole field)", "stride",
               "single MSE", "seq MSE ± s.e."] + [f"seq MSE, crop {c}:{m}" for c, m in crops] + [
               "push-end MSE ± s.e.", "push-end mass / start: mean (min–max)"] + [
               "seq MSE, recorded objects rendered"] * floor  # fmt: skip

    def seq(r: dict | None) -> str:
        return f"{r['seq_mse']:.2e} ± {r['seq_mse_se']:.1e}" if r and "seq_mse" in r else "–"

    def end(r: dict) -> str:
        return f"{r['end_mse']:.2e} ± {r['end_mse_se']:.1e}" if "end_mse" in r else "–"

    def mass(m: dict | None) -> str:
        return f"{m['mean']:.3f} ({m['min']:.3f}–{m['max']:.3f})" if m else "–"

    body = []
    for path, r in results.items():
        body.append([f"`{path}`", r.get("label", "–"), r.get("params", "–"),
                     f"{r['flops_per_prediction'] / 1e6:.1f}" if "flops_per_prediction" in r else "–",
                     r.get("stride", 1), f"{r['single_mse']:.2e}", seq(r)]
                    + [seq(r.get(f"crop{c}m{m}")) for c, m in crops] + [end(r), mass(r.get("mass_ratio"))]
                    + [f"{r['seq_mse_render_floor']:.2e}" if "seq_mse_render_floor" in r
                       else "–"] * floor)  # fmt: skip
    ident = next(iter(results.values()))["identity"]
    body.append(["nothing moves (s_t+1 = s_t)", "–", 0, "0", "–", f"{ident['single_mse']:.2e}",
                 f"{ident['seq_mse']:.2e}"] + ["–"] * len(crops)
                + [f"{ident['end_mse']:.2e}" if "end_mse" in ident else "–"]
                + [f"simulator: {mass(ident.get('true_mass_ratio'))}"]
                + ["–"] * floor)  # fmt: skip
    return markdown_table(headers, body)


def prediction_table(results: dict, sizes: list[int], models: list[str]) -> str:
    """One row per model and training-set size: its data, parameters, training (best
    epoch of those run, where trained to convergence, and seconds), single-step,
    sequential and push-end MSE (± standard errors over pushes), and where planned
    (``"rollout"``: a ``summary.summarize`` row) its closed-loop final normalized cost and
    success (± standard errors over trials), and the paper appendix's numbers for the row
    (sequential MSE / RS rollout loss, ``summary.PAPER_SIZES``); then "nothing moves"."""

    def pm(r: dict, key: str) -> str:
        se = r.get(f"{key}_se")
        return f"{r[key]:.2e}" + ("" if se is None or math.isnan(se) else f" ± {se:.1e}")

    planned = any("rollout" in r for r in results.values())
    headers = ["model", "size", "training pairs", "params", "best epoch / epochs", "train s",
               "single MSE", "seq MSE ± s.e.", "push-end MSE ± s.e."]  # fmt: skip
    if planned:
        headers += ["trials", "rollout cost ± s.e.", "rollout success ± s.e."]
    headers.append("paper seq MSE / rollout loss")

    def paper(m: str, size: int) -> str:
        if (m, size) not in PAPER_SIZES:
            return "–"
        mse, loss = PAPER_SIZES[m, size]
        return f"{mse:.2e} / {loss:.4g}"

    def planning(r: dict) -> list[str]:
        row = r.get("rollout")
        if not planned:
            return []
        if row is None:
            return ["–"] * 3
        return [str(row["trials"]), f"{row['mean_normalized_cost']:.4f} ± {row['se_normalized_cost']:.4f}",
                f"{row['mean_success']:.3f} ± {row['se_success']:.3f}"]  # fmt: skip

    body = []
    for m in models:
        for size in sizes:
            r = results.get(f"{m}@{size}")
            if r is None:
                body.append([MODEL_LABELS.get(m, m), f"{size:,}", *["–"] * (len(headers) - 3),
                             paper(m, size)])  # fmt: skip
                continue
            curve = r.get("learning_curve")
            if curve:
                best = min(curve, key=lambda e: e["val_mse"])
                epochs = f"{best['epoch']} / {len(curve)}"
            else:
                epochs = "–"
            body.append([MODEL_LABELS.get(m, m), f"{size:,}", f"{r['train_transitions']:,}",
                         f"{r['params']:,}", epochs, f"{r['train_seconds']:,.0f}",
                         f"{r['single_mse']:.2e}", pm(r, "seq_mse"), pm(r, "end_mse"),
                         *planning(r), paper(m, size)])  # fmt: skip
    ident = results.get("identity")
    if ident:
        body.append(["nothing moves (s_t+1 = s_t)", "–", "–", "0", "–", "–",
                     f"{ident['single_mse']:.2e}", f"{ident['seq_mse']:.2e}",
                     f"{ident['end_mse']:.2e}", *["–"] * (4 if planned else 1)])  # fmt: skip
    return markdown_table(headers, body)
