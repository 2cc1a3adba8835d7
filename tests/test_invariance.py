"""Symmetries a user relies on: the dataset's D4 augmentation turns fields and poses as one
(across the ±π seam of the yaw), the pybullet scene is D4-symmetric about the workspace
centre, every backend and worker count writes the same bytes and records, and a summary over
sources sharing trial keys keeps every distinct record."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from nfd_taichi import Grid
from nfd_taichi.fields.rasterize import render_pusher
from nfd_taichi.sim.env import EnvConfig, PileEnv, wrap_angle
from nfd_taichi.training.augment import d4_fields, d4_fields_each, d4_poses, d4_poses_each

GRID = Grid()
CUBE = 0.01


def point_map(k: int, grid: Grid) -> np.ndarray:
    """The 2×2 matrix ``A`` that symmetry ``k`` applies to offsets from the grid centre, read
    off ``d4_fields`` itself: the transformed coordinate images say, at every pixel, which
    world point landed there (``A⁻¹`` of that pixel's offset)."""
    X, Y = grid.pixel_centers(torch.float64)
    c = np.asarray(grid.center)
    dst = np.stack([X.numpy().ravel(), Y.numpy().ravel()], 1) - c
    src = np.stack([d4_fields(X, k).numpy().ravel(), d4_fields(Y, k).numpy().ravel()], 1) - c
    inverse, *_ = np.linalg.lstsq(dst, src, rcond=None)  # src = dst @ inverse
    a = np.linalg.inv(inverse.T)
    np.testing.assert_allclose(a, a.round(), atol=1e-9)  # a signed permutation
    return a.round()


def seam_push(n: int = 9) -> torch.Tensor:
    """A turning push heading along −x whose yaw runs from 165° to 200° across ±π (wrapped
    into [−π, π) as the planners give it), with poses at exactly ±π as well."""
    t = torch.linspace(0, 1, n, dtype=torch.float64)
    yaw = torch.from_numpy(wrap_angle(np.radians(165.0 + 35.0 * t.numpy())))
    push = torch.stack([0.57 - 0.14 * t, -0.02 + 0.04 * t, yaw], 1)
    exact = torch.tensor([[0.45, 0.1, math.pi], [0.55, -0.1, -math.pi]], dtype=torch.float64)
    return torch.cat([push, exact])


def env_interpolation(push: torch.Tensor, steps: int = 4) -> torch.Tensor:
    """The poses ``PileEnv.step`` drives the blade through between consecutive waypoints
    (the yaw turns the short way, ``wrap_angle``)."""
    out = [push[:1]]
    for a, b in zip(push[:-1], push[1:], strict=True):
        dyaw = float(wrap_angle(float(b[2] - a[2])))
        for s in range(1, steps + 1):
            t = s / steps
            xy = a[:2] + (b[:2] - a[:2]) * t
            yaw = torch.tensor([float(wrap_angle(float(a[2]) + dyaw * t))], dtype=push.dtype)
            out.append(torch.cat([xy, yaw])[None])
    return torch.cat(out)


# ---- the dataset's augmentation -----------------------------------------------------------


@pytest.mark.parametrize("k", range(8))
def test_a_turned_push_across_the_seam_has_the_turned_heading_and_fields(k):
    push = seam_push()
    a = point_map(k, GRID)
    c = torch.tensor(GRID.center, dtype=torch.float64)
    got = d4_poses(push, k, GRID)
    # direct construction: the centres mapped by A, the heading the mapped push direction
    # (the blade's render cannot tell yaw from yaw + π; the direction it pushes can)
    xy = c + (push[:, :2] - c) @ torch.from_numpy(a).T
    heading = push[:, 2]
    mapped = torch.stack([torch.cos(heading), torch.sin(heading)], 1) @ torch.from_numpy(a).T
    want_yaw = torch.atan2(mapped[:, 1], mapped[:, 0])
    torch.testing.assert_close(got[:, :2], xy, atol=1e-12, rtol=0)
    assert (
        torch.remainder(got[:, 2] - want_yaw + math.pi, 2 * math.pi).sub(math.pi).abs().max()
        < 1e-12
    )
    assert got[:, 2].min() >= -math.pi and got[:, 2].max() < math.pi
    # each waypoint, and the poses the env drives through between them, render turned
    for poses in (push, env_interpolation(push)):
        turned = d4_fields(render_pusher(poses, GRID), k)
        torch.testing.assert_close(render_pusher(d4_poses(poses, k, GRID), GRID), turned,
                                   atol=1e-9, rtol=0)  # fmt: skip
    # the turned push turns by the same angle (a mirror: the opposite way) between waypoints
    turn = wrap_angle(np.diff(push[:9, 2].numpy()))
    turned_turn = wrap_angle(np.diff(got[:9, 2].numpy()))
    np.testing.assert_allclose(turned_turn, np.sign(np.linalg.det(a)) * turn, atol=1e-12)
    assert np.abs(turn).max() < 0.1  # a short turn each step, across the seam too


def test_a_batch_of_pushes_each_under_its_own_symmetry_stays_a_push():
    push = seam_push().float()
    ks = torch.arange(8).repeat_interleave(2)[: len(push)]
    poses = push[: len(ks)]
    fields = render_pusher(poses, GRID)
    turned = d4_fields_each(fields[:, None], ks)[:, 0]  # any leading dims
    poses_t = d4_poses_each(poses, ks, GRID)
    torch.testing.assert_close(render_pusher(poses_t, GRID), turned, atol=1e-5, rtol=0)
    for b, k in enumerate(ks.tolist()):
        torch.testing.assert_close(poses_t[b], d4_poses(poses[b], k, GRID))


# ---- the simulator ------------------------------------------------------------------------

# pybullet's friction directions follow the world's x and y axes (measured: a scene turned by
# 45° ends several millimetres further from its turned image than one turned by 90°), so the
# scene is symmetric under the square's eight symmetries about the table's centre; cubes that
# collide with each other still diverge by contact order and rounding. Measured over these
# 6 scenes × 7 symmetries × 5 cubes (each pushed up to 11 cm): mean error 1.1 mm, largest
# 6.4 mm. Measured breaks, with this push on other such scenes: a blade whose yaw turns the
# long way across ±π, 40 mm mean; a flipped y axis, 70 mm; a 3° yaw offset, 4.2 mm; a 2 mm
# offset along x, 4.1 mm.
SIM_MEAN_TOLERANCE = 0.0025  # m: about twice the measured mean error
SIM_MAX_TOLERANCE = CUBE  # m: no cube ends a cube's width from its mirror image


def flat_states(poses: np.ndarray) -> np.ndarray:
    """``[K, 7]`` states of cubes resting flat at planar poses ``[K, 3]``."""
    yaw = poses[:, 2]
    q = np.stack([0 * yaw, 0 * yaw, np.sin(yaw / 2), np.cos(yaw / 2)], 1)
    return np.concatenate([poses[:, :2], np.full((len(poses), 1), CUBE / 2), q], 1)


def sim_scenes(count: int, cubes: int = 5) -> list[np.ndarray]:
    """Cube poses ``[K, 3]`` in the path of ``seam_push``, at least 1.5 cm apart."""
    rng = np.random.default_rng(6)
    out = []
    while len(out) < count:
        xy = np.stack([rng.uniform(0.45, 0.53, cubes), rng.uniform(-0.02, 0.03, cubes)], 1)
        gaps = np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1)) + np.eye(cubes)
        if gaps.min() > 0.015:
            out.append(np.concatenate([xy, rng.uniform(-np.pi, np.pi, (cubes, 1))], 1))
    return out


