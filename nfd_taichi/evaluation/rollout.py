"""Closed-loop rollout evaluation (paper Tables 2 and 4, Fig. 6): random piles and goals,
10 pushes each, planners × settings; mean final normalized cost, success and the median
planning time per push.

    python scripts/evaluate.py --rollout --trials 20 --out results/rollout
    nohup python scripts/evaluate.py --rollout --trials 20 > rollout.log 2>&1 &

Every finished trial is appended as one JSON line to ``OUT/trials.jsonl``; a rerun skips the
trials already there (resumable). Trials run trial-major (trial 0 of every configuration,
then trial 1, ...), so a run stopped early still covers every configuration. ``summary.json``
and ``table.md`` are rewritten atomically after every trial.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np

from ..atomic_io import atomic_write_text
from ..tasks import Weights

# (task, obstacle) settings; split/spread use the planners given by --other-planners
SETTINGS = {
    "gather": ("gather", False),
    "gather+obstacle": ("gather", True),
    "split": ("split", False),
    "spread": ("spread", False),
}
PAPER = {  # Table 2 (w/o obstacle) and Table 4 (w/ obstacle): (cost, success)
    ("gather", "opt"): (0.0197, 0.966),
    ("gather", "curve"): (0.0416, 0.936),
    ("gather+obstacle", "curve"): (0.1318, 0.838),
    ("gather+obstacle", "opt"): (0.3820, 0.455),  # the paper's "Linear" row
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..planning import add_planner_arguments

    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument(
        "--first-trial",
        type=int,
        default=0,
        help="run trials first..trials-1 (split one evaluation over processes, then concatenate "
        "their trials.jsonl)",
    )
    parser.add_argument("--pushes", type=int, default=10)
    parser.add_argument("--planners", default="rs,opt,curve", help="for gather (± obstacle)")
    parser.add_argument("--other-planners", default="curve", help="for split and spread")
    parser.add_argument(
        "--settings", default=",".join(SETTINGS), help=f"subset of {list(SETTINGS)}"
    )
    add_planner_arguments(parser)
    parser.add_argument(
        "--weight",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help=f"override a planning cost weight (repeatable), e.g. alpha3=5 or geodesic=0; "
        f"defaults {Weights()}",
    )
    parser.add_argument("--num-objects", type=int, default=50)
    parser.add_argument("--seed", type=int, default=1000, help="trial k uses seed + k")
    parser.add_argument("--checkpoint", help="model checkpoint (default: the shipped one)")
    parser.add_argument("--out", default="results/rollout")
    parser.add_argument(
        "--sweep-samples",
        help="e.g. 16,32,64,128,256: instead of episodes, plan and execute one gather push per "
        "trial at each sample count (refine = samples/8) to show the effect of the budget",
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--summarize-only", action="store_true", help="just rebuild the tables")
    parser.add_argument(
        "--paired",
        metavar="BASE_DIR",
        help="with --summarize-only: compare success with BASE_DIR's trials of the same "
        "setting, planner and trial number (same scenes and planner seeds)",
    )


def run_key(setting: str, planner: str, cfg, trial: int, weights=None) -> str:
    short = f"+short{cfg.short_points}" if cfg.short_points else ""
    edge = f"+edge{cfg.edge_margin:g}" if cfg.edge_margin is not None else ""
    budget = f"s{cfg.samples}r{cfg.refine}i{cfg.iters}p{cfg.num_points}"
    changed = weight_changes(weights or Weights())
    tag = "".join(f"+{k}={v}" for k, v in changed.items())
    return f"{setting}/{planner}/{budget}{short}{edge}{tag}/trial{trial}"


def budget_label(planner: str, cfg, weights=None) -> str:
    """The readable form of ``run_key``'s budget, push shape and changed weights."""

    def group(c) -> str:
        return f"{c.samples} fwd only" if planner == "rs" else f"{c.samples}/{c.refine}/{c.iters}"

    label = group(cfg)
    if (short := cfg.short_group()) is not None:
        label += f" + short {group(short)}"
    label += f", {cfg.num_points - 1} steps"
    if cfg.edge_margin is not None:
        label += f", edge {cfg.edge_margin:g} m"
    for k, v in weight_changes(weights or Weights()).items():
        label += f", {k} {v}"
    return label


