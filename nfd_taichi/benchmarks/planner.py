"""Planner speed: seconds a push at a budget, for the reference and the shipped implementation
in one run, the work each does, and this CPU's peak.

- implementations: ``reference`` is the classic 6/12/24 U-Net (``nfd_6_12_24.pt``) rolled
  out over the whole field with drift correction; ``default`` is the default model (the
  mass-conserving 8/16 at half resolution, one prediction every two recorded steps) with
  ``PlannerConfig``'s defaults (cropped rollouts); ``gated``: the U-Net of the gated head
  (``nfd_8_16_gated.pt``) with the same planner; the levers are timed at the paper's budget on their own
  (``crop only``: the classic net on windows; ``net only``: the small net of stride 1 over
  the whole field) and together but for the stride (``stride 1``: the small net of stride 1
  on windows, twice the sequential steps);
- time a push: ``plan_push`` on the first field of dev-split gather scenes (an obstacle in
  every other one), after a warm-up push that compiles the kernels; median and 90th
  percentile over the scenes, for each budget and planner;
- work: FLOPs of one prediction (whole field and crop) and of one planned push
  (``FlopCounterMode``: 2 per multiply-add, forward and backward);
- peak: the GFLOP/s of a large float32 matmul measured in the same run, so each row's
  achieved GFLOP/s is also a fraction of what this machine can do;
- the closed loop (``loop``): every push of a few dev episodes, in the loop and replayed
  in fresh processes by this code and, with ``baseline_rev``, by a git revision's.
"""

from __future__ import annotations

import math
import statistics
import time

import numpy as np
import torch

from ..evaluation import seeds
from ..evaluation.episode import env_for_model
from ..grid import Grid
from ..models import load_model
from ..models.checkpoint import CHECKPOINT_DIR
from ..planning import PlannerConfig, Task, config_for_model, plan_push
from ..scene import sample_scene

REFERENCE_CHECKPOINT = CHECKPOINT_DIR / "nfd_6_12_24.pt"
STRIDE1_CHECKPOINT = CHECKPOINT_DIR / "nfd_8_16_stride1.pt"
GATED_CHECKPOINT = CHECKPOINT_DIR / "nfd_8_16_gated.pt"  # the U-Net of the paper's tables
# name -> (checkpoint (None: the shipped one), PlannerConfig overrides): the classic U-Net
# over the whole field with drift correction, the shipped planner, and each lever alone
IMPLEMENTATIONS = {
    "reference": (REFERENCE_CHECKPOINT, {"crop": None}),
    "default": (None, {}),
    "stride 1": (STRIDE1_CHECKPOINT, {}),
    "crop only": (REFERENCE_CHECKPOINT, {}),
    "net only": (STRIDE1_CHECKPOINT, {"crop": None}),
    "gated": (GATED_CHECKPOINT, {}),
}
# the paper's budget (256 samples, every one refined for 10 Adam steps) and the reduced one
# the planner ran before it ran the paper's; both with the short-push group
BUDGETS = {
    "paper": {"samples": 256, "refine": 256, "iters": 10},
    "reduced": {"samples": 128, "refine": 16, "iters": 6},
}
# (implementation, budget, planner) timed, in this order
ROWS = [
    ("reference", "reduced", "opt"),
    ("default", "reduced", "opt"),
    ("reference", "paper", "opt"),
    ("default", "paper", "opt"),
    ("default", "paper", "curve"),
    ("gated", "paper", "opt"),
    ("gated", "paper", "curve"),
    ("stride 1", "paper", "opt"),
    ("crop only", "paper", "opt"),
    ("net only", "paper", "opt"),
]
QUICK_ROWS = [("reference", "quick", "opt"), ("default", "quick", "opt")]
# rows timed again with the model and the search on a CUDA device, where torch sees one
DEVICE_ROWS = [("default", "paper", "opt"), ("default", "paper", "curve")]
QUICK_BUDGET = {"samples": 8, "refine": 2, "iters": 1}


