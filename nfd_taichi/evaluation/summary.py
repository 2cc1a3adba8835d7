"""Statistics of rollout records: one row per (split, setting, planner, budget) with means
and standard errors over trials, and paired differences against a base run."""

from __future__ import annotations

import re
from collections.abc import Sequence

import numpy as np

from .. import metrics
from ..grid import Grid
from .optimism import gain_stats, lost_after_full, padded_success, repeats_null_push, settled_share

# the paper's Tables 1-2 (w/o obstacle) and 4 (w/ obstacle): (cost, success) by (setting,
# planner, model family); the family of a row's model label: ``model_family``
PAPER = {
    ("gather", "rs", "nfd"): (0.0819, 0.8),
    ("gather", "opt", "nfd"): (0.0197, 0.966),
    ("gather", "curve", "nfd"): (0.0416, 0.936),
    ("gather", "rs", "nfd single"): (0.1677, 0.744),
    ("gather", "opt", "nfd single"): (0.07173, 0.899),
    ("gather", "rs", "dvf"): (1.103, 0.014),  # DVF Seq. Pred.
    ("gather", "opt", "dvf"): (1.126, 0.015),
    ("gather", "rs", "dvf single"): (0.1838, 0.606),
    ("gather", "opt", "dvf single"): (0.1498, 0.768),
    ("gather", "rs", "dpi"): (0.448, 0.125),
    ("gather", "opt", "dpi"): (0.2325, 0.449),
    ("gather", "oc-rs", "oc"): (0.1265, 0.459),  # the object-centric (OC) row, RS
    ("gather+obstacle", "curve", "nfd"): (0.1318, 0.838),
    ("gather+obstacle", "opt", "nfd"): (0.3820, 0.455),  # the paper's "Linear" row
}


def model_family(label: str) -> str:
    """The paper's name for a model label: ``nfd``, ``dvf``, ``dvf_improved``, ``dpi`` or
    ``oc``, with `` single`` for a model predicting a whole push in one step."""
    label = re.sub(r" \[[0-9a-f]{8}\]$", "", label)  # ``record_model``'s weights tag
    head = label.split(" ")[0].lower()
    family = {"dvf-improved": "dvf_improved"}.get(head, head)
    return family + (" single" if label.endswith(" single") else "")


# the paper's appendix ablation: (sequential MSE, RS rollout loss) by (sweep model, transitions)
PAPER_SIZES = {
    ("nfd", 2000): (6.97e-4, 0.1348),
    ("nfd", 6000): (4.79e-4, 0.0993),
    ("nfd", 20000): (4.42e-4, 0.0819),
    ("dvf_improved", 2000): (1.43e-3, 0.4155),
    ("dvf_improved", 6000): (6.77e-4, 0.1727),
    ("dvf_improved", 20000): (5.67e-4, 0.1001),
    ("dvf", 2000): (3.98e-3, 1.088),
    ("dvf", 6000): (1.81e-3, 1.06),
    ("dvf", 20000): (2.13e-3, 1.103),
}


# the paper's Table 5: NFD-Curve gather cost, zero-shot, by scene label (``scene_label``)
PAPER_ZERO_SHOT = {
    "num_objects=200,objects=octahedra": 0.0905,
    "num_objects=1,objects=disk": 0.0003,
    "pusher_length=0.075": 0.0156,
    "pusher_length=0.04": 0.1179,
}


def paper_numbers(
    setting: str, planner: str, scene: str, model: str = "NFD"
) -> tuple[float | None, float | None]:
    """The paper's (cost, success) for a row (``model``: its label), where it reports one."""
    family = model_family(model)
    if not scene:
        return PAPER.get((setting, planner, family), (None, None))
    if (setting, planner, family) == ("gather", "curve", "nfd") and scene in PAPER_ZERO_SHOT:
        return PAPER_ZERO_SHOT[scene], None
    return None, None


def mean_and_se(values) -> tuple[float, float]:
    """Mean and standard error of the mean (sample std / √n; NaN for fewer than 2 values)."""
    v = np.asarray(values, dtype=np.float64)
    se = float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else float("nan")
    return float(v.mean()), se