def parse_weights(items: list[str]) -> Weights:
    """``Weights`` with ``NAME=VALUE`` overrides of its number and on/off fields."""
    from dataclasses import fields, replace

    kinds = {f.name: f.type for f in fields(Weights)}
    out = Weights()
    for item in items:
        name, sep, value = item.partition("=")
        kind = kinds.get(name.strip())
        if not sep or kind not in ("float", "bool"):
            choices = sorted(k for k, t in kinds.items() if t in ("float", "bool"))
            raise ValueError(f"--weight {item!r}: expected NAME=VALUE with NAME in {choices}")
        try:
            v = float(value) if kind == "float" else bool(int(value))
        except ValueError as e:
            raise ValueError(f"--weight {item!r}: {value!r} is not a {kind}") from e
        out = replace(out, **{name.strip(): v})
    return out


def weight_changes(weights: Weights) -> dict[str, object]:
    """The fields of ``weights`` that differ from the defaults, formatted for labels."""
    from dataclasses import asdict

    base = asdict(Weights())
    return {
        k: (f"{v:g}" if isinstance(v, float) else int(v) if isinstance(v, bool) else v)
        for k, v in asdict(weights).items()
        if v != base[k]
    }


def read_trials(path: Path) -> list[dict]:
    """Records of ``trials.jsonl``; a torn last line (a crash mid-write) is ignored."""
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def append_trial(path: Path, record: dict) -> None:
    """Append one record as a JSON line, after ending a torn last line if a crash left one."""
    torn = False
    if path.exists() and path.stat().st_size > 0:
        with open(path, "rb") as f:
            f.seek(-1, os.SEEK_END)
            torn = f.read(1) != b"\n"
    with open(path, "a") as f:
        f.write(("\n" if torn else "") + json.dumps(record) + "\n")
        f.flush()
        os.fsync(f.fileno())


NEAR_GOAL = 0.02  # m: a leftover object this close to a goal zone is a near miss
NEAR_SIDE = 0.035  # m: ... this close to a workspace side is hard to get behind


def leftover_counts(record: dict) -> dict[str, int]:
    """Objects left outside every goal zone at the end of a gather/split trial, and how many
    of them lie within ``NEAR_GOAL`` of a zone (Chebyshev distance from the centre) or within
    ``NEAR_SIDE`` of a workspace side (the grid recorded with the trial, else the default)."""
    from ..grid import Grid

    xy = np.asarray(record["final_object_poses"], dtype=np.float64)[:, :2]
    grid = Grid.from_dict(record["grid"]) if "grid" in record else Grid()
    gap = np.full(len(xy), np.inf)
    for goal in record["goals"]:
        excess = np.abs(xy - np.asarray(goal["center"])) - np.asarray(goal["half_size"])
        gap = np.minimum(gap, np.maximum(excess, 0.0).max(1))
    side = np.minimum.reduce(
        [xy[:, 0] - grid.x_min, grid.x_max - xy[:, 0], xy[:, 1] - grid.y_min, grid.y_max - xy[:, 1]]
    )
    out = gap > 0
    return {
        "outside": int(out.sum()),
        "near_goal": int((out & (gap < NEAR_GOAL)).sum()),
        "near_side": int((out & (side < NEAR_SIDE)).sum()),
    }


