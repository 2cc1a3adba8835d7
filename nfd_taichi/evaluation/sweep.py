"""The effect of the sample budget: one planned and executed gather push per trial and sample
count (refine = samples / 8), paired over the same scenes."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from ..atomic_io import atomic_write_json
from ..planning import Task, config_for_model, plan_push
from ..reports import provenance, write_report
from ..scene import sample_scene
from . import seeds
from .episode import env_for_model
from .render import sweep_table
from .rollout import run_key
from .store import append_record, check_unique_keys, owned_folder, read_records


def run_sample_sweep(
    model,
    counts: list[int],
    planners: list[str],
    trials: int,
    split: str,
    iters: int,
    out: str | Path,
    command: str,
    on_record: Callable[[dict], None] | None = None,
) -> list[dict]:
    """Run every missing (trial, planner, count) into ``OUT/sweep.jsonl`` and write
    ``OUT/report.{md,json}``; returns all records. The run holds ``OUT``
    (``store.owned_folder``): another run on it raises ``locking.InUse``."""
    if not counts or any(c < 1 for c in counts):
        raise ValueError(f"sample counts must be positive integers, got {counts}")
    if trials < 1:
        raise ValueError(f"trials must be at least 1, got {trials}")
    seeds.scene_seed(split, trials - 1)  # the split holds this many scenes
    for planner in planners:  # every configuration builds before anything is written
        for n in counts:
            config_for_model(model, planner=planner, samples=n, refine=max(1, n // 8), iters=iters)
    with owned_folder(out) as out:  # one run a folder: no record written twice
        return _sweep_owned(model, counts, planners, trials, split, iters, out, command,
                            on_record)  # fmt: skip


def _sweep_owned(model, counts, planners, trials, split, iters, out: Path, command, on_record):
    path = out / "sweep.jsonl"
    records = read_records(path)
    check_unique_keys(records, path)
    settings = {"counts": counts, "planners": planners, "trials": trials, "split": split}
    atomic_write_json(out / "config.json", {"command": command, **settings, "iters": iters})
    done = {r["key"] for r in records}
    env = env_for_model(model)
    try:
        for trial in range(trials):
            seed = seeds.scene_seed(split, trial)
            scene = sample_scene("gather", np.random.default_rng(seed), env.grid)
            for planner in planners:
                for n in counts:
                    cfg = config_for_model(
                        model, planner=planner, samples=n, refine=max(1, n // 8), iters=iters,
                        seed=trial,
                    )  # fmt: skip
                    key = run_key(split, "sweep", planner, cfg, trial)
                    if key in done:
                        continue
                    records.append(_one_push(model, env, scene, seed, cfg, key, trial, planner))
                    append_record(path, records[-1])
                    print(
                        f"{key}: normalized cost {records[-1]['normalized_cost']:.4f}", flush=True
                    )
    finally:
        env.close()
    prov = provenance(command, seeds.describe(split, 0, trials))
    write_report(
        out / "report", "Sample-budget sweep", sweep_table(records), {"records": records}, prov
    )
    return records


def _one_push(model, env, scene, seed, cfg, key, trial, planner) -> dict:
    obs, info = env.reset(seed=seed, options=scene)
    task = Task.from_info("gather", info, env.grid)
    cost0 = float(task.eval_cost(torch.from_numpy(obs).double()))
    plan = plan_push(model, obs, task, cfg, seed=seed * 1000)
    with torch.no_grad():
        s0 = torch.from_numpy(obs)[None]
        predicted = model.rollout(s0, plan.waypoints[None])[0, -1]
        if cfg.drift_correction:  # scored as the planner scores it
            predicted = predicted - model.drift(s0, cfg.num_points - 1)[0, -1]
    obs, _, _, _, info = env.step(plan.waypoints.numpy())
    return {
        "key": key,
        "trial": trial,
        "planner": planner,
        "samples": cfg.samples,
        "refine": cfg.refine,
        "iters": cfg.iters,
        "planning_time": plan.planning_time,
        "predicted_normalized_cost": float(task.eval_cost(predicted.double())) / cost0,
        "initial_cost": cost0,
        "normalized_cost": float(task.eval_cost(torch.from_numpy(obs).double())) / cost0,
        "success": task.success(info["object_poses"][:, :2]),
    }
