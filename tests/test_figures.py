"""The shared figure style and the command that redraws a results folder's figures."""

import json
import re
import shutil
from pathlib import Path

import pytest

from nfd_taichi.evaluation.figure_style import MAX_LINES, panels_of

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
HASH = re.compile(r"\[[0-9a-f]{8}\]")


def _rows(n: int) -> list[dict]:
    """``n`` rows of one (split, setting), their models in four families, tagged weights."""
    families = ["NFD 8/16", "DVF 8/256", "DPI 64x5", "OC (analytic)"]
    return [
        dict(split="test", setting="gather", scene="", planner=("opt", "rs")[k % 2],
             model=f"{families[k % 4]} v{k} [{k:08x}]", budget=f"256/256/10, 8 steps, run {k}",
             mean_success_by_push=[0.1 * k / n, 0.5], se_success_by_push=[0.01, 0.02])
        for k in range(n)
    ]  # fmt: skip


def _line_axes(fig):
    return [ax for ax in fig.axes if ax.get_visible() and ax.get_lines()]


def test_a_crowded_by_push_figure_splits_into_panels_of_distinct_lines(tmp_path, monkeypatch):
    import matplotlib.pyplot as plt

    from nfd_taichi.evaluation import by_push_figure

    kept = []  # the figure as drawn, before it is written
    monkeypatch.setattr(by_push_figure, "save_figure", lambda fig, path: kept.append(fig))
    save_by_push_figure = by_push_figure.save_by_push_figure
    save_by_push_figure(_rows(17), tmp_path / "f.png")
    (fig,) = kept
    axes = _line_axes(fig)
    assert len(axes) >= 3 and sum(len(ax.get_lines()) for ax in axes) == 17
    for ax in axes:
        lines = ax.get_lines()
        assert len(lines) <= MAX_LINES
        styles = {(line.get_color(), line.get_linestyle()) for line in lines}
        assert len(styles) == len(lines)
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert len(labels) == len(lines) and not any(HASH.search(t) for t in labels)
        assert not any("256/256/10" in t for t in labels)  # the budget is the caption's
    plt.close(fig)


def test_panels_keep_families_together_and_split_a_large_one():
    items = [("a", k) for k in range(3)] + [("b", k) for k in range(10)] + [("c", 0)]
    panels = panels_of(items, lambda it: it[0])
    assert all(len(p) <= MAX_LINES for _, p in panels)
    assert [names for names, _ in panels] == [["a", "b"], ["b", "c"]]
    assert sorted(it for _, p in panels for it in p) == sorted(items)


def test_figures_command_redraws_without_touching_the_report(tmp_path):
    from nfd_taichi.cli.evaluate import main

    for name in ("rollout_baselines.json", "rollout_baselines.md",
                 "learning_curves_policies.json", "learning_curves_policies.md"):  # fmt: skip
        shutil.copy(RESULTS / name, tmp_path / name)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert main(["figures", "--results", str(tmp_path)]) == 0
    after = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert {k: after[k] for k in before} == before
    assert sorted(set(after) - set(before)) == [
        "learning_curves_policies.png",
        "rollout_baselines_by_push.png",
    ]
    assert all(after[k][:4] == b"\x89PNG" for k in set(after) - set(before))
    json.loads(after["rollout_baselines.json"])


def test_figures_command_refuses_a_missing_folder(tmp_path, capsys):
    from nfd_taichi.cli.evaluate import main

    assert main(["figures", "--results", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err.strip()
    assert "nowhere: no such results folder" in err and "\n" not in err


def test_correlation_curves_read_back_from_their_records():
    from nfd_taichi.analysis.report import curve_records, curves_from_records

    doc = json.loads((RESULTS / "correlation.json").read_text())
    curves, fits = curves_from_records(doc["curves"])
    again = json.loads(json.dumps(curve_records(curves, fits)))
    for a, b in zip(again, doc["curves"], strict=True):  # the workspace side is re-derived
        assert a.pop("distance_fraction") == pytest.approx(b.pop("distance_fraction"))
        assert a == b
