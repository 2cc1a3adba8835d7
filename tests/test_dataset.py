"""Random-push datagen and the HDF5 transition dataset, on the real pybullet scene."""

from __future__ import annotations

import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from nfd_taichi.data.dataset import ARRAY_NAMES, TransitionDataset, TransitionWriter
from nfd_taichi.data.generate import (
    PushConfig,
    bezier_points,
    dataset_meta,
    generate_dataset,
    resample_path,
    sample_push,
)
from nfd_taichi.sim.env import EnvConfig, PileEnv

ROOT = Path(__file__).resolve().parents[1]
SMALL = dict(num_objects=6, pile_spread=0.025)
PUSHES = dict(pushes_per_episode=2)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """One uninterrupted 40-transition run (the reference for the resume test)."""
    out = str(tmp_path_factory.mktemp("gen") / "ref.h5")
    stats = generate_dataset(
        out, 40, seed=11, env_cfg=EnvConfig(**SMALL), push_cfg=PushConfig(**PUSHES), progress=False
    )
    return out, stats


def test_dataset_layout_and_consistency(small_run):
    path, stats = small_run
    ds = TransitionDataset(path)
    n = len(ds)
    assert n >= 40 and n == stats["transitions"]
    assert ds.s_t.shape == ds.s_t1.shape == (n, 64, 64) and ds.s_t.dtype == np.float32
    assert ds.x_t.shape == (n, 3) and ds.objects_t.shape == ds.objects_t1.shape == (n, 6, 3)
    assert ds.episode.dtype == np.int64 and ds.step.dtype == np.int32
    assert ds.meta["grid"] == ds.grid.to_dict() and ds.meta["seed"] == 11
    assert ds.meta["pusher"]["waypoint_spacing"] == 0.015
    with h5py.File(path) as f:
        assert f["s_t"].chunks[0] == 32 and f["s_t"].compression == "gzip"
    pushes = ds.pushes()
    assert sum(len(p) for p in pushes) == n
    for rows in pushes:
        np.testing.assert_array_equal(ds.step[rows], np.arange(len(rows)))
        # consecutive transitions of a push chain: s_{t+1} of one is s_t of the next
        np.testing.assert_array_equal(ds.s_t1[rows[:-1]], ds.s_t[rows[1:]])
        np.testing.assert_array_equal(ds.x_t1[rows[:-1]], ds.x_t[rows[1:]])
        np.testing.assert_array_equal(ds.objects_t1[rows[:-1]], ds.objects_t[rows[1:]])
        step_len = np.hypot(*(ds.x_t1[rows] - ds.x_t[rows])[:, :2].T)
        assert np.all(step_len < 0.0155) and np.median(step_len) > 0.014
    # pushes go through the pile: most transitions change the field
    changed = np.abs(ds.s_t1 - ds.s_t).sum(axis=(1, 2)) > 0.5
    assert changed.mean() > 0.3
    # the field mass stays that of 6 cubes (nothing left the workspace); the camera's field
    # of resting cubes reads up to 1.062 of it on some CPUs' physics
    mass = ds.s_t.sum(axis=(1, 2)) * ds.grid.resolution**2 / (6 * 0.01**2)
    assert np.all((mass > 0.6) & (mass < 1.1)), (mass.min(), mass.max())


def test_split_by_episode(small_run):
    ds = TransitionDataset(small_run[0])
    train, val = ds.split_by_episode(0.4, seed=0)
    assert len(np.intersect1d(train, val)) == 0 and len(train) + len(val) == len(ds)
    assert not set(ds.episode[train]) & set(ds.episode[val]) and len(val) > 0
    # determinism: the same seed gives the same split, and the seed does choose it
    np.testing.assert_array_equal(ds.split_by_episode(0.4, seed=0)[1], val)
    assert len({tuple(ds.split_by_episode(0.4, seed=k)[1]) for k in range(10)}) > 1
    sub = ds.pushes(val)
    assert sum(len(p) for p in sub) == len(val) and all(np.isin(p, val).all() for p in sub)
    with pytest.raises(ValueError, match="val_fraction"):
        ds.split_by_episode(1.5)