def _turn(poses: np.ndarray, k: int) -> np.ndarray:
    return d4_poses(torch.from_numpy(poses), k, GRID).numpy()


@pytest.fixture(scope="module")
def sim_env():
    env = PileEnv(EnvConfig(num_objects=5))
    yield env
    env.close()


def field_moments(field: np.ndarray) -> np.ndarray:
    """Mass (pixels) and centroid (m) of a field ``[H, W]``."""
    X, Y = (t.numpy() for t in GRID.pixel_centers(torch.float64))
    mass = field.sum(dtype=np.float64)
    return np.array([mass, (field * X).sum() / mass, (field * Y).sum() / mass])


def test_a_turned_or_mirrored_scene_and_push_end_turned_or_mirrored(sim_env):
    push = seam_push()[:9].numpy()

    def run(objects: np.ndarray, waypoints: np.ndarray):
        obs, _ = sim_env.reset(options={"object_states": flat_states(objects)})
        obs1, _, _, _, info = sim_env.step(waypoints)
        return obs, obs1, info["object_poses"][:, :2]

    errors = []
    for objects in sim_scenes(6):
        obs, obs1, end = run(objects, push)
        assert np.hypot(*(end - objects[:, :2]).T).max() > 0.05  # the push moved cubes
        for k in range(1, 8):
            obs_k, obs1_k, end_k = run(_turn(objects, k), _turn(push, k))
            want = _turn(np.concatenate([end, np.zeros((len(end), 1))], 1), k)[:, :2]
            errors.append(np.hypot(*(end_k - want).T))
            # the camera sees the turned scene as the turned image, up to where it samples
            # its fine pixels (models.oc.CAMERA_SAMPLE: half a fine pixel off their centres
            # along each axis, which a symmetry may reverse)
            for (tol_mass, tol_xy), seen, image in (
                ((0.01, 0.0025), obs_k, obs),
                ((0.05, 0.005), obs1_k, obs1),  # after the push: the cubes' errors too
            ):
                got = field_moments(seen)
                want_m = field_moments(d4_fields(torch.from_numpy(image), k).numpy())
                assert abs(got[0] / want_m[0] - 1) < tol_mass, (k, got, want_m)
                assert np.abs(got[1:] - want_m[1:]).max() < tol_xy, (k, got, want_m)
    errors = np.concatenate(errors)
    assert errors.mean() < SIM_MEAN_TOLERANCE, f"mean {errors.mean() * 1e3:.2f} mm"
    assert errors.max() < SIM_MAX_TOLERANCE, f"largest {errors.max() * 1e3:.2f} mm"


