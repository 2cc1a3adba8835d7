"""How far the planner can be trusted, from trial records: each push's predicted gain
against its realised one (``run_episode``), success lost after the pile was once all in, and
pushes repeated after they changed nothing."""

from __future__ import annotations

from dataclasses import fields

import numpy as np

from ..planning.search import AVOID_RADIUS

# a push "changed nothing" when it moved less than NULL_MOVED pixels of mass (under half a
# 1 cm cube at 6.25 mm pixels), or, in records without ``moved_mass``, when the evaluation
# cost moved by less than NULL_CHANGE of the trial's start cost (blind to mass moved inside
# a goal); a later push repeats it when its start and end lie as close as the search's
# avoided pushes (m)
NULL_MOVED = 1.0
NULL_CHANGE = 0.002
REPEAT_RADIUS = AVOID_RADIUS
# success lost after first reaching 1.0 that counts as undoing a finished pile
LOST_AFTER_FULL = 0.05


def gain_stats(records: list[dict]) -> dict | None:
    """Over every executed push with a prediction: the mean predicted and realised gain
    (± standard error over pushes), their totals and ratio (realised / predicted), and how
    many pushes predicted to gain realised less than half of it; None where no push of
    ``records`` carries a prediction."""
    pairs = [
        (p["predicted_gain"], p["realised_gain"])
        for r in records
        for p in r["pushes"]
        if p.get("predicted_gain") is not None and not p.get("stay")
    ]
    if not pairs:
        return None
    pred, real = np.asarray(pairs, dtype=np.float64).T
    n = len(pred)

    def se(v: np.ndarray) -> float:
        return float(v.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan")

    hopeful = pred > 0
    short = hopeful & (real < 0.5 * pred)
    return {
        "pushes": n,
        "mean_predicted": float(pred.mean()),
        "se_predicted": se(pred),
        "mean_realised": float(real.mean()),
        "se_realised": se(real),
        "total_predicted": float(pred.sum()),
        "total_realised": float(real.sum()),
        "realised_share": float(real.sum() / pred.sum()) if pred.sum() > 0 else float("nan"),
        "under_half": int(short.sum()),
        "share_under_half": float(short.sum() / max(int(hopeful.sum()), 1)),
    }


def settled_share(records: list[dict]) -> float | None:
    """The share of the mass executed pushes moved that moved after their last waypoint
    (``settled_mass`` over ``moved_mass``, summed over pushes); None where no push records it."""
    pairs = [(p["settled_mass"], p["moved_mass"]) for r in records for p in r["pushes"]
             if p.get("settled_mass") is not None and not p.get("stay")]  # fmt: skip
    if not pairs:
        return None
    settled, moved = np.asarray(pairs, dtype=np.float64).sum(0)
    return float(settled / moved) if moved > 0 else float("nan")


def lost_after_full(record: dict) -> bool:
    """Whether the trial lost more than ``LOST_AFTER_FULL`` success after first reaching 1."""
    success = [p["success"] for p in record["pushes"]]
    full = next((k for k, s in enumerate(success) if s >= 1.0), None)
    return full is not None and min(success[full:]) < 1.0 - LOST_AFTER_FULL


def repeats_null_push(record: dict) -> bool:
    """Whether a push of the trial repeats (``REPEAT_RADIUS``) an earlier push that changed
    nothing (``NULL_MOVED``, or ``NULL_CHANGE`` where a push has no ``moved_mass``); False for
    records without costs or waypoints."""
    cost0 = record.get("initial", {}).get("cost")
    if cost0 is None:
        return False
    before, null = cost0, []
    for p in record["pushes"]:
        if p.get("stay") or "waypoints" not in p:
            continue
        w = np.asarray(p["waypoints"], dtype=np.float64)[[0, -1], :2]
        if any(np.hypot(*(w - n).T).max() < REPEAT_RADIUS for n in null):
            return True
        if p.get("moved_mass") is not None:
            still = p["moved_mass"] < NULL_MOVED
        else:
            still = abs(p["cost"] - before) < NULL_CHANGE * max(cost0, 1e-9)
        if still:
            null.append(w)
        before = p["cost"]
    return False


def padded_success(records: list[dict]) -> np.ndarray:
    """Success after each push ``[trials, pushes]`` over the pushes every trial's budget
    (``push_budget``; the pushes made where a record has none) has: a trial that stopped
    early (at success, or staying) keeps its last value for the pushes it did not make."""
    n = min(r.get("push_budget", len(r["pushes"])) for r in records)
    rows = []
    for r in records:
        s = [p["success"] for p in r["pushes"]][:n]
        rows.append(s + [s[-1]] * (n - len(s)))
    return np.asarray(rows, dtype=np.float64)


def stayed_at(record: dict, min_gain: float) -> dict | None:
    """The trial ``record`` as its loop would have run with ``PlannerConfig.min_gain`` =
    ``min_gain``: the stay is decided after the search and changes no plan, so the loop is
    the recorded one up to the first push predicted to gain no more than ``min_gain``, where
    it stays (the metrics of the push before; the objects' final poses are then unknown,
    None). None for a record that cannot be replayed so: a planner without a predicted gain,
    a horizon of several pushes (its stay weighs the later pushes), or one recorded with a
    higher threshold than ``min_gain``."""
    from ..planning import PlannerConfig
    from .rollout_config import budget_label, record_weights, run_key

    cfg = record.get("planner", {})
    recorded = cfg.get("min_gain", 0.0)
    if cfg.get("horizon", 1) != 1 or (recorded is not None and recorded > min_gain):
        return None
    if not any(p.get("predicted_gain") is not None for p in record["pushes"]):
        return None
    initial = record.get("initial", {})  # the loop's metrics before any push (run_episode)
    pushes, before = [], {"cost": initial.get("cost"), "normalized_cost": 1.0,
                          "success": initial.get("success")}  # fmt: skip
    cut = False
    for p in record["pushes"]:
        gain = p.get("predicted_gain")
        if not p.get("stay") and gain is not None and gain <= min_gain:
            metrics = {k: before[k] for k in ("cost", "normalized_cost", "success")}
            pushes.append({"push": p["push"], "stay": True, "planning_time": p["planning_time"],
                           "predicted_cost": p["predicted_cost"],
                           "still_cost": p["predicted_cost"] + gain, "feasible": p["feasible"],
                           "waypoints": p["waypoints"], "blocked": False, **metrics})  # fmt: skip
            cut = True
            break
        pushes.append(p)
        before = p
    names = {f.name for f in fields(PlannerConfig)}
    planner = PlannerConfig(**{k: v for k, v in cfg.items() if k in names and k != "min_gain"},
                            min_gain=min_gain)  # fmt: skip
    weights = record_weights(record)
    keep_going = record["budget"].endswith(", on after success")
    out = {**record, "pushes": pushes, "planner": {**cfg, "min_gain": min_gain}}
    out["key"] = run_key(record.get("split", "dev"), record["setting"], record["planner_name"],
                         planner, record["trial"], weights, record.get("scene_options"),
                         keep_going)  # fmt: skip
    out["budget"] = budget_label(record["planner_name"], planner, weights, record["setting"]) + (
        ", on after success" if keep_going else ""
    )
    if cut:
        out["stopped"] = {"push": pushes[-1]["push"], "why": "stay"}
        out["final_object_poses"] = None
    return out
