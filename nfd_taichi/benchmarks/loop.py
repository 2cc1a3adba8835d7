"""Planning time in the closed loop: every push of a few dev episodes, as a user waits for
it, and the same pushes planned by another revision of the code in the same run.

- record: closed-loop dev episodes (gather, and gather round an obstacle) in the real
  pybullet env with the default model, NFD-Opt and NFD-Curve at the paper's budget,
  stopping at success. Every push keeps what its plan read (observed field, task,
  failed-push memory, seed) and its planning time.
- replay: a fresh process (``replay_pushes.py``) plans every recorded push again with the
  code of a directory: this checkout, or a git revision checked out into a temporary
  worktree (``baseline``). Replays alternate current and baseline ``rounds`` times, so a
  shared machine's drift falls on both. A fresh process's first push carries kernel
  compilation and loading; it is reported on its own, the median and p90 over the rest.
- the loop's seconds a push with a robot executing each push at the env's speeds, planning
  on the observed field and planning ahead (``planning.ahead``) on the same scenes;
- equal plans: the replays' predicted costs of the same pushes against the loop's own (the
  same code: equal to float rounding) and the baseline's.
"""

from __future__ import annotations

import json
import os
import pickle
import statistics
import subprocess
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from ..evaluation import seeds
from ..evaluation.episode import env_for_model, run_episode
from ..models import load_model
from ..models.checkpoint import DEFAULT_CHECKPOINT
from ..planning import config_for_model
from ..policies import ModelPlanner

# the paper's budget (the planner section's "paper"), each planner in the loop
BUDGET = {"samples": 256, "refine": 256, "iters": 10}
QUICK_BUDGET = {"samples": 8, "refine": 2, "iters": 1}
PLANNERS = ("opt", "curve")
AHEAD_ITERS = 3  # the refining steps of the loop that plans ahead (``planning.ahead``)
REPLAY = Path(__file__).with_name("replay_pushes.py")
REPO = Path(__file__).resolve().parents[2]  # the checkout this package runs from


class _Recorder:
    """The NFD search, keeping each push's inputs and planning time."""

    def __init__(self, model, planner: str, budget: dict) -> None:
        self.inner, self.planner, self.budget = ModelPlanner(model), planner, budget
        self.cases: list[dict] = []

    def plan(self, obs, task, cfg, seed=None):
        plan = self.inner.plan(obs, task, cfg, seed)
        mask = task.obstacle_mask
        self.cases.append({
            "planner": self.planner, "budget": self.budget, "task": task.kind,
            "grid": task.grid.to_dict(), "goals": [dict(g) for g in task.goals],
            "obstacle_mask": None if mask is None else mask.cpu().numpy(),
            "field": np.array(obs.field, dtype=np.float32), "seed": seed,
            "avoid": None if obs.avoid is None else np.array(obs.avoid),
            "seconds": plan.planning_time, "predicted_cost": plan.predicted_cost,
            "task_object": task,  # this process only: replays rebuild it from the above
        })  # fmt: skip
        return plan


def record(model, episodes: int, pushes: int, budget: dict, ahead_iters: int) -> tuple:
    """The pushes of ``episodes`` dev scenes (every other one round an obstacle) for each
    of ``PLANNERS``, in the order they were planned, and each planner's loop seconds a push
    with a robot executing the pushes (``summary.record_loop_seconds``): planning each push
    on the observed field, and planning it ahead (``ahead_iters`` refining steps) on the
    same scenes."""
    from ..evaluation.summary import record_loop_seconds

    env = env_for_model(model)
    cases, loop = [], {}
    try:
        for planner in PLANNERS:
            rec = _Recorder(model, planner, budget)
            cfg = config_for_model(model, planner=planner, **budget)
            seconds: dict = {"sequential": [], "ahead": []}
            for k in range(episodes):
                seed = seeds.scene_seed("dev", k)
                for mode, c, p in (("sequential", cfg, rec),
                                   ("ahead", replace(cfg, ahead_iters=ahead_iters), None)):  # fmt: skip
                    r = run_episode(env, model, "gather", c, seed, pushes, obstacle=k % 2 == 1,
                                    planner=p)  # fmt: skip
                    seconds[mode] += record_loop_seconds(r)
            loop[planner] = {m: statistics.median(v) for m, v in seconds.items()}
            cases += rec.cases
    finally:
        env.close()
    return cases, loop


def replay(root: str | None, cases: list[dict], checkpoint: str) -> list[dict]:
    """Each case planned again by a fresh process on the code at ``root`` (None: the
    installed package): ``{"seconds", "predicted_cost"}`` a push."""
    with tempfile.TemporaryDirectory() as tmp:
        spec, out = Path(tmp) / "cases.pkl", Path(tmp) / "out.json"
        with open(spec, "wb") as f:
            pickle.dump({"threads": torch.get_num_threads(), "checkpoint": checkpoint,
                         "cases": cases}, f)  # fmt: skip
        env = {**os.environ, "NFD_TAICHI_THREADS": str(torch.get_num_threads())}
        subprocess.run([sys.executable, str(REPLAY), root or "-", str(spec), str(out)],
                       check=True, env=env, cwd=tmp)  # fmt: skip
        return json.loads(out.read_text())


def checkout(rev: str, into: str) -> str:
    """A worktree of git revision ``rev`` of this package's repository at ``into``;
    ``ValueError`` where the package is not a git checkout or ``rev`` is unknown."""
    try:
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", into, rev],
                       check=True, capture_output=True, text=True)  # fmt: skip
    except (OSError, subprocess.CalledProcessError) as e:
        detail = getattr(e, "stderr", "") or str(e)
        raise ValueError(f"cannot check out revision {rev!r} of {REPO}: {detail.strip()}") from e
    return into


