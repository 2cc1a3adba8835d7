"""The rollout report: the summary of trial records rendered into a generated report."""

from __future__ import annotations

from pathlib import Path

from ..reports import provenance, write_report
from . import seeds
from .render import rollout_table
from .summary import summarize


def seeds_of(records: list[dict]) -> dict:
    """The seed record of a report over ``records`` (every split and trial range in them)."""
    parts = []
    for split in sorted({r.get("split", "dev") for r in records}):
        trials = sorted({r["trial"] for r in records if r.get("split", "dev") == split})
        parts.append(seeds.describe(split, trials[0], trials[-1] + 1))
    return {"splits": parts, "description": "; ".join(p["description"] for p in parts)}


def write_rollout_report(stem: str | Path, records: list[dict], command: str) -> list[dict]:
    """Summarize ``records`` into the report ``STEM.{md,json}``; returns the summary rows."""
    rows = summarize(records)
    commits = sorted({r.get("commit", "unknown") for r in records})
    body = rollout_table(rows) + (
        "\nMeans over trials of the last push; ± is the standard error of the mean. Trials "
        f"from commit(s) {', '.join(commits)}.\n"
    )
    prov = provenance(command, seeds_of(records))
    write_report(stem, "Closed-loop rollout evaluation", body, {"rows": rows}, prov)
    return rows