def test_split_of_the_first_rows_is_the_split_of_a_file_that_ended_there(small_run, tmp_path):
    import h5py

    ds = TransitionDataset(small_run[0])
    ends = np.flatnonzero(np.diff(ds.episode)) + 1  # rows where a new episode starts
    rows = int(ends[len(ends) // 2])
    short = tmp_path / "short.h5"  # the same file cut after that episode
    with h5py.File(small_run[0], "r") as src, h5py.File(short, "w") as dst:
        for key, value in src.attrs.items():
            dst.attrs[key] = value
        for name in src:
            data = src[name][...]
            keep = data[data[:, 1] <= rows] if name == "episodes_done" else data[:rows]
            dst.create_dataset(name, data=keep)
    cut = TransitionDataset(str(short))
    for a, b in zip(
        ds.split_by_episode(0.4, 1, rows=rows), cut.split_by_episode(0.4, 1), strict=True
    ):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(
        ds.split_by_episode(0.4, 1, rows=len(ds))[1], ds.split_by_episode(0.4, 1)[1]
    )
    with pytest.raises(ValueError, match="must end an episode"):
        ds.split_by_episode(0.4, 1, rows=rows + 1)


def test_same_seed_same_bytes(small_run, tmp_path):
    path, _ = small_run
    again = str(tmp_path / "again.h5")
    generate_dataset(
        again,
        40,
        seed=11,
        env_cfg=EnvConfig(**SMALL),
        push_cfg=PushConfig(**PUSHES),
        progress=False,
    )
    assert Path(path).read_bytes() == Path(again).read_bytes()


def test_same_bytes_with_numpys_cpu_specific_loops_off(small_run, tmp_path):
    """numpy picks its loops by CPU (its AVX-512 pow and atan2 round otherwise than libm), and
    a last-bit change in a waypoint diverges the pile: with every loop beyond numpy's baseline
    turned off, as on an older CPU, a run writes the same bytes (on a CPU without such loops
    both runs take the same ones)."""
    from numpy._core._multiarray_umath import __cpu_dispatch__

    path, _ = small_run
    other = tmp_path / "baseline_loops.h5"
    code = (
        "from nfd_taichi.data.generate import PushConfig, generate_dataset\n"
        "from nfd_taichi.sim.env import EnvConfig\n"
        f"generate_dataset({str(other)!r}, 40, seed=11, env_cfg=EnvConfig(**{SMALL!r}),"
        f" push_cfg=PushConfig(**{PUSHES!r}), progress=False)\n"
    )
    env = {**os.environ, "NPY_DISABLE_CPU_FEATURES": " ".join(__cpu_dispatch__)}
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, check=True)
    assert Path(path).read_bytes() == other.read_bytes()


def test_killed_run_resumes_whole(small_run, tmp_path):
    ref_path, _ = small_run
    out = tmp_path / "killed.h5"
    partial = Path(str(out) + ".partial")
    cmd = [sys.executable, str(ROOT / "scripts" / "generate_data.py"), "--out", str(out),
           "--transitions", "40", "--seed", "11", "--num-objects", "6", "--pushes-per-episode",
           "2", "--no-progress"]  # fmt: skip
    proc = subprocess.Popen(cmd + ["--pile-spread", "0.025"], cwd=ROOT)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            if partial.exists():
                try:
                    with h5py.File(partial, "r", libver="latest", swmr=True) as f:
                        done = f["episodes_done"][...]
                except OSError:
                    done = np.zeros((0, 4))
                if len(done) and done[-1, 1] > 0:  # some rows committed
                    break
            time.sleep(0.05)
        assert proc.poll() is None, "the run finished before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert partial.exists() and not out.exists()
    with pytest.raises(ValueError, match="exists"):
        generate_dataset(str(out), 40, seed=11, progress=False)
    stats = generate_dataset(
        str(out), 40, seed=11, resume=True, env_cfg=EnvConfig(**SMALL),
        push_cfg=PushConfig(**PUSHES), progress=False,
    )  # fmt: skip
    assert stats["new_transitions"] < stats["transitions"]  # it did continue, not restart
    a, b = TransitionDataset(str(out)), TransitionDataset(ref_path)
    assert len(a) == len(b)
    for name in ARRAY_NAMES:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_resume_rejects_other_settings(small_run, tmp_path):
    out = str(tmp_path / "x.h5")
    shutil.copy(small_run[0], out)
    with pytest.raises(ValueError, match="different settings"):
        generate_dataset(out, 80, seed=12, resume=True, env_cfg=EnvConfig(**SMALL),
                         push_cfg=PushConfig(**PUSHES), progress=False)  # fmt: skip


def test_truncated_file_raises(small_run, tmp_path):
    data = Path(small_run[0]).read_bytes()
    cut = tmp_path / "cut.h5"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="cut.h5"):
        TransitionDataset(str(cut))
    garbage = tmp_path / "garbage.h5"
    garbage.write_bytes(b"not hdf5 at all" * 100)
    with pytest.raises(ValueError):
        TransitionDataset(str(garbage))