def _record_grid(record: dict) -> Grid:
    return Grid.from_dict(record["grid"]) if "grid" in record else Grid()


def _centres(poses) -> np.ndarray:
    return np.asarray(poses, dtype=np.float64)[:, :2]


def record_leftovers(record: dict) -> dict[str, int] | None:
    """``metrics.leftover_counts`` of a trial record's final object poses; None where the
    record does not know them (a loop replayed from its records, ``optimism.stayed_at``)."""
    if record.get("final_object_poses") is None:
        return None
    xy = _centres(record["final_object_poses"])
    return metrics.leftover_counts(xy, record["goals"], _record_grid(record))


def record_workspace(record: dict) -> tuple[float | None, int | None]:
    """A trial's objects on the workspace (``Grid.contains``, sides included): the share on
    it at reset, what the field shows the planner and so the most a planner that pushes on
    the workspace gathers, but for an object brought back onto it; and the count on it at
    reset and off it at the end, pushed beyond a side or sliding there on a slippery table,
    out of every later field. Each None where the record keeps no initial (or final) poses."""
    start = (record.get("initial") or {}).get("object_poses")
    if not start:
        return None, None
    grid, end = _record_grid(record), record.get("final_object_poses")
    on = grid.contains(_centres(start))
    left = None if end is None else int((on & ~grid.contains(_centres(end))).sum())
    return float(on.mean()), left


GROUP_FIELDS = ("split", "setting", "scene", "model", "planner", "budget")  # what makes a row


def record_model(r: dict) -> str:
    """The model a record's planner planned with (a planner's own, ``planner_model_label``,
    also for records stored with the field model the run was given), else its ``model``,
    with its weights' tag (``weights_tag``) where the record names one: trials of two
    trainings of one architecture are two rows."""
    from ..policies import own_model_label

    own = own_model_label(r["planner_name"])
    if own:
        return own
    tag = r.get("model_weights")
    return r.get("model", "") + (f" [{tag}]" if tag else "")


def record_loop_seconds(r: dict) -> list[float]:
    """Seconds each executed push of record ``r`` costs the loop with a robot executing it
    (``planning.ahead.loop_seconds``); records without ``execution_time`` get it from their
    waypoints at the env's default speeds (``execution.push_duration``)."""
    from ..execution import push_duration
    from ..planning.ahead import loop_seconds

    length = float(r.get("pusher", {}).get("length", 0.05))
    pushes = [p if p.get("stay") or "execution_time" in p
              else {**p, "execution_time": push_duration(p["waypoints"], length)}
              for p in r["pushes"]]  # fmt: skip
    return loop_seconds(pushes)


def _group(r: dict) -> tuple:
    return (r.get("split", "dev"), r["setting"], r.get("scene_label", ""), record_model(r),
            r["planner_name"], r["budget"])  # fmt: skip


def _rows_of(records: list[dict]) -> list[tuple[tuple, list[dict]]]:
    """The records grouped by report row (``_group``), in the rows' order."""
    groups: dict[tuple, list[dict]] = {}
    for r in records:
        groups.setdefault(_group(r), []).append(r)
    return sorted(groups.items())


