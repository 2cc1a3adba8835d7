"""Simulation benchmark: physics steps/s with 50 cubes, render cost, datagen throughput.

Ratios against references measured in the same run: the real-time factor (simulated
seconds per wall second), the windowed render against the full-square render, and the
two-worker datagen rate against one worker. The machine's load average is reported with
them, since other processes share its cores.
"""

from __future__ import annotations

import os
import tempfile
import time

import numpy as np

from ..data.generate import PushConfig, generate_dataset
from ..sim import bodies as scene
from ..sim.env import EnvConfig, PileEnv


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


def _datagen_rate(transitions: int, workers: int) -> tuple[float, int]:
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "bench.h5")
        t0 = time.perf_counter()
        stats = generate_dataset(
            out, transitions, seed=123, workers=workers, push_cfg=PushConfig(), progress=False
        )
        return stats["transitions"] / (time.perf_counter() - t0), stats["transitions"]


def run(quick: bool = False) -> dict:
    cfg = EnvConfig(num_objects=50)
    env = PileEnv(cfg)
    steps = 120 if quick else 600
    rate = _physics_rate(env, steps)
    windowed, full = _render_times(env, 5 if quick else 20)
    env.close()
    n = 40 if quick else 200
    rate1, n1 = _datagen_rate(n, 1)
    rate2, n2 = _datagen_rate(2 * n, 2)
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
        "load_average_1min": round(os.getloadavg()[0], 2),
        "cpu_count": os.cpu_count(),
    }
    for k, v in result.items():
        print(f"  {k}: {v}", flush=True)
    return result