def test_rows_past_last_episode_raise(small_run, tmp_path):
    out = tmp_path / "extra.h5"
    shutil.copy(small_run[0], out)
    with h5py.File(out, "r+") as f:
        f["s_t"].resize(f["s_t"].shape[0] - 1, axis=0)
    with pytest.raises(ValueError, match="different lengths"):
        TransitionDataset(str(out))
    with h5py.File(out, "r+") as f:
        for name in ARRAY_NAMES:
            f[name].resize(f["s_t"].shape[0], axis=0)
    with pytest.raises(ValueError, match="truncated"):
        TransitionDataset(str(out))


def test_writer_rejects_bad_shapes(tmp_path):
    meta = dataset_meta(EnvConfig(**SMALL), PushConfig(**PUSHES), seed=0)
    w = TransitionWriter(str(tmp_path / "w.h5"), meta)
    arrays = {name: np.zeros((2, 64, 64)) for name in ARRAY_NAMES}
    with pytest.raises(ValueError, match="x_t"):
        w.append_episode(0, arrays, 1, 0)
    w.close()


def test_bad_generate_arguments(tmp_path):
    with pytest.raises(ValueError, match="transitions"):
        generate_dataset(str(tmp_path / "a.h5"), 0)
    with pytest.raises(ValueError, match="workers"):
        generate_dataset(str(tmp_path / "a.h5"), 10, workers=0)


def test_push_sampler_starts_clear_and_crosses_pile():
    cfg, pcfg = EnvConfig(), PushConfig()
    rng = np.random.default_rng(0)
    pile = np.array([0.5, 0.0]) + rng.uniform(-0.03, 0.03, (30, 2))
    hits = 0
    for _ in range(100):
        w = sample_push(rng, pile, cfg, pcfg)
        assert w is not None and len(w) >= 3
        assert cfg.grid.contains(w[:, :2], margin=cfg.pusher_length / 2).all()
        steps = np.hypot(*np.diff(w[:, :2], axis=0).T)
        np.testing.assert_allclose(steps, pcfg.waypoint_spacing, rtol=0.05)
        # nothing under the blade where it is lowered
        d = np.array([np.cos(w[0, 2]), np.sin(w[0, 2])])
        rel = pile - w[0, :2]
        u, v = rel @ np.array([-d[1], d[0]]), rel @ d
        assert not np.any((np.abs(u) <= 0.025 + 0.01) & (np.abs(v) <= 0.005 + 0.01))
        # the blade's swept band comes within reach of some object
        dist = np.min(np.hypot(*(w[:, None, :2] - pile[None]).transpose(2, 0, 1)), axis=0)
        hits += dist.min() < 0.02
    assert hits > 80


def test_bezier_and_resample_references():
    control = np.array([[0.0, 0.0], [0.1, 0.1], [0.2, -0.1], [0.3, 0.0]])
    # de Casteljau at u = 0.3 as the reference
    u = 0.3
    pts = control.copy()
    for _ in range(3):
        pts = (1 - u) * pts[:-1] + u * pts[1:]
    np.testing.assert_allclose(bezier_points(control, 11)[3], pts[0], atol=1e-12)
    line = resample_path(np.array([[0.0, 0.0], [0.1, 0.1]]), 0.015)
    np.testing.assert_allclose(line[:, 2], np.pi / 4)
    np.testing.assert_allclose(np.hypot(*np.diff(line[:, :2], axis=0).T), 0.015, atol=1e-12)