def summarize(records: list[dict]) -> list[dict]:
    """One row per (setting, planner, budget): means over trials of the last push's metrics."""
    groups: dict[tuple, list[dict]] = {}
    for r in records:
        groups.setdefault((r["setting"], r["planner_name"], r["budget"]), []).append(r)
    rows = []
    for (setting, planner, budget), rs in sorted(groups.items()):
        last = [r["pushes"][-1] for r in rs]
        times = [p["planning_time"] for r in rs for p in r["pushes"]]
        paper = PAPER.get((setting, planner))
        left = [leftover_counts(r) for r in rs if r["goals"]]
        shortest = min(len(r["pushes"]) for r in rs)  # by-push means over pushes all trials have
        rows.append(
            {
                "setting": setting,
                "planner": planner,
                "budget": budget,
                "trials": len(rs),
                "mean_normalized_cost": float(np.mean([p["normalized_cost"] for p in last])),
                "mean_success": float(np.mean([p["success"] for p in last])),
                "mean_success_by_push": np.mean(
                    [[p["success"] for p in r["pushes"][:shortest]] for r in rs], axis=0
                ).tolist(),
                "median_planning_time": float(np.median(times)),
                "p90_planning_time": float(np.percentile(times, 90)),
                "max_planning_time": float(np.max(times)),
                "share_of_pushes_over_10s": float(np.mean(np.asarray(times) > 10.0)),
                "blocked_pushes": int(sum(p["blocked"] for r in rs for p in r["pushes"])),
                "leftover_objects": {k: sum(c[k] for c in left) for k in left[0]} if left else None,
                "paper_cost": paper[0] if paper else None,
                "paper_success": paper[1] if paper else None,
            }
        )
    return rows


def paired_comparison(records: list[dict], base: list[dict]) -> list[dict]:
    """Per (setting, planner, budget) of ``records``: final success against ``base``'s trial of
    the same setting, planner and trial number (any budget), over the trials both have —
    the mean of each, the mean difference and its standard error, and the objects left
    outside the goals in each."""
    by_trial = {(r["setting"], r["planner_name"], r["trial"]): r for r in base}
    groups: dict[tuple, list[tuple[dict, dict]]] = {}
    for r in records:
        b = by_trial.get((r["setting"], r["planner_name"], r["trial"]))
        if b is not None:
            groups.setdefault((r["setting"], r["planner_name"], r["budget"]), []).append((r, b))
    rows = []
    for (setting, planner, budget), pairs in sorted(groups.items()):
        after = np.array([r["pushes"][-1]["success"] for r, _ in pairs])
        before = np.array([b["pushes"][-1]["success"] for _, b in pairs])
        diff = after - before
        se = float(diff.std(ddof=1) / np.sqrt(len(diff))) if len(diff) > 1 else float("nan")
        left = [
            sum(leftover_counts(x)["outside"] for x in side) if side[0]["goals"] else None
            for side in ([b for _, b in pairs], [r for r, _ in pairs])
        ]
        rows.append(
            {
                "setting": setting,
                "planner": planner,
                "budget": budget,
                "trials": len(pairs),
                "success_before": float(before.mean()),
                "success_after": float(after.mean()),
                "difference": float(diff.mean()),
                "standard_error": se,
                "left_outside_before": left[0],
                "left_outside_after": left[1],
            }
        )
    return rows


def paired_table(rows: list[dict]) -> str:
    lines = [
        "| setting | planner | samples/refine/iters | trials | success before → after | "
        "paired difference ± s.e. | objects left outside before → after |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        left = (
            f"{r['left_outside_before']} → {r['left_outside_after']}"
            if r["left_outside_before"] is not None
            else "–"
        )
        lines.append(
            f"| {r['setting']} | {r['planner']} | {r['budget']} | {r['trials']} | "
            f"{r['success_before']:.3f} → {r['success_after']:.3f} | "
            f"{r['difference']:+.3f} ± {r['standard_error']:.3f} | {left} |"
        )
    return "\n".join(lines) + "\n"


