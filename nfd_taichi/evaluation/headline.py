"""The README's results: tables whose every number is read from a report's JSON.

``headline_tables.TABLES`` declares them. A row names its report (``docs/results/NAME.json``) and the field
values that pick its record (``*`` in a value matches any text); a tuple of values picks one
record each, shown side by side as "a / b" (a text they share is written once). ``build``
renders the tables as markdown, each under a one-line caption, each row ending in a link to
its report. A selector that matches no record or several raises a ``ValueError`` naming the
report and the selector, so a renamed row or a rerun report never leaves a silent blank.
Adding a row is one line in one of its ``*_ROWS`` tuples.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parents[2] / "docs" / "results"
LINK = "docs/results"  # the reports' folder as the README links it
MAX_LINE = 200  # characters: a longer line is unreadable in a diff
DASH = "–"

Record = Mapping[str, Any]
Cell = Callable[[Record], str] | str  # a record's text, or a constant
Reports = Mapping[str, Mapping]  # report name -> its JSON

# Where a report keeps its records when not in "rows" (a dotted path, "" its top level); a
# mapping's entries become records that carry their key as the field "key".
RECORDS = {
    "prediction_test": "",
    "prediction_sizes": "results",
    "compute": "results.models.rows",
    "planner_speed": "results.planner.rows",
    "benchmark_kernels": "results.kernels",
    "correlation": "curves",
}


@dataclass(frozen=True)
class FromRow:
    """A column the row fills: with its label (``index`` None) or its own cell ``index``."""

    index: int | None = None


LABEL = FromRow()


@dataclass(frozen=True)
class Beside:
    """A column read from another record of the row's report: the one with the row's own
    values of ``same`` and ``where``'s values besides (the expert's trials beside a planner's)."""

    cell: Cell
    where: Mapping[str, Any]
    same: tuple[str, ...] = ("split", "setting", "scene")


@dataclass(frozen=True)
class Ratio:
    """The row's value at ``path`` over the same field of another record of its report (picked
    as ``Beside`` picks one), written with ``fmt``: the default model's time over the U-Net's."""

    path: str
    where: Mapping[str, Any]
    same: tuple[str, ...] = ()
    fmt: str = "{:.2f}×"


@dataclass(frozen=True)
class Row:
    label: str  # in words: what the README tells a reader the row is
    report: str  # the report's name in docs/results
    where: Mapping[str, Any]  # field -> value, or a tuple of values: one record each
    cells: tuple[Cell | Beside | Ratio, ...] = ()  # for the table's FromRow(i) columns


def row(label: str, report: str, /, *cells: Cell | Beside | Ratio, **where: Any) -> Row:
    """The row of ``report`` that ``where`` picks; ``cells`` fill the ``FromRow`` columns."""
    return Row(label, report, where, cells)


@dataclass(frozen=True)
class Table:
    title: str  # the caption's head
    caption: Callable[[Reports, Sequence[Record]], str]  # the rest, from the selected records
    columns: tuple[tuple[str, Cell | FromRow | Beside | Ratio], ...]  # header, cell; a link follows
    rows: tuple[Row, ...]


# --- records -----------------------------------------------------------------------------


def field(record: Record, path: str) -> Any:
    """The value at a dotted ``path`` (``fit.xi_m``); ``KeyError`` where it is absent."""
    value: Any = record
    for part in path.split("."):
        if not isinstance(value, Mapping) or part not in value:
            raise KeyError(path)
        value = value[part]
    return value


def _has(record: Record, path: str) -> bool:
    try:
        field(record, path)
    except KeyError:
        return False
    return True


def records_of(name: str, report: Mapping) -> list[Record]:
    """The records of report ``name`` (see ``RECORDS``); ``KeyError`` where it lacks the path."""
    path = RECORDS.get(name, "rows")
    node: Any = report
    for part in filter(None, path.split(".")):
        if not isinstance(node, Mapping) or part not in node:
            raise KeyError(path)
        node = node[part]
    if isinstance(node, Mapping):
        return [{"key": k, **v} for k, v in node.items() if isinstance(v, Mapping)]
    return list(node)