def _angle_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(np.angle(np.exp(1j * (a - b))))


@pytest.mark.parametrize("direction", [(0.1, 0.03), (-0.05, 0.12), (0.02, -0.11), (-0.1, -0.02)])
def test_resampled_pushes_face_their_motion(direction):
    # directions off the diagonals: atan2(dx, dy) would differ from atan2(dy, dx)
    dx, dy = direction
    line = resample_path(np.array([[0.4, 0.0], [0.4 + dx, dy]]), 0.015)
    np.testing.assert_allclose(line[:, 2], math.atan2(dy, dx), atol=1e-12)
    control = np.array([[0.0, 0.0], [dx, 0.0], [dx, dy], [2 * dx, dy]])
    curve = resample_path(bezier_points(control, 512), 0.01)
    # the Bezier tangent at each resampled point, from the nearest curve parameter
    u = np.linspace(0, 1, 512)
    dense = bezier_points(control, 512)
    k = np.argmin(np.hypot(*(curve[:, None, :2] - dense[None]).transpose(2, 0, 1)), axis=1)
    uu = u[k][:, None]
    tangent = (
        3 * (1 - uu) ** 2 * (control[1] - control[0])
        + 6 * (1 - uu) * uu * (control[2] - control[1])
        + 3 * uu**2 * (control[3] - control[2])
    )
    ref = np.arctan2(tangent[:, 1], tangent[:, 0])
    assert _angle_error(curve[:, 2], ref).max() < 0.02
    assert _angle_error(curve[:, 2], curve[0, 2]).max() > 0.15  # the yaw turns on the curve


def test_sampled_and_generated_pushes_face_their_motion(small_run):
    cfg, pcfg = EnvConfig(), PushConfig()
    rng = np.random.default_rng(1)
    pile = np.array([0.5, 0.0]) + rng.uniform(-0.03, 0.03, (30, 2))
    yaws = []
    for _ in range(40):
        w = sample_push(rng, pile, cfg, pcfg)
        d = np.diff(w[:, :2], axis=0)
        # each step's direction against the mean yaw of its two ends
        mid = np.angle(np.exp(1j * w[:-1, 2]) + np.exp(1j * w[1:, 2]))
        assert _angle_error(np.arctan2(d[:, 1], d[:, 0]), mid).max() < 0.05
        yaws.append(w[0, 2])
    assert np.ptp(yaws) > 5.0  # every heading occurs, not only the diagonals
    # the recorded transitions: the reached blade poses of each step, from the simulation
    ds = TransitionDataset(small_run[0])
    d = ds.x_t1[:, :2] - ds.x_t[:, :2]
    mid = np.angle(np.exp(1j * ds.x_t[:, 2]) + np.exp(1j * ds.x_t1[:, 2]))
    err = _angle_error(np.arctan2(d[:, 1], d[:, 0]), mid)
    assert np.median(err) < 0.02 and np.quantile(err, 0.95) < 0.1
    assert np.ptp(ds.x_t[:, 2]) > 2.0


class Crash(Exception):
    pass


def _tiny_meta() -> dict:
    from nfd_taichi import Grid

    env = EnvConfig(grid=Grid(size=0.2, n=16), num_objects=2)
    return dataset_meta(env, PushConfig(), seed=0)


def _tiny_episode(rows: int, value: float) -> dict:
    return {
        "s_t": np.full((rows, 16, 16), value),
        "s_t1": np.full((rows, 16, 16), value),
        "x_t": np.full((rows, 3), value),
        "x_t1": np.full((rows, 3), value),
        "episode": np.zeros(rows),
        "push": np.zeros(rows),
        "step": np.arange(rows),
        "objects_t": np.zeros((rows, 2, 3)),
        "objects_t1": np.zeros((rows, 2, 3)),
    }