def matmul_gflops(n: int = 1024, repeats: int = 5) -> float:
    """Median GFLOP/s of an ``n × n`` float32 matmul (2 n³ FLOPs)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t0)
    return 2 * n**3 / statistics.median(times) / 1e9


def scene_observations(model, count: int) -> list:
    """``(Observation, Task)`` of the first fields (with the true object poses) of ``count``
    dev-split gather scenes, every other one with an obstacle, from the real pybullet env."""
    from ..policies import Observation
    from ..sim.bodies import footprint_radius

    env = env_for_model(model)
    radius = footprint_radius(env.config.objects, env.config.largest_size)
    out = []
    try:
        for k in range(count):
            seed = seeds.scene_seed("dev", k)
            scene = sample_scene("gather", np.random.default_rng(seed), env.grid, k % 2 == 1)
            obs, info = env.reset(seed=seed, options=scene)
            view = Observation(obs, info["object_poses"], radius, env.config.objects)
            out.append((view, Task.from_info("gather", info, env.grid)))
    finally:
        env.close()
    return out


def scenes(model, count: int) -> list[tuple[np.ndarray, Task]]:
    """The fields and tasks of ``scene_observations``."""
    return [(view.field, task) for view, task in scene_observations(model, count)]


def push_flops(model, field: np.ndarray, task: Task, cfg: PlannerConfig) -> int:
    """FLOPs of one ``plan_push`` (every forward and backward through the model)."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:
        plan_push(model, field, task, cfg, seed=0)
    return int(counter.get_total_flops())


def _frozen(checkpoint):
    model = load_model(checkpoint)
    for p in model.parameters():
        p.requires_grad_(False)
    return model


def time_pushes(model, cases, cfg: PlannerConfig) -> list[float]:
    times = []
    for k, (field, task) in enumerate(cases):
        t0 = time.perf_counter()
        plan_push(model, field, task, cfg, seed=k)
        times.append(time.perf_counter() - t0)
    return times


def network_floor(model, field: np.ndarray, task: Task, cfg: PlannerConfig) -> dict:
    """The model's network alone at every call one ``plan_push`` makes: its convolutions
    (``NFDModel.output_maps``) forward, and where the search took a gradient backward to
    its three inputs, on inputs of each call's shape. No head, rollout bookkeeping or
    search: the least any implementation that keeps this network and torch's
    convolutions spends on the push. Returns its seconds, calls and GFLOP."""
    from torch.utils.flop_counter import FlopCounterMode

    calls = []

    def record(module, args, kwargs):
        calls.append((tuple(args[0].shape), torch.is_grad_enabled()))

    handle = model.register_forward_pre_hook(record, with_kwargs=True)
    try:
        plan_push(model, field, task, cfg, seed=0)
    finally:
        handle.remove()
    g = torch.Generator().manual_seed(0)
    inputs = {shape: [torch.rand(shape, generator=g) for _ in range(3)] for shape, _ in calls}

    def replay() -> None:
        for shape, grad in calls:
            xs = [x.requires_grad_(grad) for x in inputs[shape]]
            with torch.set_grad_enabled(grad):
                z = model.output_maps(*xs)[1]
                if grad:
                    torch.autograd.grad(z, xs, torch.ones_like(z))

    counter = FlopCounterMode(display=False)
    with counter:
        replay()
    t0 = time.perf_counter()
    replay()
    return {"seconds": time.perf_counter() - t0, "calls": len(calls),
            "gflop": counter.get_total_flops() / 1e9}  # fmt: skip


def _row(model, cases, cfg: PlannerConfig, peak: float, flops: int | None) -> dict:
    times = time_pushes(model, cases, cfg)
    median = statistics.median(times)
    row = {"median_s": median, "p90_s": float(np.percentile(times, 90)), "times_s": times}
    if flops is not None:
        row.update(
            gflop_per_push=flops / 1e9,
            achieved_gflops=flops / 1e9 / median,
            fraction_of_peak=flops / 1e9 / median / peak,
        )
    return row


def prediction_mflop(model, cfg: PlannerConfig) -> dict:
    """MFLOP of one prediction over the whole field and over one rollout window."""
    out = {"whole_field": model.flops_per_prediction() / 1e6}
    if cfg.crop is not None and cfg.crop < min(model.grid.shape):
        g = model.grid
        window = Grid(size=g.resolution * cfg.crop, n=cfg.crop, center=g.center)
        out["window"] = model.flops_per_prediction(window) / 1e6
    return out