def summarize(records: list[dict]) -> list[dict]:
    """One row per (split, setting, planner, budget): means ± standard errors over trials of
    the last push's metrics, planning-time percentiles, leftovers."""
    rows = []
    for group, rs in _rows_of(records):
        _, setting, scene, model, planner, _ = group
        last = [r["pushes"][-1] for r in rs]
        times = np.asarray([p["planning_time"] for r in rs for p in r["pushes"]])
        loop = [t for r in rs for t in record_loop_seconds(r)]
        paper_cost, paper_success = paper_numbers(setting, planner, scene, model or "NFD")
        left = [record_leftovers(r) for r in rs if r["goals"]]
        by_push = padded_success(rs)
        cost, cost_se = mean_and_se([p["normalized_cost"] for p in last])
        success, success_se = mean_and_se([p["success"] for p in last])
        shares, departed = zip(*(record_workspace(r) for r in rs), strict=True)
        start = mean_and_se(shares) if None not in shares else (None, None)
        rows.append(
            {
                **dict(zip(GROUP_FIELDS, group, strict=True)),
                "trials": len(rs),
                "mean_normalized_cost": cost,
                "se_normalized_cost": cost_se,
                "mean_success": success,
                "se_success": success_se,
                "mean_on_workspace_at_start": start[0],
                "se_on_workspace_at_start": start[1],
                "mean_success_by_push": by_push.mean(0).tolist(),
                "se_success_by_push": [mean_and_se(c)[1] for c in by_push.T],
                "median_planning_time": float(np.median(times)),
                "p90_planning_time": float(np.percentile(times, 90)),
                "max_planning_time": float(np.max(times)),
                "share_of_pushes_over_10s": float(np.mean(times > 10.0)),
                # with a robot executing each push while the next is planned ahead (if so)
                "median_loop_time": float(np.median(loop)) if loop else None,
                "blocked_pushes": int(sum(p["blocked"] for r in rs for p in r["pushes"])),
                "leftover_objects": {k: sum(c[k] for c in left) for k in left[0]}
                if left and None not in left else None,
                "left_workspace": None if None in departed else sum(departed),
                "paper_cost": paper_cost,
                "paper_success": paper_success,
                "gain": gain_stats(rs),
                "lost_after_full": sum(lost_after_full(r) for r in rs),
                "repeated_null_push": sum(repeats_null_push(r) for r in rs),
                "settled_share": settled_share(rs),
                "stopped": {
                    why: sum(r.get("stopped", {}).get("why") == why for r in rs)
                    for why in ("success", "stay")
                },  # fmt: skip
            }
        )
    return rows


def pile_goal_distance(record: dict) -> float | None:
    """The distance (m) from the scene's pile centre to its goal's centre; None for a scene
    without a pile centre or without exactly one goal."""
    scene = record.get("scene") or {}
    goals = scene.get("goals") or []
    if "pile_center" not in scene or len(goals) != 1:
        return None
    return float(np.hypot(*np.subtract(scene["pile_center"], goals[0]["center"])))


def by_distance(records: list[dict]) -> list[dict]:
    """Per row of ``summarize`` whose trials all have one pile and one goal: final success of
    the trials whose pile starts nearer the goal than the row's median distance, and of the
    rest (the median trial, for an odd count, with the farther half); rows in the same order,
    those without distances left out."""
    out = []
    for group, rs in _rows_of(records):
        d = [pile_goal_distance(r) for r in rs]
        if len(rs) < 2 or any(x is None for x in d):
            continue
        order = np.argsort(d, kind="stable")
        half = len(rs) // 2
        success = np.array([r["pushes"][-1]["success"] for r in rs])
        near, far = success[order[:half]], success[order[half:]]
        out.append({
            **dict(zip(GROUP_FIELDS, group, strict=True)),
            "trials": len(rs), "median_distance": float(np.median(d)),
            "distance_range": [float(min(d)), float(max(d))],
            "near": dict(zip(("mean", "se"), mean_and_se(near), strict=True), trials=len(near)),
            "far": dict(zip(("mean", "se"), mean_and_se(far), strict=True), trials=len(far)),
        })  # fmt: skip
    return out


def worst_trials(records: list[dict]) -> list[tuple[dict, dict]]:
    """Per row of ``summarize`` (same order): the row's trial with the lowest final success
    (ties: the higher final cost, then the lower trial number) and its leftovers — the
    episode to look at where a row falls short."""
    out = []
    for _, rs in _rows_of(records):
        worst = min(rs, key=lambda r: (r["pushes"][-1]["success"],
                                       -r["pushes"][-1]["normalized_cost"], r["trial"]))  # fmt: skip
        out.append((worst, record_leftovers(worst) if worst["goals"] else None))
    return out


