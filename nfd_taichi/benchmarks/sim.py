"""Simulation benchmark: physics steps/s with 50 cubes, render cost, datagen and rollout
throughput per backend.

Ratios against references measured in the same run: the real-time factor (simulated
seconds per wall second), the windowed render against the full-square render, and each
backend's datagen rate (transitions/s) and rollout rate (trials/h) against the local
backend with one process. The Ray rows run on a local Ray of 2 CPUs (``ray.init`` not
timed; its workers warmed once, as a cluster's stay up between runs) with 1 and 2 tasks in
flight; a local pool is spawned for each run, as ``generate_data.py`` does. Every run of a
kind does the same work (same seeds). The machine's load average is reported with them,
since other processes share its cores.
"""

from __future__ import annotations

import os
import tempfile
import time

import numpy as np

from ..data.generate import PushConfig, generate_dataset
from ..distributed import LocalBackend, RayBackend
from ..sim import bodies as scene
from ..sim.env import EnvConfig, PileEnv

# the tiny rollout of the trials/h rows: dev-split gather trials, NFD-Opt, a small budget
ROLLOUT = {"pushes": 2, "planner": {"samples": 8, "refine": 2, "iters": 2, "short_points": 0}}


def _physics_rate(env: PileEnv, steps: int) -> float:
    """Physics steps/s while the blade sweeps through the pile (contacts active)."""
    env.reset(seed=0)
    z = scene.pusher_center_z()
    env.client.resetBasePositionAndOrientation(env.bodies.pusher, [0.40, 0.0, z], [0, 0, 0, 1])
    xs = 0.40 + np.arange(1, steps + 1) * env.config.push_speed * env.config.time_step
    t0 = time.perf_counter()
    for x in xs:
        env._drive(np.array([x, 0.0, z]), 0.0)
    return steps / (time.perf_counter() - t0)


def _render_times(env: PileEnv, repeats: int) -> tuple[float, float]:
    """Seconds per observation: windowed around the pile, and the whole square."""
    env.observe()
    t0 = time.perf_counter()
    for _ in range(repeats):
        env.observe()
    windowed = (time.perf_counter() - t0) / repeats
    t0 = time.perf_counter()
    for _ in range(repeats):
        env.camera.density(env.client, env.bodies.objects)
    return windowed, (time.perf_counter() - t0) / repeats


def _datagen_rate(transitions: int, backend) -> tuple[float, int]:
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "bench.h5")
        t0 = time.perf_counter()
        stats = generate_dataset(
            out, transitions, seed=123, push_cfg=PushConfig(), progress=False, backend=backend
        )
        return stats["transitions"] / (time.perf_counter() - t0), stats["transitions"]


def _rollout_rate(trials: int, backend) -> float:
    """Trials/h of the tiny rollout on ``backend`` (None: in this process, one thread)."""
    import torch

    from ..evaluation.rollout import RolloutConfig, run_rollouts
    from ..models import load_model

    model = load_model()
    for p in model.parameters():
        p.requires_grad_(False)
    config = RolloutConfig(settings=("gather",), planners=("opt",), split="dev", trials=trials,
                           **ROLLOUT)  # fmt: skip
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as each Ray task
    try:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            run_rollouts(config, model, tmp, "benchmark", backend=backend)
            return trials * 3600 / (time.perf_counter() - t0)
    finally:
        torch.set_num_threads(threads)


def _warm(_: int) -> int:
    """Import what the tasks run (a Ray worker's first task pays for it otherwise)."""
    from ..data import generate  # noqa: F401
    from ..evaluation import rollout  # noqa: F401

    time.sleep(0.5)  # long enough for both workers to take one
    return os.getpid()