def run(quick: bool = False, baseline_rev: str | None = None, rounds: int = 1) -> dict:
    from . import loop

    if baseline_rev is not None:  # an unknown revision fails before anything is timed
        loop.check_revision(baseline_rev)
    rows = QUICK_ROWS if quick else ROWS
    budgets = {"quick": QUICK_BUDGET} if quick else BUDGETS
    models = {name: _frozen(IMPLEMENTATIONS[name][0]) for name in dict.fromkeys(r[0] for r in rows)}
    cases = scenes(models["default"], 2 if quick else 4)
    peak = matmul_gflops(256 if quick else 1024, 3 if quick else 5)
    cuda = torch.cuda.is_available()
    results: dict = {"threads": torch.get_num_threads(), "scenes": len(cases),
                     "matmul_peak_gflops": peak, "rows": [],
                     "cuda": torch.cuda.get_device_name() if cuda else None}  # fmt: skip
    print(f"matmul peak {peak:.1f} GFLOP/s, {len(cases)} scenes, {results['threads']} threads; "
          f"CUDA: {results['cuda'] or 'none, its rows skipped'}")  # fmt: skip

    def config(name: str, budget: dict, planner: str) -> PlannerConfig:
        return config_for_model(
            models[name], planner=planner, **{**budget, **IMPLEMENTATIONS[name][1]}
        )

    for name, model in models.items():  # warm-up: compile the kernels, size the allocator
        plan_push(model, *cases[0], config(name, QUICK_BUDGET, "opt"), seed=0)
    timed = [(*r, "cpu") for r in rows] + [(*r, "cuda") for r in DEVICE_ROWS if cuda and not quick]
    for name, budget, planner, device in timed:
        model, cfg = models[name].to(device), config(name, budgets[budget], planner)
        if device != "cpu":  # warm-up on the device
            plan_push(model, *cases[0], config(name, QUICK_BUDGET, planner), seed=0)
        flops = push_flops(model, *cases[0], cfg) if planner == "opt" and device == "cpu" else None
        row = {"implementation": name, "label": model.label, "budget": budget,
               "planner": planner, "device": device, "steps": [cfg.num_points - 1]
               + ([cfg.short_points - 1] if cfg.short_points else []),
               "options": {**budgets[budget], **IMPLEMENTATIONS[name][1]},
               "mflop_per_prediction": prediction_mflop(model, cfg),
               **_row(model, cases, cfg, peak if device == "cpu" else math.nan, flops)}  # fmt: skip
        models[name].to("cpu")
        results["rows"].append(row)
        print(f"{name} ({model.label}) {budget} {planner} on {device}: median "
              f"{row['median_s']:.2f} s (p90 {row['p90_s']:.2f} s)", flush=True)  # fmt: skip
    floor = {}
    for planner in ("opt", "curve"):
        cfg = config("default", budgets["quick" if quick else "paper"], planner)
        runs = [network_floor(models["default"], *case, cfg) for case in cases]
        median = statistics.median(r["seconds"] for r in runs)
        floor[planner] = {"median_s": median, "runs": runs,
                          "fraction_of_peak": statistics.median(r["gflop"] for r in runs)
                          / median / peak}  # fmt: skip
        print(f"default network alone, {planner}: median {median:.2f} s a push", flush=True)
    results["network_floor"] = floor
    reference = {(r["budget"], r["planner"]): r["median_s"] for r in results["rows"]
                 if r["implementation"] == "reference"}  # fmt: skip
    for r in results["rows"]:
        base = reference.get((r["budget"], r["planner"]))
        r["speedup_vs_reference"] = None if base is None else base / r["median_s"]
    results["loop"] = loop.run(quick, baseline_rev, rounds, peak)
    return results


