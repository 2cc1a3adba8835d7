"""The paper's Fig. 6 as a generated figure: closed-loop episodes in pybullet, a strip of
frames each, with straight pushes (NFD-Opt) and curved ones (NFD-Curve): the field after
each push with the pushes executed since the previous frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import seeds
from .figure_style import planner_label
from .rollout_config import setting_task

# (setting, planner) of each strip
CASES = (("gather", "opt"), ("gather+obstacle", "curve"))


def strip_episodes(model, cases=CASES, trial: int = 0, split: str = "test", pushes: int = 10,
                   **config) -> list[dict]:  # fmt: skip
    """The records (``run_episode``, with frames) of trial ``trial`` of ``split`` for each
    ``(setting, planner)`` of ``cases``, run as ``evaluate.py rollout`` runs it (stopping at
    success); ``config`` overrides ``PlannerConfig`` fields (a smaller budget for tests)."""
    from ..planning import config_for_model
    from ..scene import far_distance
    from .episode import env_for_model, run_episode

    env = env_for_model(model)
    out = []
    for setting, planner in cases:
        kind, obstacle, far = setting_task(setting)
        planner_label(planner)  # a search planner
        cfg = config_for_model(model, planner=planner, seed=trial, **config)
        rec = run_episode(env, model, kind, cfg, seeds.scene_seed(split, trial), pushes,
                          obstacle, keep_frames=True,
                          min_goal_distance=far_distance(env.grid, far))  # fmt: skip
        rec.update(setting=setting, planner_name=planner)
        out.append(rec)
    env.close()
    return out


def after_push_frames(record: dict) -> list[np.ndarray]:
    """The field at the start and after each executed push (a record with frames)."""
    frames, poses = record.get("frames"), record.get("frame_poses")
    if not frames or poses is None:
        raise ValueError("the episode record has no frames (run it with keep_frames=True)")
    return [np.asarray(f) for f, p in zip(frames, poses, strict=True) if p is None]


def save_rollout_strips(records: list[dict], grid, path: str | Path, columns: int = 6) -> None:
    """A row an episode of ``records`` (``strip_episodes``): up to ``columns`` frames (the
    start, the last push, evenly between), each with the pushes since the frame before it."""
    from ..scene import obstacle_mask
    from .figure_style import PUSH, draw_scene, pyplot, save_figure

    plt = pyplot()
    fig, axes = plt.subplots(len(records), columns, squeeze=False, layout="constrained",
                             figsize=(1.55 * columns, 1.75 * len(records)))  # fmt: skip
    for row, rec in zip(axes, records, strict=True):
        fields = after_push_frames(rec)
        executed = [p for p in rec["pushes"] if not p.get("stay")]
        shown = np.unique(np.linspace(0, len(fields) - 1, min(columns, len(fields)))
                          .round().astype(int))  # fmt: skip
        for ax in row[len(shown) :]:
            ax.axis("off")
        mask = obstacle_mask(rec["scene"].get("obstacles", []), grid)
        prev = 0
        for ax, k in zip(row, shown, strict=False):
            draw_scene(ax, fields[k], grid, rec["goals"], mask)
            for p in executed[prev:k]:
                w = np.asarray(p["waypoints"])
                ax.plot(w[:, 0], w[:, 1], "-", color=PUSH, lw=1.1, marker="none")
                ax.plot(w[0, 0], w[0, 1], "o", color=PUSH, ms=2)
            success = rec["initial"]["success"] if k == 0 else executed[k - 1]["success"]
            name = "start" if k == 0 else f"after push {k}"
            ax.set_title(f"{name}: success {success:.2f}", fontsize=6.5)
            prev = k
        row[0].set_ylabel(f"{rec['setting']}, {planner_label(rec['planner_name'])}", fontsize=7)
    budget = records[0]["planner"]
    fig.suptitle(f"Closed loop in pybullet, scene seed {records[0]['seed']}: the field after "
                 f"each push and the pushes since the frame before (blue); "
                 f"{budget['samples']} draws, {budget['iters']} Adam steps", fontsize=7)  # fmt: skip
    save_figure(fig, path, dpi=110)
