"""The paper's appendix figure of trajectory optimisation as a generated figure: on the first
observed field of a few test-split scenes, the draws the planner refines and their paths after
each Adam step, light (the draw) to dark (the last step), with the push it chose."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import seeds
from .figure_style import planner_label
from .rollout_config import setting_task

# (setting, planner) of each panel: straight pushes (NFD-Opt) and Bezier curves (NFD-Curve)
CASES = (("gather", "opt"), ("gather+obstacle", "curve"), ("split", "opt"), ("gather", "curve"))


def optimisation_traces(model, cases=CASES, trial: int = 0, split: str = "test", **config
                        ) -> list[dict]:  # fmt: skip
    """For each ``(setting, planner)`` of ``cases``: the first field of trial ``trial`` of
    ``split`` (as ``evaluate.py rollout`` poses it), the planner's trace (``plan_push``'s
    ``trace``: the refined draws' control points and predicted costs at every Adam step) and
    its plan. ``config`` overrides ``PlannerConfig`` fields (a smaller budget for tests)."""
    from ..planning import Task, config_for_model, plan_push
    from ..scene import far_distance, sample_scene
    from .episode import env_for_model

    env = env_for_model(model)
    out = []
    for setting, planner in cases:
        kind, obstacle, far = setting_task(setting)
        planner_label(planner)  # a search planner
        seed = seeds.scene_seed(split, trial)
        scene = sample_scene(kind, np.random.default_rng(seed), env.grid, obstacle, None,
                             far_distance(env.grid, far))  # fmt: skip
        obs, info = env.reset(seed=seed, options=scene)
        task = Task.from_info(kind, info, env.grid)
        cfg = config_for_model(model, planner=planner, seed=trial, **config)
        trace: list[dict] = []
        plan = plan_push(model, obs, task, cfg, seed=seed * 1000, trace=trace)
        out.append({"setting": setting, "planner": planner, "seed": seed, "field": obs,
                    "goals": task.goals, "obstacle": info.get("obstacle_mask"), "cfg": cfg,
                    "trace": trace, "plan": plan})  # fmt: skip
    env.close()
    return out


def save_optimisation_figure(traces: list[dict], grid, path: str | Path, show: int = 8) -> None:
    """Draw ``traces`` (``optimisation_traces``) into ``path``: a panel a case, the ``show``
    refined draws the search ranks best after its last step, each path coloured by Adam step
    from light to dark, and the chosen push in black."""
    from ..planning.config import curve_basis
    from .figure_style import draw_scene, pyplot, save_figure

    plt = pyplot()
    cmap = plt.get_cmap("Blues")
    cols = min(len(traces), 2)
    rows = -(-len(traces) // cols)
    fig, axes = plt.subplots(rows, cols, squeeze=False, layout="constrained",
                             figsize=(3.3 * cols, 3.3 * rows))  # fmt: skip
    for ax in axes.flat[len(traces) :]:
        ax.axis("off")
    for ax, t in zip(axes.flat, traces, strict=False):
        draw_scene(ax, t["field"], grid, t["goals"], t["obstacle"], goal_width=1.5)
        trace, basis = t["trace"], curve_basis(t["cfg"])
        if trace:
            # the draws the search ranks best at the last step (feasible before infeasible)
            chosen = np.argsort(trace[-1]["keys"].numpy(), kind="stable")[:show]
            steps = len(trace)
            for s, entry in enumerate(trace):
                shade = cmap(0.2 + 0.8 * s / max(steps - 1, 1))
                pts = basis.points(entry["controls"][chosen, 0]).numpy()  # [show, T+1, 2]
                for p in pts:
                    ax.plot(p[:, 0], p[:, 1], "-", color=shade, lw=0.9, marker="none")
        w = t["plan"].waypoints.numpy()
        ax.plot(w[:, 0], w[:, 1], "-", color="black", lw=1.6, marker="none")
        ax.plot(w[0, 0], w[0, 1], "o", color="black", ms=3)
        plan = t["plan"]
        ax.set_title(f"{t['setting']}, {planner_label(t['planner'])}: best draw "
                     f"{plan.initial_cost:.0f} → {plan.predicted_cost:.0f}", fontsize=7.5)  # fmt: skip
    cfg = traces[0]["cfg"]
    fig.suptitle(f"Refinement of the {show} best draws of {cfg.samples} over {cfg.iters} Adam "
                 "steps (light: the draw, dark: the last step; black: the chosen push); "
                 "predicted plan cost in the title", fontsize=7.5)  # fmt: skip
    save_figure(fig, path, dpi=110)
