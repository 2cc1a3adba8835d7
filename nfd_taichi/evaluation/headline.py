"""The README's results: a few compact tables whose every number is read from a report's JSON.

``TABLES`` declares them. A row names its report (``docs/results/NAME.json``) and the field
values that pick its record (``*`` in a value matches any text); a tuple of values picks one
record each, shown side by side as "a / b" (a text they share is written once). ``build``
renders the tables as markdown, each under a one-line caption, each row ending in a link to
its report. A selector that matches no record or several raises a ``ValueError`` naming the
report and the selector, so a renamed row or a rerun report never leaves a silent blank.
Adding a row is one line in a ``*_ROWS`` tuple.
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
class Row:
    label: str  # in words: what the README tells a reader the row is
    report: str  # the report's name in docs/results
    where: Mapping[str, Any]  # field -> value, or a tuple of values: one record each
    cells: tuple[Cell, ...] = ()  # for the table's FromRow(i) columns


def row(label: str, report: str, /, *cells: Cell, **where: Any) -> Row:
    """The row of ``report`` that ``where`` picks; ``cells`` fill the ``FromRow`` columns."""
    return Row(label, report, where, cells)


@dataclass(frozen=True)
class Table:
    title: str  # the caption's head
    caption: Callable[[Reports, Sequence[Record]], str]  # the rest, from the selected records
    columns: tuple[tuple[str, Cell | FromRow], ...]  # header and cell; a link column follows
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
    """The records of report ``name`` (see ``RECORDS``)."""
    node: Any = report
    for part in filter(None, RECORDS.get(name, "rows").split(".")):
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
        raise ValueError(f"selector {_describe(where)} has tuples of different lengths")
    n = lengths.pop() if lengths else 1
    return [{k: v[i] if isinstance(v, tuple) else v for k, v in where.items()} for i in range(n)]


def _describe(selector: Mapping[str, Any]) -> str:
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
            raise ValueError(f"report {name}: no record with {_describe(selector)}")
        if len(found) > 1:
            raise ValueError(
                f"report {name}: {len(found)} records with {_describe(selector)} "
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


# --- captions: the split, trials and budget in words, from the selected records ----------


def _only(values: set, what: str) -> Any:
    if len(values) != 1:
        raise ValueError(f"the rows of one table differ in {what}: {sorted(values)}")
    return values.pop()


def _first(records: Sequence[Record], what: str, **where: Any) -> Record:
    for r in records:
        if all(r.get(k) == v for k, v in where.items()):
            return r
    raise ValueError(f"the caption needs a row with {what} ({_describe(where)})")


def _split_and_trials(records: Sequence[Record]) -> str:
    split = " and ".join(sorted({r["split"] for r in records}))
    trials = sorted({r["trials"] for r in records})
    n = f"{trials[0]}" if len(trials) == 1 else f"{trials[0]}–{trials[-1]}"
    return f"{split} split, {n} trials a row"


def budget_in_words(budget: str) -> str:
    """A search budget ``draws/refined/steps ...`` in words."""
    m = re.match(r"(\d+)/(\d+)/(\d+)", budget)
    if m is None:
        raise ValueError(f"budget {budget!r} does not start with draws/refined/steps")
    draws, refined, steps = m.groups()
    if refined == draws:
        return f"{draws} draws, {steps} Adam steps each"
    return f"{draws} draws, the best {refined} refined by {steps} Adam steps"


def _link(name: str) -> str:
    return f"[{name}]({LINK}/{name}.md)"


def closed_loop_caption(reports: Reports, records: Sequence[Record]) -> str:
    pushes = _only({len(r["mean_success_by_push"]) for r in records}, "pushes")
    budget = budget_in_words(_first(records, "a gradient search", planner="opt")["budget"])
    return (
        f"the U-Net `nfd_8_16_gated.pt`, {_split_and_trials(records)}, {pushes} pushes,"
        f" {budget}; {_link('lookahead')}"
    )


def zero_shot_caption(reports: Reports, records: Sequence[Record]) -> str:
    planner = _only({r["planner"] for r in records}, "planner")
    return (
        f"NFD-{planner.capitalize()}, the U-Net, {_split_and_trials(records)}, one"
        f" training-scene property changed; camera: {_link('rollout_camera')}"
    )


def prediction_caption(reports: Reports, records: Sequence[Record]) -> str:
    shipped = _first(records, "the shipped model", label=NFD)
    held, nothing = shipped["held_out"], shipped["identity"]
    data = reports["prediction_test"]["provenance"]["seeds"]["description"]
    return (
        f"{data} ({held['transitions']:,} transitions, {held['pushes']} pushes), MSE a pixel"
        f" ×10⁻³ at 1 in {shipped['every']} recorded steps and at a push's end; nothing moves:"
        f" {nothing['seq_mse'] * 1e3:.2f} / {nothing['end_mse'] * 1e3:.2f}"
    )


def default_caption(reports: Reports, records: Sequence[Record]) -> str:
    budget = budget_in_words(_first(records, "a gradient search", planner="opt")["budget"])
    return (
        f"NFD-Opt, {_split_and_trials(records)}, {budget}, stop at success"
        f"; [paired]({LINK}/rollout_transport_paired.md)"
    )


def compute_caption(reports: Reports, records: Sequence[Record]) -> str:
    models = reports["compute"]["results"]["models"]
    b = models["budget"]
    budget = budget_in_words(f"{b['samples']}/{b['refine']}/{b['iters']}")
    return (
        f"a push at {budget}, {models['threads']} threads, median of {models['scenes']} scenes;"
        f" ξ over {reports['correlation']['transitions']:,} training transitions"
    )


# --- the tables: one line a row ----------------------------------------------------------

NFD = "NFD 8/16 stem2 add stride2"  # the U-Net's label in the reports (`nfd_8_16_gated.pt`)
TRANSPORT = "NFD 8/16 stem2 add transport stay-gate stride2"  # the default model's label
# the shipped policies' tags, as transporter.json's "policies" names them
POLICY_TAGS = {"transporter_1k.pt": "c04b8139", "transporter_10k.pt": "28191f01"}
POLICY_1K, POLICY_10K = POLICY_TAGS["transporter_1k.pt"], POLICY_TAGS["transporter_10k.pt"]
SUCCESS = plus_minus("mean_success", "se_success", 3)
COST = plus_minus("mean_normalized_cost", "se_normalized_cost", 4)
PUSH_TIME = seconds("median_s")
FASTER = value_of("speedup", "{:.1f}× faster")
FASTER_THAN_REFERENCE = value_of("speedup_vs_reference", "{:.1f}× faster")
TIME_OF_NFD = value_of("time_vs_shipped_nfd", "{:.1f}× the time")

CLOSED_LOOP_ROWS = (
    row("NFD-RS", "rollout_baselines", setting="gather", model=NFD, planner="rs"),
    row("NFD-Opt", "rollout_baselines", setting="gather", model=NFD, planner="opt"),
    row("NFD-Curve", "rollout_baselines", setting="gather", model=NFD, planner="curve"),
    row("DVF, step by step, Opt", "rollout_baselines", setting="gather", model="DVF 8/256 stride2 *", planner="opt"),
    row("DPI-Opt, true positions", "rollout_baselines", setting="gather", model="DPI *", planner="opt"),
    row("OC-RS, true positions", "rollout_baselines", setting="gather", planner="oc-rs"),
    row("scripted expert, true positions", "rollout_baselines", setting="gather", planner="expert"),
    row("Transporter, 10k expert pushes", "transporter", setting="gather", budget=f"*policy {POLICY_10K}*"),
    row("NFD-Curve, seeded by the 1k policy", "transporter", setting="gather", planner="curve", budget=f"*transporter {POLICY_1K}*"),
    row("NFD-Curve", "rollout_baselines", setting="gather+obstacle", model=NFD, planner="curve"),
    row("NFD-Opt", "rollout_table", split="test", setting="split", planner="opt"),
    row("NFD-Opt", "rollout_table", split="test", setting="spread", planner="opt"),
)  # fmt: skip

ZERO_SHOT_ROWS = (
    row("200 small octahedra", "generalization", scene="num_objects=200,objects=octahedra", planner="curve"),
    row("pusher 7.5 / 4 cm", "generalization", scene=("pusher_length=0.075", "pusher_length=0.04"), planner="curve"),
    row("friction 0.2 / 1", "generalization", scene=("friction=0.2", "friction=1"), planner="curve"),
    row("table 0.6 × 0.6 / 0.5 × 1 m", "generalization", scene=("workspace=0.6x0.6", "workspace=0.5x1"), planner="curve"),
)  # fmt: skip

PREDICTION_ROWS = (
    row("NFD, mass-conserving (default), 2 steps a prediction", "prediction_test", label=TRANSPORT),
    row("NFD U-Net (`nfd_8_16_gated.pt`), 2 steps a prediction", "prediction_test", label=NFD, stride=2),
    row("DVF, step by step", "prediction_test", label="DVF 8/256 stride2"),
    row("DVF-improved, step by step", "prediction_test", label="DVF-improved 8/256 stride2"),
    row("DPI (particle GNN), true positions", "prediction_test", label="DPI 64x5 r3cm stride2"),
    row("NFD on 2k / 6k / 20k transitions", "prediction_sizes", key=("nfd@2000", "nfd@6000", "nfd@20000")),
)  # fmt: skip

DEFAULT_ROWS = (
    row("gather", "rollout_transport", setting="gather", scene="", planner="opt"),
    row("gather+obstacle", "rollout_transport", setting="gather+obstacle", scene="", planner="opt"),
    row("far (≥ 0.3 m)", "rollout_transport", setting="far", scene="", planner="opt"),
    row("0.6 × 0.6 m table", "rollout_transport", setting="gather", scene="workspace=0.6x0.6", planner="opt"),
    row("0.5 × 1 m table", "rollout_transport", setting="gather", scene="workspace=0.5x1", planner="opt"),
    row("0.5 × 1 m, expert", "rollout_transport", setting="gather", scene="workspace=0.5x1", planner="expert"),
)  # fmt: skip

COMPUTE_ROWS = (
    row("NFD-Opt, a push", "planner_speed", PUSH_TIME, "the classic U-Net, whole field", FASTER_THAN_REFERENCE, implementation="default", budget="paper", planner="opt"),
    row("DPI-Opt, a push", "compute", PUSH_TIME, "the shipped NFD-Opt, same run", TIME_OF_NFD, model="DPI", planner="opt"),
    row("render_pusher fwd + bwd, 2,560 poses", "benchmark_kernels", seconds("taichi_s"), "dense torch", FASTER, key="rasterizer", poses=2560),
    row("ξ: pybullet data / trained NFD / untrained MLP", "correlation", xi, DASH, DASH, name=("dataset", "NFD (trained)", "MLP (untrained)")),
)  # fmt: skip

TABLES = (
    Table(
        "Closed loop (paper Tables 1, 2, 4)",
        closed_loop_caption,
        (
            ("setting", value_of("setting")),
            ("method", LABEL),
            ("success ± s.e.", SUCCESS),
            ("norm. cost ± s.e.", COST),
            ("paper: cost / success", paper),
            ("median plan time", seconds("median_planning_time")),
        ),
        CLOSED_LOOP_ROWS,
    ),
    Table(
        "Zero-shot scenes (paper Table 5)",
        zero_shot_caption,
        (
            ("scene", LABEL),
            ("success ± s.e.", SUCCESS),
            ("norm. cost ± s.e.", COST),
            ("paper cost", value_of("paper_cost", "{:.4g}")),
        ),
        ZERO_SHOT_ROWS,
    ),
    Table(
        "Prediction (paper Fig. 4a and appendix)",
        prediction_caption,
        (
            ("model", LABEL),
            ("params", value_of("params", "{:,}")),
            ("MFLOP a prediction", value_of("flops_per_prediction", "{:.1f}", 1e-6, optional=True)),
            ("seq. MSE ± s.e.", plus_minus("seq_mse", "seq_mse_se", 2, 1e3, optional=True)),
            ("push-end MSE ± s.e.", plus_minus("end_mse", "end_mse_se", 2, 1e3)),
            ("push-end mass / start", mass_range),
        ),
        PREDICTION_ROWS,
    ),
    Table(
        "Default model (mass-conserving; beyond the paper)",
        default_caption,
        (
            ("setting", LABEL),
            ("pushes", pushes),
            ("success ± s.e.", SUCCESS),
            ("after 10 pushes", success_after(10)),
            ("realised / predicted gain", realised_share),
            ("pushes realising < ½", under_half),
            ("median plan time", seconds("median_planning_time")),
        ),
        DEFAULT_ROWS,
    ),
    Table(
        "Compute and locality (paper Table 3, Fig. 3)",
        compute_caption,
        (("measure", LABEL), ("value", FromRow(0)), ("against", FromRow(1)), ("ratio", FromRow(2))),
        COMPUTE_ROWS,
    ),
)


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


def _text(cell: Cell | FromRow, r: Row, record: Record) -> str:
    if isinstance(cell, FromRow):
        if cell.index is None:
            return r.label
        cell = r.cells[cell.index]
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
                texts = [_text(cell, r, record) for record in records]
            except KeyError as e:
                raise ValueError(
                    f"report {r.report}: the record with {_describe(r.where)} has no field {e}"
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


def build(folder: str | Path = RESULTS, tables: Sequence[Table] = TABLES) -> str:
    """The README's results block (the text between its markers) from the reports in
    ``folder``; ``ValueError`` for a missing report or record, or a line over ``MAX_LINE``."""
    reports = load_reports(folder, sorted({r.report for t in tables for r in t.rows}))
    lines = [line for table in tables for line in render(table, reports)]
    for line in lines:
        if len(line) > MAX_LINE:
            raise ValueError(f"a results line has {len(line)} characters, over {MAX_LINE}: {line}")
    return "\n".join(lines) + "\n"
