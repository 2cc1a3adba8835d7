"""Redraw the figures of a results folder from their reports' JSON, leaving each report's
``.md`` and ``.json`` as they are (their provenance names the run that made the numbers).

A report ``STEM.json`` has its figures redrawn where ``STEM.md`` links them:
``STEM_by_push.png`` from its summary rows, ``STEM.png`` from its learning curves and
``correlation.png`` from its correlation curves. The episode pictures of the worst trials and
``docs/figures/plan_episode.png`` need the trial records, not the report, and are not redrawn.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path


def _by_push(doc: dict, path: Path) -> None:
    from .by_push_figure import save_by_push_figure

    save_by_push_figure(doc["rows"], path, doc.get("policies"))


def _curves(doc: dict, path: Path) -> None:
    from ..training.curves import curve_from_dict, save_curves_figure

    save_curves_figure([curve_from_dict(r) for r in doc["runs"]], path)


def _correlation(doc: dict, path: Path) -> None:
    from ..analysis.report import curves_from_records, plot_curves

    plot_curves(path, *curves_from_records(doc["curves"]))


def figures_of(stem: Path, doc: dict) -> list[tuple[Path, Callable[[dict, Path], None]]]:
    """The figures ``STEM.md`` links that ``doc`` (its JSON) can redraw, with their writers."""
    md = stem.with_suffix(".md")
    links = md.read_text() if md.is_file() else ""
    rows = doc.get("rows")
    candidates = []
    if (
        isinstance(rows, list)
        and rows
        and isinstance(rows[0], dict)
        and ("mean_success_by_push" in rows[0])
    ):
        candidates.append((f"{stem.name}_by_push.png", _by_push))
    if isinstance(doc.get("runs"), list) and doc["runs"] and "val" in doc["runs"][0]:
        candidates.append((f"{stem.name}.png", _curves))
    if isinstance(doc.get("curves"), list) and doc["curves"] and "fit" in doc["curves"][0]:
        candidates.append(("correlation.png", _correlation))
    return [(stem.parent / name, draw) for name, draw in candidates if f"({name})" in links]


def redraw_figures(results: str | Path, on_figure: Callable[[Path], None] | None = None
                   ) -> list[Path]:  # fmt: skip
    """Redraw every figure the reports in ``results`` link (see the module's docstring);
    returns the paths written. ``ValueError`` for a missing folder or one without reports."""
    folder = Path(results)
    if not folder.is_dir():
        raise ValueError(f"{folder}: no such results folder")
    reports = sorted(folder.glob("*.json"))
    if not reports:
        raise ValueError(f"{folder}: no report JSON in it")
    written = []
    for js in reports:
        try:
            doc = json.loads(js.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{js}: not JSON ({e})") from e
        if not isinstance(doc, dict):
            continue
        for path, draw in figures_of(js.with_suffix(""), doc):
            draw(doc, path)
            written.append(path)
            if on_figure is not None:
                on_figure(path)
    return written
