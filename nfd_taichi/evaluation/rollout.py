"""Closed-loop rollout evaluation (paper Tables 2 and 4): random piles and goals, 10 pushes a
trial, planners × settings, on a seed split.

Every finished trial is appended to ``OUT/trials.jsonl`` and a rerun skips the trials already
there (resumable). Trials run trial-major (trial 0 of every configuration, then trial 1, ...),
so a run stopped early still covers every configuration. ``OUT/report.{md,json}`` is
rewritten after every trial. Each trial is one task of a ``nfd_taichi.distributed`` backend
(default: one after another in this process); only this process writes ``OUT``, and only
one process at a time (an advisory lock held for the run: a second one is refused).

What a run holds and how its trials are keyed: ``rollout_config``.
"""

from __future__ import annotations

import copy
import json
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from ..atomic_io import atomic_write_json
from ..grid import Grid
from ..models.checkpoint import weights_tag
from ..planning import PlannerConfig, config_for_model, model_on_grid
from ..policies import own_model_label, planner_model_label
from ..reports import git_commit
from ..scene import far_distance
from . import seeds
from .episode import env_for_model, run_episode
from .report import write_rollout_report
from .rollout_config import (
    DEFAULT_SETTINGS,
    PRESETS,
    SCENE_OPTIONS,
    SETTINGS,
    WORKSPACE,
    RolloutConfig,
    budget_label,
    check_workspace,
    env_options,
    policy_tag,
    run_key,
    scene_label,
    weight_changes,
)
from .store import append_record, check_unique_keys, owned_folder, read_records


def workspace_grid(model, scene: dict) -> Grid:
    """The grid of ``scene``: the model's, or its workspace at the model's resolution and
    centre (``ValueError`` if a side is not a whole number of pixels or the model cannot run
    on it, ``model_on_grid``)."""
    if WORKSPACE not in scene:
        return model.grid
    grid = model.grid.with_sides(*check_workspace(scene[WORKSPACE]))
    model_on_grid(model, grid)
    return grid


def for_model(config: RolloutConfig, model) -> RolloutConfig:
    """``config`` checked against ``model``: its workspace must fit the model's pixels, and a
    workspace that is the model's own grid is dropped, so those trials keep the keys of the
    trials run without one."""
    grid = workspace_grid(model, config.scene)
    if WORKSPACE in config.scene and grid == model.grid:
        return replace(config, scene=env_options(config.scene))
    return config


def scene_model(model, scene: dict):
    """The model rendering the blade of ``scene`` (a shallow copy when the length changes),
    and the other ``EnvConfig`` overrides of ``scene``."""
    if "pusher_length" in scene:  # a longer blade is a different input, not a different model
        model = copy.copy(model)
        model.pusher_length = float(scene["pusher_length"])
    return model, {k: v for k, v in env_options(scene).items() if k != "pusher_length"}


def scene_model_and_env(model, scene: dict):
    """The env of ``scene`` (``EnvConfig`` overrides) on its workspace (``workspace_grid``),
    and the model rendering the blade that env pushes with (``scene_model``) on that grid."""
    grid = workspace_grid(model, scene)
    model, rest = scene_model(model, scene)
    model = model_on_grid(model, grid)
    return model, env_for_model(model, grid=grid, **rest)


@dataclass(frozen=True)
class Trial:
    """One trial to run: its store key, trial number, setting and planner configuration."""

    key: str
    trial: int
    setting: str
    planner: str
    cfg: PlannerConfig


def pending_trials(config: RolloutConfig, model, done: set[str]) -> list[Trial]:
    """The trials of ``config`` whose keys are not in ``done``, trial-major."""
    model, _ = scene_model(model, config.scene)
    out = []
    for trial in range(config.first_trial, config.trials):
        for setting in config.settings:
            for planner in config.planners_for(setting):
                cfg = config_for_model(model, planner=planner, **config.planner, seed=trial)
                key = run_key(
                    config.split,
                    setting,
                    planner,
                    cfg,
                    trial,
                    config.weights,
                    config.scene,
                    config.keep_going,
                )
                if key not in done:
                    out.append(Trial(key, trial, setting, planner, cfg))
    return out


def run_trial(config: RolloutConfig, model, env, t: Trial, commit: str | None) -> dict:
    """The record of trial ``t`` run with ``model`` (already ``scene_model``'s) in ``env``."""
    kind, obstacle, far = SETTINGS[t.setting]
    seed = seeds.scene_seed(config.split, t.trial)
    rec = run_episode(
        env, model, kind, t.cfg, seed, config.pushes, obstacle, weights=config.weights,
        min_goal_distance=far_distance(env.grid, far), stop_at_success=not config.keep_going,
    )  # fmt: skip
    rec.update(
        key=t.key,
        split=config.split,
        setting=t.setting,
        planner_name=t.planner,
        model=planner_model_label(t.planner, model),
        # a planner with a model of its own does not plan with ``model``'s weights
        model_weights=None if own_model_label(t.planner) else weights_tag(model),
        budget=budget_label(t.planner, t.cfg, config.weights, t.setting)
        + (", on after success" if config.keep_going else ""),
        trial=t.trial,
        scene_options=dict(config.scene),
        scene_label=scene_label(config.scene),
        commit=commit,
    )
    return rec