def _matches(value: Any, wanted: Any) -> bool:
    if isinstance(wanted, str):  # "*" matches any text; nothing else is special
        pattern = ".*".join(re.escape(part) for part in wanted.split("*"))
        return isinstance(value, str) and re.fullmatch(pattern, value, re.S) is not None
    return value == wanted


def _selectors(where: Mapping[str, Any]) -> list[dict[str, Any]]:
    """``where`` with its tuple values spread into one selector each."""
    lengths = {len(v) for v in where.values() if isinstance(v, tuple)}
    if len(lengths) > 1:
        raise ValueError(f"selector {describe(where)} has tuples of different lengths")
    n = lengths.pop() if lengths else 1
    return [{k: v[i] if isinstance(v, tuple) else v for k, v in where.items()} for i in range(n)]


def describe(selector: Mapping[str, Any]) -> str:
    return ", ".join(f"{k}={v!r}" for k, v in selector.items())


def select(name: str, report: Mapping, where: Mapping[str, Any]) -> list[Record]:
    """One record of report ``name`` for each selector of ``where``; ``ValueError`` naming the
    report and the selector where one matches no record or several."""
    try:
        candidates = records_of(name, report)
    except (KeyError, TypeError) as e:
        raise ValueError(f"report {name} has no records at {RECORDS.get(name, 'rows')!r}") from e
    chosen = []
    for selector in _selectors(where):
        found = [
            r for r in candidates if all(k in r and _matches(r[k], v) for k, v in selector.items())
        ]
        if not found:
            raise ValueError(f"report {name}: no record with {describe(selector)}")
        if len(found) > 1:
            raise ValueError(
                f"report {name}: {len(found)} records with {describe(selector)} "
                "(a further field must tell them apart)"
            )
        chosen.append(found[0])
    return chosen


# --- cells -------------------------------------------------------------------------------


def value_of(
    path: str, fmt: str = "{}", scale: float | None = None, optional: bool = False
) -> Cell:
    """The field at ``path`` (times ``scale``) written with ``fmt``; None is a dash, and so is
    an absent field where ``optional`` (a single-prediction model has no sequential MSE)."""

    def cell(r: Record) -> str:
        if optional and not _has(r, path):
            return DASH
        value = field(r, path)
        if value is None:
            return DASH
        return fmt.format(value if scale is None else value * scale)

    return cell


def plus_minus(path: str, se: str, digits: int, scale: float = 1.0, optional: bool = False) -> Cell:
    """``mean ± s.e.`` with ``digits`` decimals, both times ``scale``."""

    def cell(r: Record) -> str:
        if optional and not _has(r, path):
            return DASH
        mean, err = field(r, path), field(r, se)
        if mean is None or err is None:
            return DASH
        return f"{mean * scale:.{digits}f} ± {err * scale:.{digits}f}"

    return cell


def success_after(pushes: int) -> Cell:
    """The success ± s.e. after the first ``pushes`` pushes of a longer trial (a trial stopped
    at success keeps its last value), or a dash where the trial had no more pushes."""

    def cell(r: Record) -> str:
        means, errs = r["mean_success_by_push"], r["se_success_by_push"]
        if len(means) <= pushes:
            return DASH
        return f"{means[pushes - 1]:.3f} ± {errs[pushes - 1]:.3f}"

    return cell


def pushes(r: Record) -> str:
    """A trial's push budget."""
    return str(len(r["mean_success_by_push"]))


def realised_share(r: Record) -> str:
    """The realised over the predicted gain, summed over a row's pushes (a dash for a planner
    that predicts none)."""
    return DASH if r.get("gain") is None else f"{r['gain']['realised_share']:.2f}"


def under_half(r: Record) -> str:
    """The pushes that realised under half of their predicted gain, of all pushes."""
    g = r.get("gain")
    if g is None:
        return DASH
    return f"{g['share_under_half'] * 100:.1f} % of {g['pushes']}"


def seconds(path: str) -> Cell:
    """A duration to the digits a reader compares: ``1 ms``, ``0.6 s``, ``7.0 s``, ``172 s``."""

    def cell(r: Record) -> str:
        t = field(r, path)
        if t < 0.1:
            return f"{t * 1e3:.0f} ms"
        return f"{t:.1f} s" if t < 10 else f"{t:.0f} s"

    return cell