def _backend_rows(n: int, trials: int) -> tuple[list[dict], float | None]:
    """Datagen and rollout rates, local 1 and 2 processes then Ray 1 and 2 tasks in flight
    (``workers`` × ``n`` transitions, × ``trials`` trials); and the seconds ``ray.init``
    took (None: no Ray)."""

    def row(backend: str, workers: int, data, trial) -> dict:
        rate, got = _datagen_rate(workers * n, data)
        per_h = _rollout_rate(workers * trials, trial)
        return {"backend": backend, "workers": workers, "transitions": got,
                "transitions_per_s": round(rate, 2), "trials": workers * trials,
                "trials_per_h": round(per_h, 1)}  # fmt: skip

    rows = [row("local", 1, LocalBackend(1), None)]
    rows.append(row("local", 2, LocalBackend(2), LocalBackend(2, threads=1)))
    try:
        import ray
    except ImportError:
        return rows, None
    if ray.is_initialized():
        raise ValueError("the sim benchmark starts its own Ray: call ray.shutdown() first")
    t0 = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    init_s = time.perf_counter() - t0
    try:
        list(RayBackend(workers=2).imap(_warm, [(0,), (1,)]))
        for workers in (1, 2):
            rows.append(
                row("ray", workers, RayBackend(workers=workers), RayBackend(workers=workers))
            )
    finally:
        ray.shutdown()
    return rows, init_s


def run(quick: bool = False) -> dict:
    cfg = EnvConfig(num_objects=50)
    env = PileEnv(cfg)
    steps = 120 if quick else 600
    rate = _physics_rate(env, steps)
    windowed, full = _render_times(env, 5 if quick else 20)
    env.close()
    n = 40 if quick else 200
    rows, ray_init_s = _backend_rows(n, 1 if quick else 6)
    rate1, rate2 = (r["transitions_per_s"] for r in rows[:2])
    n1, n2 = (r["transitions"] for r in rows[:2])
    for r in rows:
        r["transitions_per_s_vs_local_1"] = round(r["transitions_per_s"] / rate1, 2)
        r["trials_per_h_vs_local_1"] = round(r["trials_per_h"] / rows[0]["trials_per_h"], 2)
    result = {
        "objects": 50,
        "physics_steps_per_s": round(rate, 1),
        "real_time_factor": round(rate * cfg.time_step, 2),
        "render_windowed_ms": round(1e3 * windowed, 2),
        "render_full_ms": round(1e3 * full, 2),
        "render_speedup": round(full / windowed, 2),
        "datagen_1_worker_transitions_per_s": round(rate1, 2),
        "datagen_2_workers_transitions_per_s": round(rate2, 2),
        "datagen_transitions": [n1, n2],
        "scaling_1_to_2_workers": round(rate2 / rate1, 2),
        "backends": rows,
        "rollout": ROLLOUT,
        "ray_init_s": None if ray_init_s is None else round(ray_init_s, 1),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "cpu_count": os.cpu_count(),
    }
    for k, v in result.items():
        print(f"  {k}: {v}", flush=True)
    return result


def report_body(result: dict) -> str:
    """The report body: the physics and render measures, then one row a backend."""
    from ..reports import markdown_table

    skip = {"backends", "rollout", "datagen_transitions"}
    measures = [(k, v) for k, v in result.items() if k not in skip]
    rows = [[r["backend"], r["workers"], r["transitions"], f"{r['transitions_per_s']:.2f}",
             f"{r['transitions_per_s_vs_local_1']:.2f}×", r["trials"],
             f"{r['trials_per_h']:.0f}", f"{r['trials_per_h_vs_local_1']:.2f}×"]
            for r in result["backends"]]  # fmt: skip
    headers = ["backend", "workers", "transitions", "transitions/s", "vs local 1",
               "trials", "trials/h", "vs local 1"]  # fmt: skip
    p = result["rollout"]["planner"]
    note = (f"\nDatagen: 50 cubes, seed 123. Trials: dev-split gather, NFD-Opt, "
            f"{result['rollout']['pushes']} pushes, {p['samples']} draws, {p['refine']} refined "
            f"{p['iters']} Adam steps, 1 torch thread a task; local 1: in this process, one env. "
            "Ray: a local Ray of 2 CPUs, the given number of tasks in flight.\n")  # fmt: skip
    return (
        markdown_table(["measure", "value"], measures) + "\n" + markdown_table(headers, rows) + note
    )
