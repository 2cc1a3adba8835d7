"""Soak benchmark: resident memory and time per trial over a long run, in this process.

Two phases, each as its command runs them with freed memory kept for reuse
(``allocator.keep_freed_memory``): a tiny-budget rollout evaluation (``run_rollouts`` in
this process, one env for every trial, the store and report written after each trial, as
``evaluate.py rollout`` does) and a random-push data generation (``generate_dataset`` into
a temporary file, one episode at a time). The resident set size (``VmRSS``) is read after
every trial and every episode; after a warm-up (the first ``WARMUP_SHARE`` of them, where
caches, compiled kernels and the kept heap reach their size) the least-squares slope of RSS
against the trial index is the growth per trial, and a phase passes where it is under
``LIMIT_MB``. Time per trial is reported beside it, with the machine's load average, since
other processes share its cores.
"""

from __future__ import annotations

import math
import os
import statistics
import tempfile
import time
from collections.abc import Callable, Generator, Iterable
from typing import Any

import numpy as np

MB = 1e6  # bytes; the limit is 1 MB of growth per trial
LIMIT_MB = 1.0
WARMUP_SHARE = 0.1
# the evaluation: dev-split gather trials, NFD-RS with 4 draws and no short-push group
EVALUATION = {"settings": ("gather",), "planners": ("rs",), "split": "dev", "pushes": 3,
              "planner": {"samples": 4, "refine": 4, "short_points": 0}}  # fmt: skip
DATAGEN_SEED = 321
# (full, quick) trials of the evaluation and episodes of the generation: at about 2.5-3.3 s
# a trial and 1.0-1.3 s an episode, each full phase takes about 4 minutes on two cores
SIZES = {"evaluation": (90, 4), "datagen": (200, 4)}


