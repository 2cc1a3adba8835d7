"""The Ray backend against the local one: the same bytes and records for the same seeds,
resumes across backends, a killed worker retried. One local Ray (2 CPUs) for the module."""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from nfd_taichi.data.dataset import ARRAY_NAMES, TransitionDataset
from nfd_taichi.data.generate import PushConfig, generate_dataset
from nfd_taichi.distributed import LocalBackend, RayBackend
from nfd_taichi.sim.env import EnvConfig

SMALL = dict(num_objects=6, pile_spread=0.025)
GEN = dict(seed=11, push_cfg=PushConfig(pushes_per_episode=2), progress=False)
TRANSITIONS = 30
# wall-clock fields of a rollout record, which differ between any two runs
TIMING_FIELDS = ("planning_time",)  # per push


def _generate(out: Path, **kw) -> dict:
    return generate_dataset(str(out), TRANSITIONS, env_cfg=EnvConfig(**SMALL), **GEN, **kw)


def _arrays_equal(a: str, b: str) -> None:
    x, y = TransitionDataset(a), TransitionDataset(b)
    assert len(x) == len(y) and x.meta == y.meta
    for name in ARRAY_NAMES:
        np.testing.assert_array_equal(x[name], y[name], err_msg=name)
    with h5py.File(a) as f, h5py.File(b) as g:
        np.testing.assert_array_equal(f["episodes_done"][...], g["episodes_done"][...])


@pytest.fixture(scope="module")
def local_reference(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("local") / "ref.h5"
    _generate(out)
    return out


@pytest.fixture(scope="module")
def ray_session():
    ray = pytest.importorskip("ray")
    cloudpickle = pytest.importorskip("ray.cloudpickle")
    # the helpers below run in Ray's workers, which cannot import this test module
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def _sleep_then(seconds: float, value: int) -> int:
    time.sleep(seconds)
    return value


def _die_once(marker_dir: str, fn, episode: int, *args):
    """``fn(episode, *args)``, but episode 1's first attempt kills its own worker process."""
    marker = Path(marker_dir) / f"episode{episode}"
    if episode == 1 and not marker.exists():
        marker.write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)
    return fn(episode, *args)


class KillingRayBackend(RayBackend):
    """Runs every task through ``_die_once``."""

    def __init__(self, marker_dir: Path, **kw) -> None:
        super().__init__(**kw)
        self.marker_dir = str(marker_dir)

    def imap(self, fn, tasks, common=()):
        return super().imap(_die_once, tasks, common=(self.marker_dir, fn, *common))


@pytest.mark.ray
def test_results_come_back_in_task_order(ray_session):
    backend = RayBackend(workers=2)
    tasks = [(0.6, 0), (0.0, 1), (0.0, 2), (0.2, 3)]  # the first finishes last
    assert list(backend.imap(_sleep_then, tasks)) == [0, 1, 2, 3]
    assert list(LocalBackend().imap(_sleep_then, tasks)) == [0, 1, 2, 3]
    it = backend.imap(_sleep_then, [(0.0, k) for k in range(50)])
    assert next(it) == 0
    it.close()  # cancels the rest without waiting for them
    backend.shutdown()
    assert ray_session.is_initialized()  # a session the backend did not start keeps running


@pytest.mark.ray
def test_ray_generation_writes_the_local_bytes_and_resumes_across_backends(
    ray_session, local_reference, tmp_path
):
    out = tmp_path / "ray.h5"
    stats = _generate(out, backend=RayBackend(workers=2))
    assert stats["transitions"] >= TRANSITIONS
    assert out.read_bytes() == local_reference.read_bytes()
    # local first, Ray continues; and the other way round
    for first, then, name in [
        (LocalBackend(), RayBackend(workers=2), "local_then_ray.h5"),
        (RayBackend(workers=1), LocalBackend(), "ray_then_local.h5"),
    ]:
        path = tmp_path / name
        part = _generate(path, backend=first, max_episodes=1)
        assert part["episodes"] == 1 and part["transitions"] < TRANSITIONS
        rest = _generate(path, backend=then, resume=True)
        assert rest["new_transitions"] == rest["transitions"] - part["transitions"] > 0
        _arrays_equal(str(path), str(local_reference))