def split_gaps(rows: list[dict]) -> list[dict]:
    """Per (setting, scene, model, planner, budget) run on both the dev and the test split:
    final success and cost on each and dev − test with its standard error (independent
    trials: √(se_dev² + se_test²)) — how much the choices made on dev fit its trials."""
    by = {(r["split"], *(r[k] for k in GROUP_FIELDS[1:])): r for r in rows}
    out = []
    for key, dev in sorted(by.items()):
        if key[0] != "dev" or ("test", *key[1:]) not in by:
            continue
        test = by[("test", *key[1:])]
        gap = {}
        for name in ("success", "normalized_cost"):
            d, t = dev[f"mean_{name}"], test[f"mean_{name}"]
            se = float(np.hypot(dev[f"se_{name}"], test[f"se_{name}"]))
            gap[name] = {"dev": d, "test": t, "gap": d - t, "se": se}
        out.append(
            {**dict(zip(GROUP_FIELDS[1:], key[1:], strict=True)),
             "trials": [dev["trials"], test["trials"]], **gap}
        )  # fmt: skip
    return out


def _outside(records: list[dict]) -> int | None:
    """The objects ``records`` left outside the goals in all, None where one does not know."""
    counts = [record_leftovers(r) for r in records] if records[0]["goals"] else [None]
    return None if None in counts else sum(c["outside"] for c in counts)


PAIR_FIELDS = ("scene", "planner")  # what a pairing may look across (``paired_comparison``)


def paired_on(across: Sequence[str] = ()) -> str:
    """The fields a paired trial matches its base on, in words, ``across`` left out."""
    return ", ".join(f for f in ("split", "setting", "scene", "planner") if f not in across)


def paired_comparison(records: list[dict], base: list[dict], across: Sequence[str] = ()) -> list[dict]:
    """Per group of ``records``: final success against ``base``'s trial of the same split,
    setting, scene, planner and trial number (any budget), over the trials both have — the mean of
    each, the mean difference and its standard error, and the objects left outside. ``across``
    (of ``PAIR_FIELDS``) drops the scene or the planner from that match: a scene option against
    the plain scene's trials of the same seeds, a planner against another's. The base
    trial of the same model is taken where the base has one (a base of several models pairs
    each model with itself), else the base's only trial of that number (one model against
    another); ``ValueError`` where several base models hold it and none is the record's."""
    bad = sorted(set(across) - set(PAIR_FIELDS))
    if bad:
        raise ValueError(f"cannot pair across {bad}: choose from {list(PAIR_FIELDS)}")

    def trial_of(r: dict) -> tuple:
        return (r.get("split", "dev"), r["setting"],
                "" if "scene" in across else r.get("scene_label", ""),
                "" if "planner" in across else r["planner_name"], r["trial"])  # fmt: skip

    by_trial: dict[tuple, dict[str, dict]] = {}
    for r in base:
        by_trial.setdefault(trial_of(r), {})[record_model(r)] = r
    groups: dict[tuple, list[tuple[dict, dict]]] = {}
    for r in records:
        trial, model = trial_of(r), record_model(r)
        candidates = by_trial.get(trial, {})
        b = candidates.get(model)
        if b is None and len(candidates) > 1:
            raise ValueError(
                f"--paired: trial {trial} of {model!r} has base trials of {sorted(candidates)} "
                "and none of its own model; narrow the base with --base-where model=..."
            )
        if b is None and candidates:
            (b,) = candidates.values()
        if b is not None:
            groups.setdefault(_group(r), []).append((r, b))
    rows = []
    for group, pairs in sorted(groups.items()):
        after = np.array([r["pushes"][-1]["success"] for r, _ in pairs])
        before = np.array([b["pushes"][-1]["success"] for _, b in pairs])
        diff, se = mean_and_se(after - before)
        left = [_outside(side) for side in ([b for _, b in pairs], [r for r, _ in pairs])]
        rows.append(
            {
                **dict(zip(GROUP_FIELDS, group, strict=True)),
                "trials": len(pairs),
                "success_before": float(before.mean()),
                "success_after": float(after.mean()),
                "difference": diff,
                "standard_error": se,
                "left_outside_before": left[0],
                "left_outside_after": left[1],
            }
        )
    return rows