def markdown_table(rows: list[dict]) -> str:
    head = (
        "| setting | planner | samples/refine/iters | trials | norm. cost | success | "
        "median plan time (s) | objects left outside (≤2 cm of goal, ≤3.5 cm of side) | "
        "paper cost / success |\n|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for r in rows:
        paper = (
            f"{r['paper_cost']:.4f} / {r['paper_success']:.3f}"
            if r["paper_cost"] is not None
            else "–"
        )
        left = r.get("leftover_objects")
        left = f"{left['outside']} ({left['near_goal']}, {left['near_side']})" if left else "–"
        lines.append(
            f"| {r['setting']} | {r['planner']} | {r['budget']} | {r['trials']} | "
            f"{r['mean_normalized_cost']:.4f} | {r['mean_success']:.3f} | "
            f"{r['median_planning_time']:.2f} | {left} | {paper} |"
        )
    return head + "\n".join(lines) + "\n"


def write_summary(out: Path, records: list[dict]) -> list[dict]:
    rows = summarize(records)
    atomic_write_text(out / "summary.json", json.dumps(rows, indent=1))
    atomic_write_text(out / "table.md", markdown_table(rows))
    return rows


def sweep_table(records: list[dict]) -> str:
    groups: dict[tuple, list[dict]] = {}
    for r in records:
        groups.setdefault((r["planner"], r["samples"], r["refine"], r["iters"]), []).append(r)
    lines = [
        "| planner | samples | refine | iters | trials | norm. cost after 1 push | "
        "model-predicted norm. cost | median plan time (s) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for (planner, samples, refine, iters), rs in sorted(groups.items()):
        lines.append(
            f"| {planner} | {samples} | {refine} | {iters} | {len(rs)} | "
            f"{np.mean([r['normalized_cost'] for r in rs]):.4f} | "
            f"{np.mean([r['predicted_normalized_cost'] for r in rs]):.4f} | "
            f"{np.median([r['planning_time'] for r in rs]):.2f} |"
        )
    return "\n".join(lines) + "\n"


def run_sample_sweep(args, model, env, planners: list[str], out: Path) -> int:
    """One planned + executed gather push per trial and sample count (paired: same scene)."""
    import torch

    from ..planning import config_for_model, plan_push
    from ..tasks import Task, sample_scene

    counts = [int(c) for c in args.sweep_samples.split(",") if c]
    path = out / "sweep.jsonl"
    records = read_trials(path)
    done = {r["key"] for r in records}
    for trial in range(args.trials):
        seed = args.seed + trial
        scene = sample_scene("gather", np.random.default_rng(seed), env.grid)
        for planner in planners:
            for n in counts:
                cfg = config_for_model(
                    model,
                    planner=planner,
                    samples=n,
                    refine=max(1, n // 8),
                    iters=args.iters,
                    seed=trial,
                )
                key = run_key("sweep", planner, cfg, trial)
                if key in done:
                    continue
                obs, info = env.reset(seed=seed, options=scene)
                task = Task.from_info("gather", info, env.grid)
                cost0 = float(task.eval_cost(torch.from_numpy(obs).double()))
                plan = plan_push(model, obs, task, cfg, seed=seed * 1000)
                with torch.no_grad():
                    s0 = torch.from_numpy(obs)[None]
                    predicted = model.rollout(s0, plan.waypoints[None])[0, -1]
                    if cfg.drift_correction:  # scored as the planner scores it
                        predicted = predicted - model.drift(s0, cfg.num_points - 1)[0, -1]
                    if task.weights.conserve_mass:
                        predicted = task.mass_balanced(predicted[None], s0)[0][0]
                obs, _, _, _, info = env.step(plan.waypoints.numpy())
                rec = {
                    "key": key,
                    "trial": trial,
                    "planner": planner,
                    "samples": n,
                    "refine": cfg.refine,
                    "iters": cfg.iters,
                    "planning_time": plan.planning_time,
                    "predicted_normalized_cost": float(task.eval_cost(predicted.double())) / cost0,
                    "initial_cost": cost0,
                    "normalized_cost": float(task.eval_cost(torch.from_numpy(obs).double()))
                    / cost0,
                    "success": task.success(info["object_poses"][:, :2]),
                }
                append_trial(path, rec)
                records.append(rec)
                print(f"{key}: normalized cost {rec['normalized_cost']:.4f}", flush=True)
                atomic_write_text(out / "sweep.md", sweep_table(records))
    print(sweep_table(records))
    return 0


def main(args: argparse.Namespace) -> int:
    import sys

    out = Path(args.out)
    settings = [s for s in args.settings.split(",") if s]
    bad = [s for s in settings if s not in SETTINGS]
    if bad:
        print(f"--settings: unknown {bad}; choose from {list(SETTINGS)}", file=sys.stderr)
        return 2
    from ..planning import (
        PLANNERS,
        config_for_model,
        env_for_model,
        planner_options,
        run_episode,
    )

    gather_planners = [p for p in args.planners.split(",") if p]
    other_planners = [p for p in args.other_planners.split(",") if p]
    bad = [p for p in gather_planners + other_planners if p not in PLANNERS]
    if bad or args.trials < 1 or args.pushes < 1 or not 0 <= args.first_trial < args.trials:
        print(
            f"bad planners {bad}, non-positive --trials/--pushes or --first-trial outside "
            "[0, --trials)",
            file=sys.stderr,
        )
        return 2
    out.mkdir(parents=True, exist_ok=True)
    jsonl = out / "trials.jsonl"
    records = read_trials(jsonl)
    if args.summarize_only:
        print(markdown_table(write_summary(out, records)))
        if args.paired:
            base = read_trials(Path(args.paired) / "trials.jsonl")
            if not base:
                print(f"--paired: no trials in {args.paired}", file=sys.stderr)
                return 2
            print(paired_table(paired_comparison(records, base)))
        return 0
    import torch

    from ..model import NFDModel

    torch.set_num_threads(max(1, args.threads))

    try:
        model = NFDModel.load(args.checkpoint) if args.checkpoint else NFDModel.pretrained()
    except ValueError as e:
        print(f"evaluate.py --rollout: {e}", file=sys.stderr)
        return 2
    for p in model.parameters():
        p.requires_grad_(False)
    done = {r["key"] for r in records}
    try:
        weights = parse_weights(args.weight)
    except ValueError as e:
        print(f"evaluate.py --rollout: {e}", file=sys.stderr)
        return 2
    env = env_for_model(model, num_objects=args.num_objects)
    if args.sweep_samples:
        code = run_sample_sweep(args, model, env, gather_planners, out)
        env.close()
        return code
    for trial in range(args.first_trial, args.trials):
        for setting in settings:
            kind, obstacle = SETTINGS[setting]
            for planner in gather_planners if kind == "gather" else other_planners:
                cfg = config_for_model(
                    model,
                    planner=planner,
                    **planner_options(args),
                    seed=trial,
                )
                key = run_key(setting, planner, cfg, trial, weights)
                if key in done:
                    continue
                budget = budget_label(planner, cfg, weights)
                rec = run_episode(
                    env, model, kind, cfg, args.seed + trial, args.pushes, obstacle, weights=weights
                )
                rec.update(
                    key=key, setting=setting, planner_name=planner, budget=budget, trial=trial
                )
                append_trial(jsonl, rec)
                records.append(rec)
                last = rec["pushes"][-1]
                print(
                    f"{key}: normalized cost {last['normalized_cost']:.4f} success "
                    f"{last['success']:.3f} median plan "
                    f"{np.median([p['planning_time'] for p in rec['pushes']]):.2f} s",
                    flush=True,
                )
                write_summary(out, records)
    env.close()
    print(markdown_table(write_summary(out, records)))
    return 0