@pytest.mark.ray
def test_a_killed_worker_is_retried_and_every_episode_is_written_once(
    ray_session, local_reference, tmp_path
):
    out = tmp_path / "killed.h5"
    backend = KillingRayBackend(tmp_path, workers=2, max_retries=2)
    _generate(out, backend=backend)
    killed = tmp_path / "episode1"
    assert killed.exists(), "no worker was killed"
    with h5py.File(out) as f:
        episodes = f["episodes_done"][:, 0]
    np.testing.assert_array_equal(episodes, np.arange(len(episodes)))  # each once, in order
    assert len(episodes) > 1
    assert out.read_bytes() == local_reference.read_bytes()


def _without_timing(record: dict) -> dict:
    record = json.loads(json.dumps(record))
    for push in record["pushes"]:
        for name in TIMING_FIELDS:
            push.pop(name)
    return record


@pytest.mark.ray
def test_ray_rollouts_equal_the_local_records_and_resume_across_backends(ray_session, tmp_path):
    from nfd_taichi.cli import evaluate

    argv = ["rollout", "--split", "dev", "--trials", "2", "--settings", "gather", "--planners"]
    argv += ["opt", "--pushes", "1", "--num-objects", "6", "--samples", "4", "--refine", "1"]
    argv += ["--iters", "1", "--short-points", "0"]
    local, mixed = tmp_path / "local", tmp_path / "mixed"
    assert evaluate.main([*argv, "--out", str(local)]) == 0
    # trial 1 locally, then the whole run on Ray: only trial 0 is left to it
    assert evaluate.main([*argv, "--first-trial", "1", "--out", str(mixed)]) == 0
    assert evaluate.main([*argv, "--ray", "--workers", "2", "--out", str(mixed)]) == 0
    ref = {r["key"]: r for r in map(json.loads, (local / "trials.jsonl").open())}
    got = [json.loads(line) for line in (mixed / "trials.jsonl").open()]
    assert [r["trial"] for r in got] == [1, 0] and len(ref) == 2
    for rec in got:
        assert _without_timing(rec) == _without_timing(ref[rec["key"]])
    assert all(p["planning_time"] > 0 for r in got for p in r["pushes"])
    assert ray_session.is_initialized()


def test_backend_options_without_ray_exit_2(tmp_path, capsys):
    from nfd_taichi.cli import evaluate, generate

    out = tmp_path / "d.h5"
    assert generate.main(["--out", str(out), "--transitions", "5", "--address", "auto"]) == 2
    assert "--address needs --ray" in capsys.readouterr().err
    assert evaluate.main(["rollout", "--out", str(tmp_path / "r"), "--address", "auto"]) == 2
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="workers"):
        RayBackend(workers=0)
    with pytest.raises(ValueError, match="num_cpus"):
        RayBackend(address="auto", num_cpus=2)


def _die_in_trial_once(marker_dir: str, fn, config, model, trial, *args):
    """``fn(config, model, trial, *args)``, but trial 1's first attempt kills its worker."""
    marker = Path(marker_dir) / f"trial{trial.trial}"
    if trial.trial == 1 and not marker.exists():
        marker.write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)
    return fn(config, model, trial, *args)


class TrialKillingRayBackend(RayBackend):
    """Runs every rollout trial through ``_die_in_trial_once``."""

    def __init__(self, marker_dir: Path, **kw) -> None:
        super().__init__(**kw)
        self.marker_dir = str(marker_dir)

    def imap(self, fn, tasks, common=()):
        return super().imap(_die_in_trial_once, tasks, common=(self.marker_dir, fn, *common))


@pytest.mark.ray
def test_a_worker_killed_in_an_evaluation_gives_the_records_of_an_unbroken_run(
    ray_session, model, tmp_path
):
    from nfd_taichi.evaluation.rollout import RolloutConfig, run_rollouts

    config = RolloutConfig(settings=("gather",), planners=("rs",), split="dev", trials=3,
                           pushes=1, planner={"samples": 4, "refine": 1, "iters": 0,
                                              "short_points": 0},
                           scene={"num_objects": 6})  # fmt: skip
    unbroken = run_rollouts(config, model, tmp_path / "unbroken", "cmd")
    backend = TrialKillingRayBackend(tmp_path, workers=2, max_retries=2)
    killed = run_rollouts(config, model, tmp_path / "killed", "cmd", backend=backend)
    assert (tmp_path / "trial1").exists(), "no worker was killed"
    assert [r["trial"] for r in killed] == [0, 1, 2]  # each trial once, in order
    assert [_without_timing(r) for r in killed] == [_without_timing(r) for r in unbroken]
    lines = (tmp_path / "killed" / "trials.jsonl").read_text().splitlines()
    assert [json.loads(line)["trial"] for line in lines] == [0, 1, 2]