def check_revision(rev: str) -> None:
    """``ValueError`` unless ``rev`` names a commit of this package's git repository."""
    try:
        subprocess.run(["git", "-C", str(REPO), "rev-parse", "--verify", "--quiet",
                        f"{rev}^{{commit}}"], check=True, capture_output=True)  # fmt: skip
    except (OSError, subprocess.CalledProcessError) as e:
        raise ValueError(
            f"--baseline-rev {rev!r} is not a commit of the repository at {REPO} (a git "
            "checkout of nfd_taichi is needed to time another revision)"
        ) from e


def remove_checkout(path: str) -> None:
    subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", path],
                   check=False, capture_output=True)  # fmt: skip


def _by_planner(cases: list[dict], values: list[dict]) -> dict:
    """Median and p90 seconds a push of ``values`` (one a case) per planner, leaving out the
    first push, which in a fresh process carries kernel compilation and loading
    (``first_s``)."""
    out: dict = {"first_s": values[0]["seconds"]}
    for planner in PLANNERS:
        seconds = [values[i]["seconds"] for i, c in enumerate(cases) if i and c["planner"] == planner]
        out[planner] = {"median_s": statistics.median(seconds), "pushes": len(seconds),
                        "p90_s": float(np.percentile(seconds, 90))} if seconds else None  # fmt: skip
    return out


def _cost_gap(a: list[dict], b: list[dict]) -> float:
    """Largest relative difference of the predicted costs of the same pushes."""
    gaps = [abs(x["predicted_cost"] - y["predicted_cost"]) / max(abs(y["predicted_cost"]), 1.0)
            for x, y in zip(a, b, strict=True)]  # fmt: skip
    return max(gaps) if gaps else 0.0


def run(quick: bool = False, baseline: str | None = None, rounds: int = 1,
        peak: float | None = None) -> dict:  # fmt: skip
    """The loop's pushes timed in the loop and in ``rounds`` alternating replays by this
    code and by git revision ``baseline`` (None: this code only); ``peak``: the matmul
    GFLOP/s of the run, for the share the loop's NFD-Opt pushes achieve."""
    model = load_model(None)
    for p in model.parameters():
        p.requires_grad_(False)
    budget = QUICK_BUDGET if quick else BUDGET
    episodes, pushes = (1, 2) if quick else (4, 5)
    cases, loop_time = record(model, episodes, pushes, budget, AHEAD_ITERS)
    loop = [{"seconds": c["seconds"], "predicted_cost": c["predicted_cost"]} for c in cases]
    local = ("seconds", "predicted_cost", "task_object")
    public = [{k: v for k, v in c.items() if k not in local} for c in cases]
    checkpoint = str(DEFAULT_CHECKPOINT)
    result: dict = {"budget": budget, "threads": torch.get_num_threads(), "baseline": baseline,
                    "rounds": rounds, "loop": _by_planner(cases, loop), "episodes": episodes,
                    "pushes": pushes, "matmul_peak_gflops": peak, "loop_time": loop_time,
                    "ahead_iters": AHEAD_ITERS,
                    "scenes": sorted({c["task"] + (" + obstacle" if c["obstacle_mask"] is not None
                                                   else "") for c in cases})}  # fmt: skip
    print(f"loop: {len(cases)} pushes recorded; {result['loop']}", flush=True)
    if peak:  # the work of one loop push of NFD-Opt (forward and backward through the model)
        from .planner import push_flops

        c = next(c for c in cases if c["planner"] == "opt")
        cfg = config_for_model(model, planner="opt", **budget)
        result["gflop_per_push"] = push_flops(model, c["field"], c["task_object"], cfg) / 1e9
    current, base = [], []
    with tempfile.TemporaryDirectory() as tmp:
        root = checkout(baseline, str(Path(tmp) / "baseline")) if baseline else None
        try:
            for r in range(rounds):
                current.append(replay(None, public, checkpoint))
                print(f"round {r}: current {_by_planner(cases, current[-1])}", flush=True)
                if root:
                    base.append(replay(root, public, checkpoint))
                    print(f"round {r}: baseline {_by_planner(cases, base[-1])}", flush=True)
        finally:
            if root:
                remove_checkout(root)
    result["current"] = [_by_planner(cases, c) for c in current]
    result["cost_gap_current"] = max(_cost_gap(c, loop) for c in current)
    if base:
        result["baseline_runs"] = [_by_planner(cases, b) for b in base]
        result["cost_gap_baseline"] = max(_cost_gap(b, loop) for b in base)
        result["speedup"] = {
            p: statistics.median(b[p]["median_s"] for b in result["baseline_runs"])
            / statistics.median(c[p]["median_s"] for c in result["current"])
            for p in PLANNERS
        }
    result["rows"] = summary_rows(result)
    return result


def summary_rows(result: dict) -> list[dict]:
    """One record a (code, planner): the median over replays of their median and p90
    seconds a push, the first push of a fresh process, and this code's speed-up."""
    rows = []
    runs = {"current": result["current"], "baseline": result.get("baseline_runs", [])}
    for code, replays in runs.items():
        for planner in PLANNERS if replays else ():
            times = [r[planner] for r in replays if r[planner] is not None]
            if not times:
                continue
            rows.append({
                "kind": "closed loop", "code": code, "planner": planner,
                "revision": None if code == "current" else result["baseline"],
                "baseline": result["baseline"],
                "median_s": statistics.median(t["median_s"] for t in times),
                "p90_s": statistics.median(t["p90_s"] for t in times),
                "first_s": statistics.median(r["first_s"] for r in replays),
                "speedup": result.get("speedup", {}).get(planner) if code == "current" else None,
            })  # fmt: skip
    return rows
