"""The README's results tables: each row one line naming its report and the field values that
pick its record (``headline.row``), each caption written from the rows it selected."""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

from .headline import (
    DASH,
    LABEL,
    LINK,
    Beside,
    FromRow,
    Ratio,
    Record,
    Reports,
    Table,
    describe,
    mass_range,
    paper,
    plus_minus,
    pushes,
    realised_share,
    row,
    seconds,
    success_after,
    under_half,
    value_of,
    xi,
)

# --- captions: the split, trials and budget in words, from the selected records ----------


def _only(values: set, what: str) -> Any:
    if len(values) != 1:
        raise ValueError(f"the rows of one table differ in {what}: {sorted(values)}")
    return values.pop()


def _first(records: Sequence[Record], what: str, **where: Any) -> Record:
    for r in records:
        if all(r.get(k) == v for k, v in where.items()):
            return r
    raise ValueError(f"the caption needs a row with {what} ({describe(where)})")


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
        f"NFD-{planner.capitalize()}, default model, {_split_and_trials(records)}; friction per"
        f" body (a contact: the product); camera: {_link('rollout_camera')}"
    )


def prediction_caption(reports: Reports, records: Sequence[Record]) -> str:
    shipped = _first(records, "the shipped model", label=NFD)
    held, nothing = shipped["held_out"], shipped["identity"]
    data = reports["prediction_test"]["provenance"]["seeds"]["description"]
    return (
        f"{data} ({held['transitions']:,} transitions), MSE ×10⁻³ a pixel, 1 in"
        f" {shipped['every']} steps and push end; nothing moves:"
        f" {nothing['seq_mse'] * 1e3:.2f} / {nothing['end_mse'] * 1e3:.2f}"
    )


def default_caption(reports: Reports, records: Sequence[Record]) -> str:
    budget = budget_in_words(_first(records, "a gradient search", planner="opt")["budget"])
    return (
        f"NFD-Opt unless named, {_split_and_trials(records)}, {budget}, stop at success"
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
# the shipped diffusion policies' tags, as diffusion_policy.json's "policies" names them
DIFFUSION_TAGS = {"diffusion_1k.pt": "833722b2", "diffusion_10k.pt": "028cc7dd"}
DIFFUSION_10K = DIFFUSION_TAGS["diffusion_10k.pt"]
SUCCESS = plus_minus("mean_success", "se_success", 3)
COST = plus_minus("mean_normalized_cost", "se_normalized_cost", 4)
PUSH_TIME = seconds("median_s")
FASTER = value_of("speedup", "{:.1f}× faster")
FASTER_THAN_REFERENCE = value_of("speedup_vs_reference", "{:.1f}× faster")
TIME_OF_NFD = value_of("time_vs_shipped_nfd", "{:.1f}× the time")


def PLAN_AND_LOOP(r: Record) -> str:  # noqa: N802 (a cell, named like the others)
    """The planner's time a push and the loop's, with a robot executing each push."""
    return f"{seconds('median_planning_time')(r)} ({seconds('median_loop_time')(r)})"


GATED = {"implementation": "gated"}  # the U-Net of the gated head in the planner benchmark


def GATED_TIME(r: Record) -> str:  # noqa: N802 (a cell, named like the others)
    return f"the U-Net, same run: {PUSH_TIME(r)}"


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
    row("Diffusion Policy, 10k", "diffusion_policy", setting=("gather", "gather+obstacle"), budget=f"*policy {DIFFUSION_10K}*"),
    row("NFD-Curve", "rollout_baselines", setting="gather+obstacle", model=NFD, planner="curve"),
    row("NFD-Opt", "rollout_table", split="test", setting="split", planner="opt"),
    row("NFD-Opt", "rollout_table", split="test", setting="spread", planner="opt"),
)  # fmt: skip

ZERO_SHOT_ROWS = (
    row("200 octahedra / 300 beans / mixed cubes", "generalization_transport", planner="curve", scene=(
        "num_objects=200,objects=octahedra", "num_objects=300,objects=beans,size_range=0.006-0.01", "size_range=0.006-0.015")),
    row("pusher 7.5 / 4 cm", "generalization_transport", scene=("pusher_length=0.075", "pusher_length=0.04"), planner="curve"),
    row("friction 0.1 / 0.2 / 1 at 10 cm/s", "generalization_transport", scene=("friction=0.1", "friction=0.2", "friction=1"), planner="curve"),
    row("friction 0.1 / 0.2, blade at 2 / 4 cm/s", "generalization_transport", planner="curve",
        scene=("friction=0.1,push_speed=0.02", "friction=0.2,push_speed=0.04")),
    row("friction 0.1 / 0.2, the pile formed at 0.5, blade at 2 / 4 cm/s", "generalization_transport", planner="curve",
        scene=("drop_friction=0.5,friction=0.1,push_speed=0.02", "drop_friction=0.5,friction=0.2,push_speed=0.04")),
    row("mass ×0.1 / ×10 / ×0.1 at friction 0.2", "generalization_transport", planner="curve",
        scene=("mass=0.001", "mass=0.1", "friction=0.2,mass=0.001")),
    row("25 / 100 / 150 cubes", "generalization_transport", scene=("num_objects=25", "num_objects=100", "num_objects=150"), planner="curve"),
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
    row("gather+obstacle", "rollout_obstacle_20", setting="gather+obstacle", scene="", planner="opt"),
    row("far (≥ 0.3 m)", "rollout_transport", setting="far", scene="", planner="opt"),
    row("0.6 × 0.6 m table", "rollout_transport", setting="gather", scene="workspace=0.6x0.6", planner="opt"),
    row("0.5 × 1 m table", "rollout_transport", setting="gather", scene="workspace=0.5x1", planner="opt"),
    row("0.5 × 1 m, expert", "rollout_transport", setting="gather", scene="workspace=0.5x1", planner="expert"),
    row("gather+obstacle, NFD-Curve", "rollout_transport_paper", setting="gather+obstacle", planner="curve"),
    row("split / spread", "rollout_transport_paper", setting=("split", "spread"), planner="opt"),
    row("gather / +obst., planned ahead", "planning_ahead", setting=("gather", "gather+obstacle"), planner="opt"),
)  # fmt: skip

COMPUTE_ROWS = (
    row("NFD-Opt a push, default model", "planner_speed", PUSH_TIME, Beside(GATED_TIME, GATED, ("budget", "planner")),
        Ratio("median_s", GATED, ("budget", "planner"), "{:.2f}× the time"), implementation="default", budget="paper", planner="opt"),
    row("DPI-Opt, a push", "compute", PUSH_TIME, "the U-Net NFD-Opt, same run", TIME_OF_NFD, model="DPI", planner="opt"),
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
            ("scripted expert, same scenes", Beside(SUCCESS, {"planner": "expert"})),
        ),
        ZERO_SHOT_ROWS,
    ),
    Table(
        "Prediction (paper Fig. 4a, [4b](docs/figures/prediction_fields.png))",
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
        "Default model (mass-conserving)",
        default_caption,
        (
            ("setting", LABEL),
            ("pushes", pushes),
            ("success ± s.e.", SUCCESS),
            ("after 10 pushes", success_after(10)),
            ("realised / predicted gain", realised_share),
            ("pushes realising < ½", under_half),
            ("median plan time (loop, robot pushing)", PLAN_AND_LOOP),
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