# ---- summaries over sources sharing trial keys --------------------------------------------


def _record(trial: int, success: float, weights: str, commit: str) -> dict:
    """A gather trial record as ``run_rollouts`` writes it (the fields a summary reads)."""
    push = {"success": success, "normalized_cost": 1.0 - success, "planning_time": 0.5,
            "blocked": False, "waypoints": [[0.45, 0.0, 0.0], [0.5, 0.0, 0.0]]}  # fmt: skip
    return {"key": f"dev/gather/rs/s4r1i0p9/trial{trial}", "split": "dev", "setting": "gather",
            "planner_name": "rs", "budget": "4 fwd only, 8 steps", "model": "NFD 8/16",
            "model_weights": weights, "commit": commit, "trial": trial, "seed": 1000 + trial,
            "task": "gather", "planner": {"planner": "rs"}, "scene": {"obstacles": []},
            "grid": GRID.to_dict(), "goals": [{"center": [0.55, 0.0], "half_size": [0.05, 0.05]}],
            "pushes": [push], "final_object_poses": [[0.55, 0.0, 0.0], [0.45, 0.12, 0.0]],
            "scene_label": ""}  # fmt: skip


def test_a_summary_over_sources_sharing_keys_keeps_every_distinct_record(tmp_path, capsys):
    from nfd_taichi.cli import evaluate
    from nfd_taichi.evaluation.store import append_record, read_records, write_archive

    sources = {  # three trials each, all under the same three keys
        "a": [_record(t, s, "aaaaaaaa", "c1") for t, s in enumerate([1.0, 0.5, 0.0])],
        "b": [_record(t, s, "bbbbbbbb", "c1") for t, s in enumerate([0.9, 0.8, 0.7])],
        "a_rerun": [_record(t, s, "aaaaaaaa", "c2") for t, s in enumerate([0.2, 0.2, 0.2])],
    }
    dirs = []
    for name, records in sources.items():
        (tmp_path / name).mkdir()
        for r in records:
            append_record(tmp_path / name / "trials.jsonl", r)
        dirs.append(str(tmp_path / name))
    write_archive(tmp_path / "a.jsonl.gz", sources["a"])  # the same trials as folder a
    stem, archive = tmp_path / "summary", tmp_path / "all.jsonl.gz"
    argv = ["summarize", *dirs, str(tmp_path / "a.jsonl.gz"), "--report", str(stem)]
    assert evaluate.main([*argv, "--archive", str(archive)]) == 0
    assert "3 trial records found in more than one source, counted once" in capsys.readouterr().err
    distinct = [r for records in sources.values() for r in records]
    # the archive holds each distinct record once, whichever source it came from
    key = lambda r: json.dumps(r, sort_keys=True)  # noqa: E731
    assert sorted(map(key, read_records(archive))) == sorted(map(key, distinct))
    rows = {r["model"]: r for r in json.loads(stem.with_suffix(".json").read_text())["rows"]}
    # two weights under one label: two rows; both commits of one weights: one row of both
    assert set(rows) == {"NFD 8/16 [aaaaaaaa]", "NFD 8/16 [bbbbbbbb]"}
    assert sum(r["trials"] for r in rows.values()) == len(distinct) == 9
    a, b = rows["NFD 8/16 [aaaaaaaa]"], rows["NFD 8/16 [bbbbbbbb]"]
    assert a["trials"] == 6 and a["mean_success"] == pytest.approx((1.5 + 0.6) / 6)
    assert b["trials"] == 3 and b["mean_success"] == pytest.approx(0.8)
    assert "Trials from commit(s) c1, c2" in stem.with_suffix(".md").read_text()
    # the archive summarizes to the same rows; dropping one commit leaves the other's trials
    assert evaluate.main(["summarize", str(archive), "--report", str(tmp_path / "again")]) == 0
    again = json.loads((tmp_path / "again.json").read_text())["rows"]
    assert again == list(rows.values())
    assert evaluate.main([*argv, "--drop", "commit=c2"]) == 0
    kept = {r["model"]: r for r in json.loads(stem.with_suffix(".json").read_text())["rows"]}
    assert kept["NFD 8/16 [aaaaaaaa]"]["trials"] == 3
    assert kept["NFD 8/16 [aaaaaaaa]"]["mean_success"] == pytest.approx(0.5)