def report_body(results: dict) -> str:
    """The report body: time a push per implementation, budget and planner."""
    from ..reports import markdown_table

    def work(m: dict) -> str:
        return f"{m['whole_field']:.1f}" + (
            f" ({m['window']:.2f} a window)" if "window" in m else ""
        )

    def pct(r: dict, key: str, text: str) -> str:
        return text.format(r[key]) if r.get(key) is not None else "–"

    body = [[r["implementation"], r["label"], r.get("device", "cpu"), work(r["mflop_per_prediction"]),
             " + ".join(map(str, r.get("steps", []))), r["budget"],
             r["planner"], f"{r['median_s']:.2f}", f"{r['p90_s']:.2f}",
             pct(r, "gflop_per_push", "{:.0f}"), pct(r, "fraction_of_peak", "{:.1%}"),
             pct(r, "speedup_vs_reference", "{:.1f}×")] for r in results["rows"]]  # fmt: skip
    headers = ["implementation", "model", "device", "MFLOP / prediction", "steps a push", "budget", "planner",
               "median s / push", "p90 s / push", "GFLOP / push", "of matmul peak",
               "speed-up vs reference"]  # fmt: skip
    note = (f"\n{results['scenes']} dev-split gather scenes (every other one with an obstacle), "
            f"{results['threads']} torch threads; matmul peak {results['matmul_peak_gflops']:.1f} "
            "GFLOP/s. Budgets: " + "; ".join(f"{k} {v}" for k, v in BUDGETS.items())
            + ", each plus the short-push group at half the samples. reference: the classic "
            "U-Net over the whole field with drift correction; default: the default (mass-conserving) "
            "model and planner; gated: the gated U-Net with it; crop only / net only: each "
            "lever on its own. CUDA rows: "
            + (f"on {results['cuda']} (speed-up against the CPU reference)"
               if results.get("cuda") else "skipped, torch sees no CUDA device") + ".\n")  # fmt: skip
    floor = results.get("network_floor")
    if floor:
        note += ("\nThe default model's network alone (its convolutions forward, and backward to "
                 "its inputs where the search takes a gradient, at every call one push makes on "
                 "the same scenes; no head, rollout bookkeeping or search): "
                 + ", ".join(f"{p} {f['median_s']:.2f} s a push ({f['fraction_of_peak']:.1%} of "
                             "the matmul peak)" for p, f in floor.items())
                 + ", the least a push costs while the network and torch's convolutions stay.\n")  # fmt: skip
    text = markdown_table(headers, body) + note
    return text + ("\n" + loop_body(results["loop"]) if "loop" in results else "")


def loop_body(r: dict) -> str:
    """The closed-loop table: seconds a push in the loop and in each replay."""
    from ..reports import markdown_table

    rows = []
    runs = [("in the loop", "this commit", r["loop"])]
    runs += [(f"replay {k + 1}", "this commit", c) for k, c in enumerate(r["current"])]
    runs += [(f"replay {k + 1}", f"`{r['baseline']}`", b)
             for k, b in enumerate(r.get("baseline_runs", []))]  # fmt: skip
    for where, code, times in runs:
        for planner in ("opt", "curve"):
            t = times.get(planner)
            if t is None:
                continue
            share = "–"
            if planner == "opt" and r.get("gflop_per_push") and where == "in the loop":
                share = f"{r['gflop_per_push'] / t['median_s'] / r['matmul_peak_gflops']:.1%}"
            first = "–" if where == "in the loop" else f"{times['first_s']:.2f}"
            rows.append([where, code, planner, first, f"{t['median_s']:.2f}", f"{t['p90_s']:.2f}",
                         str(t["pushes"]), share])  # fmt: skip
    headers = ["run", "code", "planner", "first push of a fresh process, s", "median s / push",
               "p90 s / push", "pushes", "of matmul peak"]  # fmt: skip
    speed = r.get("speedup")
    note = (f"\nClosed loop: {r['episodes']} dev episodes ({', '.join(r['scenes'])}) of up to "
            f"{r['pushes']} pushes, stopping at success, default model at {r['budget']}, "
            f"{r['threads']} threads. Medians and p90 leave out each process's first push. "
            "Replays plan the loop's recorded fields again in fresh processes, alternating "
            "with the baseline. Largest relative difference of a push's predicted cost: "
            f"{r['cost_gap_current']:.1e} (replays of this commit against the loop)")
    if speed:
        note += (f", {r['cost_gap_baseline']:.1e} (`{r['baseline']}` against the loop). "
                 "Speed-up of this commit over the baseline (median of the replays' medians): "
                 + ", ".join(f"{p} {v:.2f}×" for p, v in speed.items()))
    lt = r["loop_time"]
    note += (". With a robot executing each push at the env's speeds, the loop's median seconds "
             "a push, planning on the observed field / planning ahead (refining "
             f"{r['ahead_iters']} steps on the observed field), the same scenes: "
             + ", ".join(f"{p} {t['sequential']:.2f} / {t['ahead']:.2f} s" for p, t in lt.items()))
    return "### closed loop\n\n" + markdown_table(headers, rows) + note + ".\n"
