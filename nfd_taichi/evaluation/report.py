"""The rollout report: the summary of trial records rendered into a generated report."""

from __future__ import annotations

from pathlib import Path

from ..reports import provenance, write_report
from . import seeds
from .by_push_figure import save_by_push_figure
from .render import (
    by_push_table,
    distance_table,
    optimism_table,
    rollout_table,
    split_gap_table,
    worst_trial_table,
)
from .summary import by_distance, split_gaps, summarize, worst_trials


def seeds_of(records: list[dict]) -> dict:
    """The seed record of a report over ``records`` (every split and trial range in them)."""
    parts = []
    for split in sorted({r.get("split", "dev") for r in records}):
        trials = sorted({r["trial"] for r in records if r.get("split", "dev") == split})
        parts.append(seeds.describe(split, trials[0], trials[-1] + 1))
    return {"splits": parts, "description": "; ".join(p["description"] for p in parts)}


def write_rollout_report(
    stem: str | Path,
    records: list[dict],
    command: str,
    worst_figures: bool = False,
    policies: list[dict] | None = None,
) -> list[dict]:
    """Summarize ``records`` into the report ``STEM.{md,json}`` and the figure
    ``STEM_by_push.png`` (success after each push); ``worst_figures`` adds each row's worst
    trial with its episode figure (``STEM_worst/ROW.png``); ``policies`` (rows of
    ``policies.transporter.policy_costs``) what the learned policies cost. Returns the
    summary rows."""
    rows = summarize(records)
    commits = sorted({r.get("commit", "unknown") for r in records})
    figure = Path(f"{stem}_by_push.png")
    save_by_push_figure(rows, figure, policies)
    body = rollout_table(rows) + (
        "\nMeans over trials of the last push; ± is the standard error of the mean. Trials "
        f"from commit(s) {', '.join(commits)}.\n\n## Success after each push\n\n"
        + by_push_table(rows)
        + f"\n![success after each push]({figure.name})\n"
    )
    optimism = optimism_table(rows)
    if optimism:
        body += (
            "\n## Predicted against realised gain\n\nPer push, the decrease of the planner's "
            "own plan cost it predicted and the one the observed field after the push shows "
            "(plan-cost units, ± standard error over pushes); a trust check of the model where "
            "the optimiser looks.\n\n" + optimism
        )
    gaps = split_gaps(rows)
    if gaps:
        body += (
            "\n## Dev against test\n\nThe same rows on the dev split (where defaults were "
            "chosen) and the test split; the gap is how much the choices fit their trials "
            "(± is the standard error of the difference of two independent means).\n\n"
            + split_gap_table(gaps)
        )
    distances = by_distance(records)
    if distances:
        body += (
            "\n## Success by the pile's distance from the goal\n\nEach row's trials halved "
            "at the median distance from the pile's centre to the goal's: the final success "
            "of the nearer and of the farther half (± standard error).\n\n"
            + distance_table(distances)
        )
    data = {"rows": rows, **({"dev_against_test": gaps} if gaps else {})}
    if distances:
        data["by_distance"] = distances
    if worst_figures:
        worst = worst_trials(records)
        figures = save_worst_figures(worst, Path(f"{stem}_worst"))
        body += (
            "\n## Worst trial of each row\n\nThe trial with the lowest final success: the "
            "start and the end of its episode, with every push.\n\n"
            + worst_trial_table(rows, worst, [f"{Path(stem).name}_worst/{f}" for f in figures])
        )
        data["worst_trials"] = [
            {"trial": rec["trial"], "seed": rec["seed"], "key": rec["key"], "figure": f,
             "success": rec["pushes"][-1]["success"], "leftover_objects": left}
            for (rec, left), f in zip(worst, figures, strict=True)
        ]  # fmt: skip
    if policies:
        from ..reports import markdown_table

        headers = ["policy", "expert pushes (train / validation)", "parameters", "epochs run",
                   "best epoch", "best validation loss", "training time (s)"]  # fmt: skip
        body += "\n## Learned policies: what they cost\n\n" + markdown_table(headers, [
            [p["tag"], f"{p['train_pushes']} / {p['val_pushes']}", f"{p['parameters']:,}",
             p["epochs"], p["best_epoch"], f"{p['best_val_loss']:.3f}", f"{p['seconds']:.0f}"]
            for p in policies])  # fmt: skip
        data["policies"] = policies
    prov = provenance(command, seeds_of(records))
    write_report(stem, "Closed-loop rollout evaluation", body, data, prov)
    return rows


def save_worst_figures(worst: list[tuple[dict, dict]], folder: Path) -> list[str]:
    """The episode figure of each worst trial in ``folder``; returns their file names."""
    import re

    from ..grid import Grid
    from .media import save_episode_figure

    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.glob("*.png"):  # the figures of an earlier summary of other rows
        old.unlink()
    names = []
    for i, (rec, _) in enumerate(worst):
        label = "_".join([rec.get("split", "dev"), rec["setting"], rec["planner_name"],
                          rec.get("scene_label") or "training"])  # fmt: skip
        name = f"{i:02d}_{re.sub(r'[^A-Za-z0-9.=-]+', '_', label)}.png"
        grid = Grid.from_dict(rec["grid"]) if "grid" in rec else Grid()
        save_episode_figure(rec, grid, folder / name)
        names.append(name)
    return names