def test_writer_failing_half_way_keeps_the_previous_file(tmp_path, disk_full):
    path = tmp_path / "d.h5"
    w = TransitionWriter(str(path), _tiny_meta())
    w.append_episode(0, _tiny_episode(3, 0.25), 1, 0)
    w.finish({"transitions": 3})
    before = path.read_bytes()
    with pytest.raises((OSError, RuntimeError)), disk_full(2000):
        TransitionWriter(str(path), _tiny_meta())  # a new file over the old one
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["d.h5"]  # no temp file left
    ds = TransitionDataset(str(path))
    assert len(ds) == 3 and float(ds.s_t.mean()) == 0.25
    # resuming rebuilds the file through a temp copy: a failure there keeps the old one too
    with pytest.raises((OSError, RuntimeError)), disk_full(2000):
        TransitionWriter(str(path), _tiny_meta(), resume=True)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["d.h5"]


def test_run_failing_at_the_finish_leaves_a_partial_file_that_resumes(
    small_run, tmp_path, monkeypatch
):
    out = tmp_path / "f.h5"
    kw = dict(env_cfg=EnvConfig(**SMALL), push_cfg=PushConfig(**PUSHES), progress=False)

    def crash(self, stats):
        self.close()
        raise Crash

    with monkeypatch.context() as m:
        m.setattr(TransitionWriter, "finish", crash)
        with pytest.raises(Crash):
            generate_dataset(str(out), 40, seed=11, **kw)
    assert not out.exists() and Path(str(out) + ".partial").exists()
    stats = generate_dataset(str(out), 40, seed=11, resume=True, **kw)
    assert stats["new_transitions"] == 0  # every row was kept
    a, b = TransitionDataset(str(out)), TransitionDataset(small_run[0])
    assert a.stats == b.stats
    for name in ARRAY_NAMES:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


@pytest.mark.parametrize("name, value", [("s_t", np.nan), ("x_t1", np.inf), ("s_t1", -np.inf)])
def test_nan_rows_raise_on_read(small_run, tmp_path, name, value):
    from nfd_taichi.training.data import load_transitions

    out = tmp_path / "nan.h5"
    shutil.copy(small_run[0], out)
    with h5py.File(out, "r+") as f:
        row = f[name][5]
        row.flat[0] = value
        f[name][5] = row
    ds = TransitionDataset(str(out))  # the file itself is whole
    with pytest.raises(ValueError, match=rf"{name} has NaN or inf in 1 rows \(first \[5\]\)"):
        ds[name]
    with pytest.raises(ValueError, match="NaN or inf"):
        load_transitions(ds, np.arange(len(ds)))


def test_physics_blow_up_mid_push_is_dropped_and_counted(monkeypatch):
    from nfd_taichi.data.generate import generate_episode
    from nfd_taichi.sim.env import PileEnv

    real_step = PileEnv.step
    calls = []

    def step_with_blow_up(self, waypoints):
        calls.append(len(waypoints))
        if len(calls) == 2:  # a NaN velocity: the solver spreads it through the real world
            self.client.resetBaseVelocity(self.bodies.objects[0], [float("nan"), 0, 0], [0, 0, 0])
        return real_step(self, waypoints)

    monkeypatch.setattr(PileEnv, "step", step_with_blow_up)
    env_cfg, push_cfg = EnvConfig(**SMALL), PushConfig(pushes_per_episode=3)
    res = generate_episode(0, 5, env_cfg, push_cfg)
    assert len(calls) == 2  # the episode ends at the fault
    assert res.pushes_kept == 1 and res.faults == {"nan": 1}
    assert res.transitions == calls[0] - 1  # only the first push's rows are kept
    assert set(res.arrays["push"]) == {0}
    for name, a in res.arrays.items():
        assert np.isfinite(a).all(), name


def test_endgame_pushes_are_aimed_from_behind_a_straggler_at_the_pile():
    cfg, pcfg = EnvConfig(), PushConfig(endgame=True, curved_fraction=0.0)  # straight: one heading
    rng = np.random.default_rng(1)
    pile = np.array([0.45, 0.02])
    straggler = pile + np.array([0.1, 0.05])
    objects = np.concatenate([pile + rng.uniform(-0.02, 0.02, (20, 2)), straggler[None]])
    for _ in range(30):
        w = sample_push(rng, objects, cfg, pcfg, straggler[None], pile)
        assert w is not None
        heading = np.array([np.cos(w[0, 2]), np.sin(w[0, 2])])
        to_pile = (pile - straggler) / np.linalg.norm(pile - straggler)
        assert heading @ to_pile >= np.cos(pcfg.aim_spread) - 1e-6
        # it starts behind the straggler, on the side away from the pile
        assert (straggler - w[0, :2]) @ to_pile > 0
        assert np.hypot(*(w[:, :2] - straggler).T).min() < 0.02  # and sweeps through it


