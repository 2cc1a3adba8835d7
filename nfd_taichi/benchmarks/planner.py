"""Planner speed: seconds a push at a budget, for the reference and the shipped implementation
in one run, the work each does, and this CPU's peak.

- implementations: ``reference`` is the classic 6/12/24 U-Net (``nfd_6_12_24.pt``) rolled
  out over the whole field with drift correction; ``default`` is the shipped model with
  ``PlannerConfig``'s defaults (cropped rollouts); the levers on their own (``crop only``,
  ``net only``) are timed at the paper's budget;
- time a push: ``plan_push`` on the first field of dev-split gather scenes (an obstacle in
  every other one), after a warm-up push that compiles the kernels; median and 90th
  percentile over the scenes, for each budget and planner;
- work: FLOPs of one prediction (whole field and crop) and of one planned push
  (``FlopCounterMode``: 2 per multiply-add, forward and backward);
- peak: the GFLOP/s of a large float32 matmul measured in the same run, so each row's
  achieved GFLOP/s is also a fraction of what this machine can do.
"""

from __future__ import annotations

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
# name -> (checkpoint (None: the shipped one), PlannerConfig overrides)
IMPLEMENTATIONS = {
    "reference": (REFERENCE_CHECKPOINT, {"crop": None}),
    "default": (None, {}),
}
LEVERS = {  # each lever on its own, at the paper's budget
    "crop only": (REFERENCE_CHECKPOINT, {}),
    "net only": (None, {"crop": None}),
}
# the paper's budget (256 samples, every one refined for 10 Adam steps) and the reduced one
# the planner shipped with before it ran at the paper's; both with the short-push group
BUDGETS = {
    "paper": {"samples": 256, "refine": 256, "iters": 10},
    "reduced": {"samples": 128, "refine": 16, "iters": 6},
}
QUICK_BUDGETS = {"reduced": {"samples": 8, "refine": 2, "iters": 1}}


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


def scenes(model, count: int) -> list[tuple[np.ndarray, Task]]:
    """First fields and tasks of ``count`` dev-split gather scenes (every other one with an
    obstacle), from the real pybullet env."""
    env = env_for_model(model)
    out = []
    try:
        for k in range(count):
            seed = seeds.scene_seed("dev", k)
            scene = sample_scene("gather", np.random.default_rng(seed), env.grid, k % 2 == 1)
            obs, info = env.reset(seed=seed, options=scene)
            out.append((obs, Task.from_info("gather", info, env.grid)))
    finally:
        env.close()
    return out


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
    if cfg.crop is not None and cfg.crop < model.grid.n:
        g = model.grid
        window = Grid(size=g.size * cfg.crop / g.n, n=cfg.crop, center=g.center)
        out["window"] = model.flops_per_prediction(window) / 1e6
    return out


def run(quick: bool = False) -> dict:
    budgets = QUICK_BUDGETS if quick else BUDGETS
    planners = ("opt",) if quick else ("opt", "curve")
    models = {name: _frozen(ckpt) for name, (ckpt, _) in {**IMPLEMENTATIONS, **LEVERS}.items()}
    cases = scenes(models["default"], 2 if quick else 6)
    peak = matmul_gflops(256 if quick else 1024, 3 if quick else 5)
    results: dict = {"threads": torch.get_num_threads(), "scenes": len(cases),
                     "matmul_peak_gflops": peak, "implementations": {}, "levers": {}}  # fmt: skip
    print(f"matmul peak {peak:.1f} GFLOP/s, {len(cases)} scenes, {results['threads']} threads")

    def config(name: str, budget: dict, planner: str) -> PlannerConfig:
        overrides = {**IMPLEMENTATIONS, **LEVERS}[name][1]
        return config_for_model(models[name], planner=planner, **{**budget, **overrides})

    for name in models:  # warm-up: compile the kernels, size the allocator
        plan_push(models[name], *cases[0], config(name, QUICK_BUDGETS["reduced"], "opt"), seed=0)
    for name in IMPLEMENTATIONS:
        model = models[name]
        base = config(name, {}, "opt")
        entry = {"label": model.label, "options": IMPLEMENTATIONS[name][1],
                 "mflop_per_prediction": prediction_mflop(model, base)}  # fmt: skip
        for budget, options in budgets.items():
            for planner in planners:
                cfg = config(name, options, planner)
                flops = push_flops(model, *cases[0], cfg) if planner == "opt" else None
                row = _row(model, cases, cfg, peak, flops)
                entry[f"{budget}/{planner}"] = {"budget": options, **row}
                print(f"{name} ({model.label}) {budget} {planner}: median {row['median_s']:.2f} s "
                      f"(p90 {row['p90_s']:.2f} s)", flush=True)  # fmt: skip
        results["implementations"][name] = entry
    if not quick:
        for name in LEVERS:
            cfg = config(name, BUDGETS["paper"], "opt")
            row = _row(models[name], cases, cfg, peak, push_flops(models[name], *cases[0], cfg))
            results["levers"][name] = {"label": models[name].label, "options": LEVERS[name][1],
                                       "mflop_per_prediction": prediction_mflop(models[name], cfg),
                                       "paper/opt": row}  # fmt: skip
            print(f"{name}: median {row['median_s']:.2f} s", flush=True)
    ref, new = results["implementations"]["reference"], results["implementations"]["default"]
    results["speedup"] = {
        key: ref[key]["median_s"] / new[key]["median_s"] for key in ref if "/" in key
    }
    return results


def report_body(results: dict) -> str:
    """The report body: time a push per implementation, budget and planner, and the levers."""
    from ..reports import markdown_table

    def work(entry: dict) -> str:
        m = entry["mflop_per_prediction"]
        return f"{m['whole_field']:.1f}" + (
            f" ({m['window']:.2f} a window)" if "window" in m else ""
        )

    rows = []
    for name, entry in results["implementations"].items():
        for key, row in entry.items():
            if "/" not in key:
                continue
            budget, planner = key.split("/")
            gflop = f"{row['gflop_per_push']:.0f}" if "gflop_per_push" in row else "–"
            peak = f"{row['fraction_of_peak']:.1%}" if "fraction_of_peak" in row else "–"
            rows.append([name, entry["label"], work(entry), budget, planner,
                         f"{row['median_s']:.2f}", f"{row['p90_s']:.2f}", gflop, peak,
                         f"{results['speedup'][key]:.1f}×" if name == "default" else "1×"])  # fmt: skip
    for name, entry in results.get("levers", {}).items():
        row = entry["paper/opt"]
        ref = results["implementations"]["reference"]["paper/opt"]["median_s"]
        rows.append([name, entry["label"], work(entry), "paper", "opt", f"{row['median_s']:.2f}",
                     f"{row['p90_s']:.2f}", f"{row['gflop_per_push']:.0f}",
                     f"{row['fraction_of_peak']:.1%}", f"{ref / row['median_s']:.1f}×"])  # fmt: skip
    headers = ["implementation", "model", "MFLOP / prediction", "budget", "planner",
               "median s / push", "p90 s / push", "GFLOP / push", "of matmul peak",
               "speed-up vs reference"]  # fmt: skip
    return markdown_table(headers, rows)