def rss_mb() -> float:
    """This process's resident set size in MB (``/proc/self/status`` ``VmRSS``; elsewhere
    psutil's, or ``ValueError`` without it)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024 / MB  # the kernel's kB are KiB
    except OSError:
        pass
    try:
        import psutil
    except ImportError as e:
        raise ValueError("the soak benchmark reads RSS from /proc or psutil: neither here") from e
    return psutil.Process().memory_info().rss / MB


def slope(values: Iterable[float]) -> float:
    """The least-squares slope of ``values`` against their index (NaN under two values)."""
    y = np.asarray(list(values), dtype=np.float64)
    if len(y) < 2:
        return float("nan")
    return float(np.polyfit(np.arange(len(y), dtype=np.float64), y, 1)[0])


def warmup_count(n: int) -> int:
    """Samples left out as warm-up: ``WARMUP_SHARE`` of ``n``, at least one, and at least
    two samples left to fit."""
    return min(max(1, math.ceil(WARMUP_SHARE * n)), max(n - 2, 0))


def deciles(values: list[float]) -> list[float]:
    """``values`` at 0 %, 10 %, …, 100 % of the run (nearest sample)."""
    n = len(values)
    return [round(values[round(q * (n - 1) / 10)], 1) for q in range(11)] if n else []


def summarize(rss: list[float], seconds: list[float], start_mb: float, unit: str) -> dict:
    """One phase's figures from the RSS (MB) and seconds after each of its ``unit``s;
    ``start_mb``: RSS before the first."""
    n = len(rss)
    warm = warmup_count(n)
    per = slope(rss[warm:])
    return {
        unit + "s": n,
        "warmup": warm,
        "rss_start_mb": round(start_mb, 1),
        "rss_after_warmup_mb": round(rss[warm - 1], 1) if n else None,
        "rss_end_mb": round(rss[-1], 1) if n else None,
        "rss_peak_mb": round(max(rss), 1) if n else None,
        f"slope_mb_per_{unit}": round(per, 5),
        "growth_after_warmup_mb": round(rss[-1] - rss[warm - 1], 2) if n else None,
        f"median_s_per_{unit}": round(statistics.median(seconds), 3) if seconds else None,
        f"p90_s_per_{unit}": round(float(np.percentile(seconds, 90)), 3) if seconds else None,
        "total_s": round(sum(seconds), 1),
        "limit_mb": LIMIT_MB,
        "pass": bool(math.isfinite(per) and per < LIMIT_MB),
        "rss_deciles_mb": deciles(rss),
        "rss_mb": [round(v, 2) for v in rss],
        "seconds": [round(v, 3) for v in seconds],
    }


class _Sampler:
    """RSS and the seconds since the previous sample, appended at every ``sample()``."""

    def __init__(self) -> None:
        self.start_mb = rss_mb()
        self.rss: list[float] = []
        self.seconds: list[float] = []
        self._t = time.perf_counter()

    def sample(self, *_: Any) -> None:
        now = time.perf_counter()
        self.rss.append(rss_mb())
        self.seconds.append(now - self._t)
        self._t = now


class _SampledBackend:
    """Episodes in this process one at a time (as ``LocalBackend(1)``), sampled after each:
    by then the writer has appended the one before it."""

    def __init__(self, sample: Callable[[], None]) -> None:
        self._sample = sample

    def imap(
        self, fn: Callable[..., Any], tasks: Iterable[tuple], common: tuple = ()
    ) -> Generator[Any, None, None]:
        for task in tasks:
            result = fn(*common, *task)
            self._sample()
            yield result

    def describe(self) -> str:
        return "local, 1 process"

    def shutdown(self) -> None:
        """Nothing to stop."""


def evaluation_phase(trials: int) -> dict:
    """RSS and seconds after each of ``trials`` tiny-budget rollout trials in this process."""
    from ..evaluation.rollout import RolloutConfig, run_rollouts
    from ..models import load_model

    model = load_model()
    for p in model.parameters():
        p.requires_grad_(False)  # as evaluate.py: planners differentiate the poses only
    config = RolloutConfig(trials=trials, **EVALUATION)
    with tempfile.TemporaryDirectory() as tmp:
        sampler = _Sampler()
        run_rollouts(config, model, tmp, "benchmark soak", on_trial=sampler.sample)
    return summarize(sampler.rss, sampler.seconds, sampler.start_mb, "trial")


def datagen_phase(episodes: int) -> dict:
    """RSS and seconds after each of ``episodes`` random-push episodes written in this
    process."""
    from ..data.generate import PushConfig, generate_dataset

    with tempfile.TemporaryDirectory() as tmp:
        sampler = _Sampler()
        stats = generate_dataset(
            os.path.join(tmp, "soak.h5"), 10**9, seed=DATAGEN_SEED, push_cfg=PushConfig(),
            progress=False, max_episodes=episodes, backend=_SampledBackend(sampler.sample),
        )  # fmt: skip
    result = summarize(sampler.rss, sampler.seconds, sampler.start_mb, "episode")
    result["transitions"] = stats["transitions"]
    return result


def run(quick: bool = False) -> dict:
    from ..allocator import keep_freed_memory

    keep_freed_memory()  # as every command runs
    pick = 1 if quick else 0
    result: dict = {"quick": quick, "evaluation_config": EVALUATION, "datagen_seed": DATAGEN_SEED}
    for name, phase in (("evaluation", evaluation_phase), ("datagen", datagen_phase)):
        print(f"  {name}: {SIZES[name][pick]} ...", flush=True)
        result[name] = phase(SIZES[name][pick])
        shown = {k: v for k, v in result[name].items() if k not in ("rss_mb", "seconds")}
        print(f"  {name}: {shown}", flush=True)
    result["pass"] = result["evaluation"]["pass"] and result["datagen"]["pass"]
    result["load_average_1min"] = round(os.getloadavg()[0], 2)
    result["cpu_count"] = os.cpu_count()
    return result


def report_body(result: dict) -> str:
    """One row a phase, then each phase's RSS at every tenth of its run."""
    from ..reports import markdown_table

    rows, curves = [], []
    for name, unit in (("evaluation", "trial"), ("datagen", "episode")):
        r = result[name]
        rows.append([name, f"{r[unit + 's']} {unit}s", r["warmup"], r["rss_start_mb"],
                     r["rss_after_warmup_mb"], r["rss_end_mb"], r["rss_peak_mb"],
                     f"{r[f'slope_mb_per_{unit}']:.4f}", r[f"median_s_per_{unit}"],
                     r["total_s"], "PASS" if r["pass"] else "FAIL"])  # fmt: skip
        curves.append([name, *r["rss_deciles_mb"]])
    headers = ["phase", "run", "warm-up", "RSS start MB", "RSS after warm-up MB",
               "RSS end MB", "RSS peak MB", "slope MB per unit", "median s per unit",
               "total s", f"slope < {LIMIT_MB:g} MB"]  # fmt: skip
    e = result["evaluation_config"]
    note = (f"\nEvaluation: {e['split']}-split {', '.join(e['settings'])} trials, "
            f"NFD-{e['planners'][0].upper()} with {e['planner']['samples']} draws, "
            f"{e['pushes']} pushes a trial, in this process with one env, the store and "
            "report written after every trial (`run_rollouts`). Data generation: random "
            f"pushes, seed {result['datagen_seed']}, one episode at a time into a temporary "
            "file. RSS (VmRSS, 1 MB = 10^6 bytes) after every trial or episode; the slope is "
            "the least-squares fit of RSS against the index after the warm-up (the first "
            f"{WARMUP_SHARE:.0%}); freed memory is kept for reuse, as every command runs. "
            f"Load average {result['load_average_1min']} on {result['cpu_count']} CPUs.\n")  # fmt: skip
    if result["quick"]:  # a few samples fit warm-up growth: only the full sizes judge
        note += "\nA quick run: too few trials for the verdict to mean anything.\n"
    return (
        markdown_table(headers, rows)
        + note
        + "\nRSS (MB) at every tenth of each phase:\n\n"
        + markdown_table(["phase", *(f"{10 * q} %" for q in range(11))], curves)
    )