def test_endgame_scenes_hold_stragglers_pushed_to_the_pile(tmp_path):
    out = str(tmp_path / "endgame.h5")
    env_cfg = EnvConfig(num_objects=12, pile_spread=0.025)
    pcfg = PushConfig(pushes_per_episode=2, endgame=True, stragglers=(2, 3))
    generate_dataset(out, 20, seed=3, env_cfg=env_cfg, push_cfg=pcfg, progress=False)
    ds = TransitionDataset(out)
    assert ds.meta["pushes"]["endgame"] is True
    assert "endgame" not in dataset_meta(EnvConfig(), PushConfig(), 0)["pushes"]  # old files resume
    first = np.flatnonzero(ds.step == 0)
    for row in first:
        xy = ds.objects_t[row][:, :2]
        centre = np.median(xy, axis=0)
        apart = np.hypot(*(xy - centre).T) > pcfg.straggler_distance[0] - 0.02
        assert 1 <= apart.sum() <= 3 + 1  # a few objects lie apart from the pile


def test_drawn_physics_vary_by_episode_and_ride_on_every_row(tmp_path):
    from nfd_taichi.data.generate import episode_rng
    from nfd_taichi.data.physics import PHYSICS_COLUMNS, KindRange, PhysicsRanges
    from nfd_taichi.training.data import load_transitions

    ranges = PhysicsRanges(
        kinds={"cubes": KindRange(1.0, (4, 8), (0.006, 0.015)),
               "beans": KindRange(1.0, (10, 16), (0.006, 0.01))},
    )  # fmt: skip
    base = EnvConfig(pile_spread=0.025)
    draws = [ranges.draw(episode_rng(5, e), base) for e in range(12)]
    assert draws == [ranges.draw(episode_rng(5, e), base) for e in range(12)]  # seeded alone
    assert {d.objects for d in draws} == {"cubes", "beans"}
    assert any(d.size_range for d in draws) and not all(d.size_range for d in draws)
    for d in draws:
        assert 0.1 <= d.friction <= 1.0 and d.pusher_length == base.pusher_length
        assert ranges.kinds[d.objects].count[0] <= d.num_objects <= ranges.kinds[d.objects].count[1]
    out = str(tmp_path / "drawn.h5")
    generate_dataset(out, 25, seed=5, env_cfg=base, push_cfg=PushConfig(pushes_per_episode=1),
                     progress=False, ranges=ranges)  # fmt: skip
    generate_dataset(out, 40, seed=5, env_cfg=base, push_cfg=PushConfig(pushes_per_episode=1),
                     progress=False, ranges=ranges, resume=True)  # its meta survives the file
    ds = TransitionDataset(out)
    assert ds.meta["physics"]["columns"] == list(PHYSICS_COLUMNS)
    assert ds.objects_t.shape[1] == 0 and not ds.records_objects
    phys = ds.physics
    assert phys.shape == (len(ds), len(PHYSICS_COLUMNS))
    for e in np.unique(ds.episode):  # one scene an episode: the draw of its own seed
        rows = phys[ds.episode == e]
        assert (rows == rows[0]).all()
        d = draws[e]
        np.testing.assert_allclose(rows[0, :3], [d.friction, math.log10(d.mass / 0.01 * (
            {"cubes": 0.01, "beans": 0.008}[d.objects] / d.object_size) ** 3), d.num_objects],
            rtol=1e-5, atol=1e-6)  # fmt: skip
    assert len(np.unique(phys[:, 0])) > 1
    with pytest.raises(ValueError, match="records no object poses"):
        load_transitions(ds, np.arange(4), objects=True)
    assert load_transitions(ds, np.arange(4)).s_t.shape[0] == 4  # a field model trains on it