def paper(r: Record) -> str:
    """The paper's cost / success for the row, where it gives them."""
    cost, success = r["paper_cost"], r["paper_success"]
    if cost is None and success is None:
        return DASH
    return " / ".join(
        DASH if v is None else f"{v:{f}}" for v, f in ((cost, ".4g"), (success, ".3f"))
    )


def mass_range(r: Record) -> str:
    """The predicted push-end mass over the start's: mean (min–max); a dash where the model
    predicts no field sequence to weigh."""
    m = r.get("mass_ratio")
    if not m:
        return DASH
    return f"{m['mean']:.3f} ({m['min']:.2f}–{m['max']:.2f})"


def xi(r: Record) -> str:
    """A correlation length, or "unbounded" where the correlation does not decay."""
    fit = r["fit"]
    return "unbounded" if fit["unbounded"] else f"{fit['xi_m']:.3f} m"


# --- rendering ---------------------------------------------------------------------------


def load_reports(folder: str | Path, names: Sequence[str]) -> dict[str, Mapping]:
    """The JSON of each named report in ``folder``; ``ValueError`` where one is missing, has
    no markdown beside it (its link would be dead) or is not JSON."""
    folder = Path(folder)
    reports = {}
    for name in names:
        path = folder / f"{name}.json"
        for needed in (path, path.with_suffix(".md")):
            if not needed.is_file():
                raise ValueError(f"report {needed} does not exist")
        try:
            reports[name] = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"report {path} is not JSON: {e}") from e
    return reports


def _text(cell: Cell | FromRow | Beside | Ratio, r: Row, record: Record, reports: Reports) -> str:
    if isinstance(cell, FromRow):
        if cell.index is None:
            return r.label
        cell = r.cells[cell.index]
    if isinstance(cell, (Beside, Ratio)):
        where = {**{k: record[k] for k in cell.same}, **cell.where}
        (other,) = select(r.report, reports[r.report], where)
        if isinstance(cell, Ratio):
            return cell.fmt.format(field(record, cell.path) / field(other, cell.path))
        record, cell = other, cell.cell
    return cell if isinstance(cell, str) else cell(record)


def render(table: Table, reports: Reports) -> list[str]:
    """The caption line and the markdown lines of ``table``."""
    headers = [header for header, _ in table.columns] + ["report"]
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    selected: list[Record] = []
    for r in table.rows:
        records = select(r.report, reports[r.report], r.where)
        selected += records
        cells = []
        for header, cell in table.columns:
            try:
                texts = [_text(cell, r, record, reports) for record in records]
            except KeyError as e:
                raise ValueError(
                    f"report {r.report}: the record with {describe(r.where)} has no field {e}"
                    f" (column {header!r})"
                ) from e
            cells.append(texts[0] if len(set(texts)) == 1 else " / ".join(texts))
        cells.append(f"[report]({LINK}/{r.report}.md)")
        lines.append("| " + " | ".join(cells) + " |")
    try:
        caption = table.caption(reports, selected)
    except KeyError as e:
        raise ValueError(f"{table.title}: the caption's report has no field {e}") from e
    # a heading ends the table above it and needs no blank line: the block stays short
    return [f"#### {table.title}: {caption}", *lines]


def build(folder: str | Path = RESULTS, tables: Sequence[Table] | None = None) -> str:
    """The README's results block (the text between its markers) from the reports in
    ``folder`` rendered as ``tables`` (None: ``headline_tables.TABLES``); ``ValueError`` for
    a missing report or record, or a line over ``MAX_LINE``."""
    if tables is None:
        from .headline_tables import TABLES as tables  # the spec imports this module's cells
    reports = load_reports(folder, sorted({r.report for t in tables for r in t.rows}))
    lines = [line for table in tables for line in render(table, reports)]
    for line in lines:
        if len(line) > MAX_LINE:
            raise ValueError(f"a results line has {len(line)} characters, over {MAX_LINE}: {line}")
    return "\n".join(lines) + "\n"