def check_same_weights(records: list[dict], trials: list[Trial], model, store: Path) -> None:
    """``ValueError`` if ``store`` holds one of ``trials`` planned with other weights than
    ``model``'s (its ``weights_tag``): a run resumed with a changed checkpoint would skip
    those trials and leave one evaluation made of two models' trials. Records without a
    tag, and planners with a model of their own, are not compared."""
    tag = weights_tag(model)
    through_model = {t.key for t in trials if not own_model_label(t.planner)}
    for r in records:
        theirs = r.get("model_weights")
        if r.get("key") in through_model and theirs is not None and theirs != tag:
            raise ValueError(
                f"{store} holds trial {r['key']} planned with weights {theirs}, not this "
                f"model's {tag}: the checkpoint changed since the run began; evaluate it into "
                "another --out"
            )


def trial_task(config: RolloutConfig, model, t: Trial, commit: str | None) -> dict:
    """``run_trial`` in an env of its own (a worker's task: its own pybullet client)."""
    model, env = scene_model_and_env(model, config.scene)
    try:
        return run_trial(config, model, env, t, commit)
    finally:
        env.close()


def run_rollouts(
    config: RolloutConfig,
    model,
    out: str | Path,
    command: str,
    on_trial: Callable[[dict], None] | None = None,
    backend=None,
    progress: bool = False,
) -> list[dict]:
    """Run every missing trial of ``config`` with ``model`` into ``OUT/trials.jsonl``; returns
    all records of the store. ``command`` heads the report. Trials run on ``backend`` (a
    ``nfd_taichi.distributed`` backend; None: one after another in this process, in one
    env); ``progress`` shows a bar over the missing trials. The run holds ``OUT`` (an advisory
    lock, ``store.owned_folder``): another run on it raises ``locking.InUse`` (a
    ``ValueError``) before anything is written, and a torn last record (a killed run's) is
    cut off and its trial run again."""
    config = for_model(config, model)  # before anything is written
    with owned_folder(out) as out:  # one run a folder: no trial recorded twice
        return _run_owned(config, model, out, command, on_trial, backend, progress)


def _run_owned(config, model, out: Path, command, on_trial, backend, progress) -> list[dict]:
    from tqdm import tqdm

    # one entry a scene, so the runs of a preset sharing OUT each keep their settings
    configs = (
        json.loads((out / "config.json").read_text()) if (out / "config.json").exists() else {}
    )
    configs[scene_label(config.scene) or "training"] = {"command": command, **config.to_dict()}
    store = out / "trials.jsonl"
    records = read_records(store)
    check_unique_keys(records, store)  # before anything is written
    check_same_weights(records, pending_trials(config, model, set()), model, store)
    atomic_write_json(out / "config.json", configs)
    todo = pending_trials(config, model, {r["key"] for r in records})
    commit = git_commit()
    env = None
    if backend is None:
        scene_m, env = scene_model_and_env(model, config.scene)
        results = (run_trial(config, scene_m, env, t, commit) for t in todo)
    else:
        results = backend.imap(trial_task, ((t, commit) for t in todo), common=(config, model))
    bar = tqdm(total=len(todo), disable=not progress, unit="trial")
    try:
        for rec in results:
            append_record(store, rec)
            records.append(rec)
            write_rollout_report(out / "report", records, command)
            bar.update(1)
            if on_trial is not None:
                on_trial(rec)
    finally:
        bar.close()
        results.close()
        if env is not None:
            env.close()
    return records


def rollout_checkpoints(
    runs: dict[str, Path],
    config: RolloutConfig,
    command: str,
    on_row: Callable[[str, dict], None] | None = None,
) -> dict[str, dict]:
    """The closed-loop rollouts of ``config`` with each trained model of ``runs`` (name →
    run folder holding its ``best.pt``), each into ``FOLDER/rollout`` (resumable, as
    ``run_rollouts``), one model after another: name → its one report row
    (``summary.summarize``: a single setting and planner). ``on_row(name, row)`` after each."""
    from ..models import load_model
    from .summary import summarize

    if len(config.settings) != 1 or len(config.planners_for(config.settings[0])) != 1:
        raise ValueError(f"one setting and one planner a model, got {config.settings}, "
                         f"{config.planners_for(config.settings[0])}")  # fmt: skip
    rows = {}
    for name, folder in runs.items():
        model = load_model(Path(folder) / "best.pt").requires_grad_(False)
        records = run_rollouts(config, model, Path(folder) / "rollout", command)
        rows[name] = summarize(records)[0]
        if on_row is not None:
            on_row(name, rows[name])
    return rows


__all__ = [
    "DEFAULT_SETTINGS",
    "PRESETS",
    "SCENE_OPTIONS",
    "SETTINGS",
    "WORKSPACE",
    "RolloutConfig",
    "Trial",
    "budget_label",
    "check_same_weights",
    "check_workspace",
    "env_options",
    "for_model",
    "pending_trials",
    "policy_tag",
    "rollout_checkpoints",
    "run_key",
    "run_rollouts",
    "run_trial",
    "scene_label",
    "scene_model",
    "scene_model_and_env",
    "trial_task",
    "weight_changes",
    "workspace_grid",
]