def test_obstacle_episodes_record_the_mask_and_keep_the_blade_off_it(tmp_path):
    from nfd_taichi.data.generate import blade_hits
    from nfd_taichi.scene import obstacle_mask

    out = str(tmp_path / "walls.h5")
    env_cfg = EnvConfig(num_objects=10, pile_spread=0.025)
    pcfg = PushConfig(pushes_per_episode=2, obstacle_fraction=1.0)
    generate_dataset(out, 30, seed=7, env_cfg=env_cfg, push_cfg=pcfg, progress=False)
    ds = TransitionDataset(out)
    assert ds.meta["pushes"]["obstacle_fraction"] == 1.0
    assert "obstacle_fraction" not in dataset_meta(EnvConfig(), PushConfig(), 0)["pushes"]
    mask = ds.obstacle
    assert mask.shape == (len(ds), *ds.grid.shape) and mask.dtype == np.uint8
    for e in np.unique(ds.episode):
        rows = np.flatnonzero(ds.episode == e)
        assert mask[rows].any() and (mask[rows] == mask[rows[0]]).all()  # one obstacle a scene
        walls = mask[rows[0]].astype(bool)
        assert not (ds.s_t[rows][:, walls] > 0.5).any()  # no cube stands in it
        assert not blade_hits(ds.x_t[rows].astype(np.float64), walls, env_cfg)
    # the blade test against a mask drawn from the scene's own rule
    grid = env_cfg.grid
    wall = obstacle_mask([{"shape": "box", "center": (0.5, 0.0), "half_size": (0.02, 0.02)}], grid)
    assert blade_hits(np.array([[0.5, 0.0, 0.0]]), wall, env_cfg)
    assert not blade_hits(np.array([[0.5, 0.08, 0.0]]), wall, env_cfg)


def test_the_scene_physics_of_the_command_line_are_the_files(tmp_path):
    from nfd_taichi.cli import generate

    common = ["--transitions", "4", "--pushes-per-episode", "4", "--num-objects", "12",
              "--pile-spread", "0.02", "--no-progress"]  # fmt: skip
    base, slick = str(tmp_path / "base.h5"), str(tmp_path / "slick.h5")
    assert generate.main(["--out", base, *common]) == 0
    argv = ["--out", slick, *common, "--friction", "0.2", "--mass", "0.002",
            "--size-range", "0.008-0.012"]  # fmt: skip
    assert generate.main(argv) == 0
    a, b = TransitionDataset(base), TransitionDataset(slick)
    objects = b.meta["objects"]
    assert (objects["friction"], objects["mass"], objects["size_range"]) == (0.2, 0.002, [0.008, 0.012])
    assert a.meta["objects"]["friction"] == EnvConfig().friction
    # same seed, same pushes drawn: the fields differ only by the physics
    assert not np.array_equal(a.s_t[:], b.s_t[:])


def test_a_push_faults_where_an_object_crosses_a_side_not_where_one_lay_outside():
    from nfd_taichi.data.generate import push_fault

    env = PileEnv(EnvConfig(num_objects=2))
    g = env.grid
    y = g.center[1]
    quat = [0.0, 0.0, 0.0, 1.0]
    # one cube beyond the +x side from the start, one inside near it
    states = [[g.x_max + 0.05, y + 0.1, 0.005, *quat], [g.x_max - 0.03, y, 0.005, *quat]]
    yaw = np.pi / 2  # the blade faces +x
    try:
        env.reset(options={"object_states": states})
        aside = np.array([[g.x_min + 0.05, y, yaw], [g.x_min + 0.10, y, yaw]])
        _, _, _, _, info = env.step(aside)
        assert push_fault(info, aside, env, PushConfig()) is None  # the outside one never moved in
        across = np.array([[g.x_max - 0.09, y, yaw], [g.x_max - 0.006, y, yaw]])
        _, _, _, _, info = env.step(across)
        assert env.object_poses()[1, 0] > g.x_max  # pushed over the side
        assert push_fault(info, across, env, PushConfig()) == "left_workspace"
    finally:
        env.close()