# ---- every backend and worker count -------------------------------------------------------

# tiny runs of the command lines: in this process, and in two local worker processes (Ray
# with several workers: tests/test_distributed.py)
GENERATE = ["--transitions", "40", "--seed", "5", "--num-objects", "6", "--pile-spread", "0.025",
            "--pushes-per-episode", "2", "--no-progress"]  # fmt: skip
ROLLOUT = ["rollout", "--split", "dev", "--trials", "3", "--settings", "gather", "--planners",
           "rs", "--pushes", "2", "--num-objects", "6", "--samples", "4", "--refine", "1",
           "--iters", "0", "--short-points", "0", "--threads", "1"]  # fmt: skip


def _without_timing(record: dict) -> dict:
    """A rollout record less its wall-clock fields, which differ between any two runs."""
    record = json.loads(json.dumps(record))
    for push in record["pushes"]:
        push.pop("planning_time")
    return record


def test_generation_writes_the_same_bytes_in_this_process_and_in_two_workers(tmp_path):
    from nfd_taichi.cli import generate
    from nfd_taichi.data.dataset import TransitionDataset

    here, two = tmp_path / "here.h5", tmp_path / "two.h5"
    assert generate.main([*GENERATE, "--out", str(here)]) == 0
    assert generate.main([*GENERATE, "--out", str(two), "--workers", "2"]) == 0
    data = TransitionDataset(str(here))
    assert len(data) >= 40 and len(np.unique(data["episode"])) >= 2  # episodes for both workers
    assert two.read_bytes() == here.read_bytes()


def test_rollouts_record_the_same_trials_in_this_process_and_in_two_workers(tmp_path):
    from nfd_taichi.cli import evaluate
    from nfd_taichi.evaluation.store import read_records

    here, two = tmp_path / "here", tmp_path / "two"
    assert evaluate.main([*ROLLOUT, "--out", str(here)]) == 0
    assert evaluate.main([*ROLLOUT, "--workers", "2", "--out", str(two)]) == 0
    a, b = read_records(here / "trials.jsonl"), read_records(two / "trials.jsonl")
    assert [r["trial"] for r in a] == [r["trial"] for r in b] == [0, 1, 2]  # in task order
    assert [_without_timing(r) for r in b] == [_without_timing(r) for r in a]
    assert len({json.dumps(r["pushes"][0]["waypoints"]) for r in a}) == 3  # three scenes
