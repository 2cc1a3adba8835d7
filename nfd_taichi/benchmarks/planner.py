"""Planner speed: seconds a push at a budget, the work it does, and this CPU's peak.

- time a push: ``plan_push`` on the first field of dev-split gather scenes (an obstacle in
  every other one), after a warm-up push that compiles the kernels; median and 90th
  percentile over the scenes, for each budget;
- work: FLOPs of one prediction and of one whole planned push (``FlopCounterMode``: 2 per
  multiply-add, forward and backward);
- peak: the GFLOP/s of a large float32 matmul measured in the same run, so each budget's
  achieved GFLOP/s is also a fraction of what this machine can do.
"""

from __future__ import annotations

import statistics
import time

import numpy as np
import torch

from ..evaluation import seeds
from ..evaluation.episode import env_for_model
from ..models import load_model
from ..planning import PlannerConfig, Task, config_for_model, plan_push
from ..scene import sample_scene

# the paper's budget: 256 samples, every one refined for 10 Adam steps, one push shape
BUDGETS = {
    "default": {},
    "paper": {"samples": 256, "refine": 256, "iters": 10, "short_points": 0},
}
QUICK_BUDGETS = {"default": {"samples": 8, "refine": 2, "iters": 1}}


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


def run(quick: bool = False) -> dict:
    model = load_model()
    for p in model.parameters():
        p.requires_grad_(False)
    budgets = QUICK_BUDGETS if quick else BUDGETS
    cases = scenes(model, 2 if quick else 6)
    peak = matmul_gflops(256 if quick else 1024, 3 if quick else 5)
    per_prediction = model.flops_per_prediction()
    results: dict = {
        "threads": torch.get_num_threads(),
        "scenes": len(cases),
        "matmul_peak_gflops": peak,
        "mflop_per_prediction": per_prediction / 1e6,
    }
    print(f"matmul peak {peak:.1f} GFLOP/s; {per_prediction / 1e6:.1f} MFLOP a prediction")
    plan_push(model, *cases[0], config_for_model(model, **budgets["default"]), seed=0)  # warm-up
    for name, options in budgets.items():
        cfg = config_for_model(model, **options)
        times = []
        for k, (field, task) in enumerate(cases):
            t0 = time.perf_counter()
            plan_push(model, field, task, cfg, seed=k)
            times.append(time.perf_counter() - t0)
        flops = push_flops(model, *cases[0], cfg)
        median = statistics.median(times)
        results[name] = {
            "options": options,
            "median_s": median,
            "p90_s": float(np.percentile(times, 90)),
            "gflop_per_push": flops / 1e9,
            "achieved_gflops": flops / 1e9 / median,
            "fraction_of_peak": flops / 1e9 / median / peak,
        }
        print(
            f"{name} budget {options or 'PlannerConfig()'}: median {median:.2f} s a push "
            f"(p90 {results[name]['p90_s']:.2f} s), {flops / 1e9:.1f} GFLOP a push, "
            f"{results[name]['fraction_of_peak']:.1%} of the matmul peak"
        )
    return results
