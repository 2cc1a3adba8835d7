"""The perception path: calibration, the field of a synthetic image against exact coverage,
the simulated RGB-D camera's field against the segmentation field, the camera observation in
the env and the rollouts, the photo-to-push command lines and every bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from nfd_taichi import Grid, metrics
from nfd_taichi.fields.costs import goal_distance_pixels
from nfd_taichi.perception import (
    OBJECT_HSV,
    Calibration,
    calibrate_from_corners,
    color_mask,
    density_from_image,
    height_above_table,
    read_rgb,
    workspace_corners,
    write_rgb,
)
from nfd_taichi.sim.env import EnvConfig, PileEnv
from nfd_taichi.sim.rgbd_camera import CameraConfig, RGBDCamera

ROOT = Path(__file__).resolve().parents[1]
GRID = Grid()
ORANGE, GREY = (230, 89, 13), 128
# a perspective view of the workspace: no two sides parallel
CORNERS = np.array([[150, 90], [80, 440], [560, 452], [488, 96]], dtype=np.float64)
# table-frame squares ((x0, x1), (y0, y1)): one on grid pixel edges, the others not, down to
# a 6.5 mm one at the far corner (about 6 image pixels)
SQUARES = [
    ((0.40, 0.45), (-0.10, -0.05)),
    ((0.5531, 0.5897), (0.0412, 0.0768)),
    ((0.6213, 0.6313), (-0.1507, -0.1407)),
    ((0.3125, 0.3190), (0.1733, 0.1801)),
]
# a green and a blue square: not the objects' colour
DISTRACTORS = [
    (((0.35, 0.40), (0.10, 0.15)), (20, 200, 40)),
    (((0.60, 0.66), (0.12, 0.18)), (40, 60, 220)),
]


def grown(square, margin: float = 0.007):
    """The square grown by ``margin`` on every side (its edge pixels and their neighbours)."""
    (x0, x1), (y0, y1) = square
    return (x0 - margin, x1 + margin), (y0 - margin, y1 + margin)


def coverage(squares) -> np.ndarray:
    """Exact covered fraction of every grid pixel by disjoint axis-aligned squares."""
    edges_x = GRID.x_min + np.arange(GRID.n + 1) * GRID.resolution
    edges_y = GRID.y_min + np.arange(GRID.n + 1) * GRID.resolution
    out = np.zeros(GRID.shape)
    for (x0, x1), (y0, y1) in squares:
        ox = np.clip(np.minimum(x1, edges_x[1:]) - np.maximum(x0, edges_x[:-1]), 0, None)
        oy = np.clip(np.minimum(y1, edges_y[1:]) - np.maximum(y0, edges_y[:-1]), 0, None)
        out += np.outer(ox, oy) / GRID.resolution**2
    return out


def synthetic_image(calib: Calibration, squares_and_colors) -> np.ndarray:
    """The squares as a camera with this homography sees them: each image pixel takes the
    colour of the table point at its centre (point sampling, as a renderer does)."""
    w, h = calib.image_size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    xy = calib.image_to_table(np.stack([u.ravel(), v.ravel()], axis=1)).reshape(h, w, 2)
    img = np.full((h, w, 3), GREY, np.uint8)
    for ((x0, x1), (y0, y1)), color in squares_and_colors:
        inside = (xy[..., 0] >= x0) & (xy[..., 0] < x1) & (xy[..., 1] >= y0) & (xy[..., 1] < y1)
        img[inside] = color
    return img


@pytest.fixture(scope="module")
def synthetic():
    calib = calibrate_from_corners(CORNERS, GRID, image_size=(640, 480))
    img = synthetic_image(calib, [(s, ORANGE) for s in SQUARES] + DISTRACTORS)
    return calib, img


@pytest.fixture(scope="module")
def camera_env():
    env = PileEnv(EnvConfig(observation="camera"))
    yield env
    env.close()


# ---- the field of a synthetic image ---------------------------------------------------------


def test_known_squares_under_a_known_homography_give_their_exact_coverage(synthetic):
    calib, img = synthetic
    field = density_from_image(img, calib, GRID)
    truth = coverage(SQUARES)
    assert field.dtype == np.float32 and field.shape == GRID.shape
    assert field.min() >= 0 and field.max() <= 1
    # fully covered pixels are exactly 1, pixels clear of every square exactly 0 (the green
    # and blue squares included)
    np.testing.assert_allclose(field[truth > 1 - 1e-9], 1.0, atol=1e-6)
    near = coverage([grown(sq) for sq in SQUARES])
    assert np.all(field[near == 0] == 0)
    # edge pixels: the image's sampling (1-2 mm a pixel) decides a pixel's share within 0.25
    # (measured 0.19); every square's mass within 4 % (measured ≤ 2.3 %)
    assert np.abs(field - truth).max() < 0.25
    for sq in SQUARES:
        own = coverage([grown(sq)])
        assert field[own > 0].sum() == pytest.approx(coverage([sq]).sum(), rel=0.04)
    assert field.sum() == pytest.approx(truth.sum(), rel=0.02)


def test_grid_aligned_square_and_image_axes(synthetic):
    calib, img = synthetic
    field = density_from_image(img, calib, GRID)
    # square 0 covers grid rows 16..23 (x 0.40..0.45) and columns 16..23 (y -0.10..-0.05)
    np.testing.assert_allclose(field[16:24, 16:24], 1.0, atol=1e-6)
    assert field[16:24, 40:48].sum() == 0  # its mirror image in y holds nothing


def test_hue_range_wraps_round_red():
    calib = calibrate_from_corners(CORNERS, GRID, image_size=(640, 480))
    img = synthetic_image(calib, [(SQUARES[0], (220, 20, 30))])  # red: hue about 178
    red = ((170, 120, 40), (8, 255, 255))
    field = density_from_image(img, calib, GRID, color=red)
    np.testing.assert_allclose(field[16:24, 16:24], 1.0, atol=1e-6)
    assert field.sum() == pytest.approx(coverage(SQUARES[:1]).sum(), rel=0.01)
    assert color_mask(img, OBJECT_HSV).sum() == 0  # not the orange of the default range


def test_object_colour_lies_in_the_default_range():
    from nfd_taichi.sim.bodies import OBJECT_RGBA, TABLE_RGBA

    def pixel(rgba):
        return np.array([[[round(255 * c) for c in rgba[:3]]]], dtype=np.uint8)

    assert color_mask(pixel(OBJECT_RGBA)).all()
    assert not color_mask(pixel(TABLE_RGBA)).any()
    assert not color_mask(pixel((0.2, 0.2, 0.8, 1))).any()  # the pusher's blue


# ---- calibration ----------------------------------------------------------------------------


def test_calibration_round_trip_json_and_corner_projection(tmp_path):
    cam = RGBDCamera(GRID)
    calib = cam.calibration()
    world = workspace_corners(GRID)
    np.testing.assert_allclose(calib.image_to_table(calib.pixel_corners), world, atol=1e-6)
    np.testing.assert_allclose(calib.table_to_image(world), calib.pixel_corners, atol=1e-3)
    # the homography agrees with the camera's projection inside the square, not only at corners
    xy = np.random.default_rng(0).uniform([0.3, -0.2], [0.7, 0.2], (50, 2))
    projected = cam.project(np.c_[xy, np.zeros(len(xy))])
    np.testing.assert_allclose(calib.table_to_image(xy), projected, atol=1e-3)
    path = tmp_path / "calib.json"
    calib.save(path)
    back = Calibration.load(path)
    assert back.grid == calib.grid and back.image_size == calib.image_size == (640, 480)
    for name in ("homography", "pixel_corners", "intrinsics", "table_plane"):
        np.testing.assert_allclose(getattr(back, name), getattr(calib, name), rtol=1e-12)
    assert back.has_depth
    d = json.loads(path.read_text())
    assert d["corner_order"][0] == "(x_min, y_min)" and len(d["pixel_corners"]) == 4


def test_calibration_locates_flat_markers_to_half_a_millimetre():
    """Projection convention: a flat marker seen by the camera, warped by the calibration,
    lands on its table position (measured ≤ 0.3 mm)."""
    import cv2
    import pybullet as pb

    cam = RGBDCamera(GRID)
    calib = cam.calibration()
    centers = [(0.6, 0.1), (0.38, -0.12), (0.65, -0.15), (0.35, 0.15)]
    goals = [{"center": c, "half_size": (0.03, 0.03)} for c in centers]
    env = PileEnv(EnvConfig(num_objects=1, goals=goals))
    env.reset(options={"object_states": [[0.5, 0.0, 0.005, 0, 0, 0, 1]]})
    cfg = cam.config
    _, _, _, _, seg = env.client.getCameraImage(
        cfg.width, cfg.height, viewMatrix=cam.view.T.ravel().tolist(),
        projectionMatrix=cam.projection.T.ravel().tolist(), renderer=pb.ER_TINY_RENDERER,
    )  # fmt: skip
    seg = np.asarray(seg).reshape(cfg.height, cfg.width)
    markers = sorted(set(np.unique(seg).tolist()) - {-1, env.bodies.table, *env.bodies.objects})
    assert len(markers) == len(centers)
    ss = 8
    n = GRID.n * ss
    rows, cols = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    # markers are 0.4 mm thick boxes: their tops 0.4 mm above the table
    warp = calib.warp_matrix(ss, plane_height=0.0004)
    env.close()
    for body, (x, y) in zip(markers, centers, strict=True):
        w = cv2.warpPerspective((seg == body).astype(np.float32), warp, (n, n))
        cx = GRID.x_min + ((w * rows).sum() / w.sum() + 0.5) * GRID.resolution / ss
        cy = GRID.y_min + ((w * cols).sum() / w.sum() + 0.5) * GRID.resolution / ss
        assert abs(cx - x) < 5e-4 and abs(cy - y) < 5e-4
        assert w.sum() * (GRID.resolution / ss) ** 2 == pytest.approx(0.06**2, rel=0.03)  # +2 %


def test_depth_gives_the_height_above_the_table(camera_env):
    env = camera_env
    cube = [[0.5, 0.0, 0.005, 0, 0, 0, 1], [0.42, 0.1, 0.005, 0, 0, 0, 1]]
    env.reset(options={"object_states": cube})
    rgb, depth = env.rgbd.render(env.client)
    calib = env.rgbd.calibration()
    height = height_above_table(depth, calib)
    # the centre of a cube's top face (1 cm up) and bare table; measured within 0.1 mm
    (u, v), (ut, vt) = np.rint(
        [calib.table_to_image([[0.5, 0.0]], 0.01)[0], calib.table_to_image([[0.6, -0.1]])[0]]
    ).astype(int)
    assert height[v, u] == pytest.approx(0.01, abs=5e-4)
    assert height[vt, ut] == pytest.approx(0.0, abs=5e-4)
    assert rgb.dtype == np.uint8 and rgb.shape == (480, 640, 3) and depth.shape == (480, 640)
    assert color_mask(rgb[v - 1 : v + 2, u - 1 : u + 2]).all()  # the top face is orange


# ---- the simulated camera against the segmentation field ------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_camera_field_matches_the_segmentation_field(camera_env, seed):
    """50 settled cubes: measured over seeds 0-3, MSE 1.7-2.4e-3, IoU (> 0.5) 0.76-0.81,
    IoU (> 0) 0.83-0.89, mass +10..+17 % (side faces seen at an angle add mass)."""
    from nfd_taichi.evaluation.perception import field_errors

    obs, info = camera_env.reset(seed=seed)
    e = field_errors(obs, info["true_field"])
    assert e["mse"] < 3.5e-3
    assert e["iou_half"] > 0.68 and e["iou_any"] > 0.78
    assert 0.0 < e["mass_error"] < 0.25
    assert not np.array_equal(obs, info["true_field"])


def test_camera_field_of_a_disk():
    """One 8 cm disk: measured MSE 2-3e-4, IoU (> 0.5) 0.92-0.96, mass +0.6..+1.6 %."""
    from nfd_taichi.evaluation.perception import field_errors

    env = PileEnv(EnvConfig(observation="camera", objects="disk", num_objects=1))
    obs, info = env.reset(seed=0)
    env.close()
    e = field_errors(obs, info["true_field"])
    assert e["mse"] < 5e-4 and e["iou_half"] > 0.88 and abs(e["mass_error"]) < 0.04


def test_camera_observation_keeps_the_true_scene_costs_and_success(camera_env):
    """The camera changes what the planner sees, not the scene: same seed, same true field,
    costs and success as the segmentation env; step fields stay true."""
    goal = {"center": (0.6, 0.1), "half_size": (0.06, 0.06)}
    seg_env = PileEnv(EnvConfig(goals=[goal]))
    seg_obs, seg_info = seg_env.reset(seed=5)
    obs, info = camera_env.reset(seed=5, options={"goals": [goal]})
    np.testing.assert_array_equal(info["true_field"], seg_obs)
    np.testing.assert_array_equal(info["object_states"], seg_info["object_states"])
    assert info["cost"] == seg_info["cost"] and info["success"] == seg_info["success"]
    edf, _ = goal_distance_pixels(torch.from_numpy(info["goal_mask"]), GRID, torch.float64)
    assert info["cost"] == pytest.approx(metrics.field_cost(info["true_field"], edf.numpy()))
    assert info["cost"] != pytest.approx(metrics.field_cost(obs, edf.numpy()), rel=1e-3)
    w = np.stack([np.linspace(0.4, 0.56, 9), np.zeros(9), np.zeros(9)], axis=1)
    seg_step, cam_step = seg_env.step(w), camera_env.step(w)
    seg_env.close()
    np.testing.assert_array_equal(cam_step[4]["fields"], seg_step[4]["fields"])
    np.testing.assert_array_equal(cam_step[4]["true_field"], seg_step[0])
    assert cam_step[4]["cost"] == seg_step[4]["cost"] and cam_step[1] == seg_step[1]
    assert cam_step[0].shape == GRID.shape and not np.array_equal(cam_step[0], seg_step[0])


def test_run_episode_records_true_costs_with_a_camera():
    from nfd_taichi.evaluation.episode import run_episode
    from nfd_taichi.models import load_model
    from nfd_taichi.planning import config_for_model

    model = load_model()
    cfg = config_for_model(model, planner="opt", samples=4, refine=1, iters=1, short_points=0)
    recs = []
    for observation in ("segmentation", "camera"):
        env = PileEnv(EnvConfig(num_objects=12, observation=observation))
        recs.append(run_episode(env, model, "gather", cfg, seed=3, pushes=1))
        env.close()
    seg, cam = recs
    assert seg["initial"] == cam["initial"]  # the true field's cost, true poses' success
    assert np.isfinite(cam["pushes"][0]["cost"]) and 0 <= cam["pushes"][0]["success"] <= 1


def test_camera_faults_change_the_image_reproducibly(camera_env):
    env = camera_env
    env.reset(seed=0)
    clean, _ = RGBDCamera(GRID).render(env.client)
    for fault in ({"pose_error": (0.01, 2.0)}, {"rgb_noise": 8.0, "depth_noise": 0.001},
                  {"blur": 1.5}, {"lighting": "changed"}):  # fmt: skip
        a = RGBDCamera(GRID, CameraConfig(**fault, seed=4)).render(env.client)
        b = RGBDCamera(GRID, CameraConfig(**fault, seed=4)).render(env.client)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
        assert not np.array_equal(a[0], clean), fault
    moved = RGBDCamera(GRID, CameraConfig(pose_error=(0.01, 2.0), seed=4))
    nominal = RGBDCamera(GRID).calibration().homography
    np.testing.assert_array_equal(moved.calibration().homography, nominal)
    assert not np.allclose(moved.true_view, moved.view)
    with pytest.raises(ValueError, match="lighting"):
        CameraConfig(lighting="dusk")
    with pytest.raises(ValueError, match="blur"):
        CameraConfig(blur=-1.0)


def test_perception_evaluation_report(tmp_path, capsys):
    from nfd_taichi.cli import evaluate
    from nfd_taichi.evaluation.perception import ROWS

    stem = tmp_path / "perception"
    argv = ["perception", "--split", "dev", "--scenes", "2", "--out", str(stem)]
    assert evaluate.main(argv) == 0
    data = json.loads(stem.with_suffix(".json").read_text())
    rows = {(r["method"], r["fault"]): r for r in data["rows"]}
    assert set(rows) == set(ROWS) and all(r["scenes"] == 2 for r in rows.values())
    assert data["provenance"]["seeds"]["scene_seeds"] == [1000, 1001]
    clean = rows[("rgbd", "none")]
    assert clean["mse"] < 3.5e-3 and clean["iou_half"] > 0.65
    # turning the camera 2° after calibration moves the image by about 2 cm on the table
    assert rows[("rgbd", "tilt")]["mse"] > 2 * clean["mse"]
    # the side faces: warping the table plane reads more mass than warping the tops' plane
    assert rows[("table", "none")]["mass_error"] > clean["mass_error"]
    md = stem.with_suffix(".md").read_text()
    assert "IoU (> 0.5)" in md and "scene seeds 1000-1001" in md
    assert "scene 1:" in capsys.readouterr().out


# ---- bad input ------------------------------------------------------------------------------


def test_bad_images_raise(synthetic):
    calib, img = synthetic
    with pytest.raises(ValueError, match=r"shape \(480, 640\).*expects \(480, 640, 3\)"):
        density_from_image(img[..., 0], calib, GRID)
    with pytest.raises(ValueError, match="shape"):
        density_from_image(img[:240, :320], calib, GRID)
    with pytest.raises(ValueError, match="uint8"):
        density_from_image(img.astype(np.float32) / 255, calib, GRID)
    with pytest.raises(ValueError, match="intrinsics"):
        density_from_image(img, calib, GRID, depth=np.ones((480, 640)))


@pytest.mark.parametrize(
    "corners, message",
    [
        (CORNERS[[0, 2, 1, 3]], "convex quadrilateral"),  # a bow tie
        ([[100, 100], [200, 200], [300, 300], [400, 400]], "convex quadrilateral"),  # a line
        ([[150, 90], [80, 440], [300, 200], [488, 96]], "convex quadrilateral"),  # a dent
        ([[150, 90], [80, 440], [700, 452], [488, 96]], "outside the 640 × 480 image"),
        ([[150, 90], [80, 440], [560, 452]], "4 \\(u, v\\) pixel pairs"),
        ([[150, 90], [80, np.nan], [560, 452], [488, 96]], "NaN"),
    ],
)
def test_bad_corners_raise(corners, message):
    with pytest.raises(ValueError, match=message):
        calibrate_from_corners(corners, GRID, image_size=(640, 480))


def test_calibration_for_another_grid_raises(synthetic):
    calib, img = synthetic
    with pytest.raises(ValueError, match="made for the grid"):
        density_from_image(img, calib, Grid(n=32))
    with pytest.raises(ValueError, match="made for the grid"):
        density_from_image(img, calib, Grid(center=(0.5, 0.05)))


def test_threshold_that_leaves_the_field_empty_raises(synthetic):
    calib, img = synthetic
    with pytest.raises(ValueError, match="field is empty"):
        density_from_image(img, calib, GRID, color=((90, 120, 40), (100, 255, 255)))
    empty = density_from_image(img, calib, GRID, color=((90, 120, 40), (100, 255, 255)),
                               allow_empty=True)  # fmt: skip
    assert empty.sum() == 0
    with pytest.raises(ValueError, match="color"):
        density_from_image(img, calib, GRID, color=((0, 0), (10, 255, 255)))


def test_bad_calibration_files_raise(tmp_path):
    calib = calibrate_from_corners(CORNERS, GRID, image_size=(640, 480))
    good = calib.to_dict()
    cases = {
        "garbled.json": "{not json",
        "list.json": "[1, 2]",
        "missing.json": json.dumps({k: v for k, v in good.items() if k != "grid"}),
        "edited.json": json.dumps({**good, "homography": np.eye(3).tolist()}),
        "bowtie.json": json.dumps({**good, "pixel_corners": CORNERS[[0, 2, 1, 3]].tolist()}),
    }
    for name, text in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(ValueError, match=name):
            Calibration.load(tmp_path / name)
    with pytest.raises(ValueError, match="none.json does not exist"):
        Calibration.load(tmp_path / "none.json")
    with pytest.raises(ValueError, match="both intrinsics and table_plane"):
        calibrate_from_corners(CORNERS, GRID, image_size=(640, 480), intrinsics=np.eye(3))


# ---- command lines: photo -> calibration -> push ---------------------------------------------


@pytest.fixture(scope="module")
def photo(tmp_path_factory, camera_env):
    """A photo of a settled pile by the simulated camera, its depth, and the corners."""
    folder = tmp_path_factory.mktemp("photo")
    camera_env.reset(seed=1)
    rgb, depth = camera_env.rgbd.render(camera_env.client)
    write_rgb(folder / "photo.png", rgb)
    np.save(folder / "depth.npy", depth)
    calib = camera_env.rgbd.calibration()
    return folder, calib


def _calibrate_argv(folder: Path, calib: Calibration, out: Path) -> list[str]:
    k = calib.intrinsics
    return [
        str(folder / "photo.png"), "--corners", *(f"{v:.4f}" for v in calib.pixel_corners.ravel()),
        "--intrinsics", *(str(v) for v in (k[0, 0], k[1, 1], k[0, 2], k[1, 2])),
        "--table-plane", *(repr(float(v)) for v in calib.table_plane), "--out", str(out),
    ]  # fmt: skip


def test_calibrate_command_writes_a_calibration_and_a_preview(photo, tmp_path):
    from nfd_taichi.cli import calibrate

    folder, calib = photo
    out = tmp_path / "calib.json"
    argv = _calibrate_argv(folder, calib, out) + ["--preview", str(tmp_path / "top.png")]
    assert calibrate.main(argv) == 0
    back = Calibration.load(out)
    np.testing.assert_allclose(back.homography, calib.homography, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(back.table_plane, calib.table_plane, atol=1e-9)
    top = read_rgb(tmp_path / "top.png")
    assert top.shape == (4 * GRID.n, 4 * GRID.n, 3)
    assert color_mask(top).any()  # the pile is in view


def test_calibrate_bad_input_exits_2_and_writes_nothing(photo, tmp_path, capsys):
    from nfd_taichi.cli import calibrate

    folder, calib = photo
    out = tmp_path / "c.json"
    c = calib.pixel_corners[[0, 2, 1, 3]].ravel()
    argv = [str(folder / "photo.png"), "--corners", *map(str, c), "--out", str(out)]
    assert calibrate.main(argv) == 2
    assert "convex quadrilateral" in capsys.readouterr().err
    grey = tmp_path / "grey.png"
    import cv2

    cv2.imwrite(str(grey), np.zeros((48, 64), np.uint8))
    argv = [str(grey), "--corners", *map(str, calib.pixel_corners.ravel()), "--out", str(out)]
    assert calibrate.main(argv) == 2
    assert "colour (RGB) image" in capsys.readouterr().err
    argv = _calibrate_argv(folder, calib, out)
    argv[argv.index("--table-plane") :] = ["--out", str(out)]  # intrinsics without the plane
    assert calibrate.main(argv) == 2
    assert "both intrinsics and table_plane" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grey.png"]


PLAN_SMALL = ["--samples", "4", "--refine", "1", "--iters", "1", "--short-points", "0",
              "--threads", "1"]  # fmt: skip


def test_plan_from_a_photo_without_pybullet(photo, tmp_path):
    """One push from a photo, in a process where pybullet cannot be imported."""
    folder, calib = photo
    calib.save(tmp_path / "calib.json")
    out = tmp_path / "out"
    argv = ["--observation", "image", "--image", str(folder / "photo.png"), "--calibration",
            str(tmp_path / "calib.json"), "--depth", str(folder / "depth.npy"),
            "--plane-height", "0.01", "--min-height", "0.008", "--goal", "0.6", "-0.1",
            *PLAN_SMALL, "--out", str(out)]  # fmt: skip
    code = (
        "import sys; sys.modules['pybullet'] = None; from nfd_taichi.cli.plan import main; "
        f"sys.exit(main({argv!r}))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "planned one opt push" in done.stdout
    doc = json.loads((out / "plan.json").read_text())
    w = np.array(doc["waypoints"])
    assert doc["columns"] == ["t", "x", "y", "yaw"] and w.shape in ((9, 4), (4, 4))
    assert w[0, 0] == 0 and np.all(np.diff(w[:, 0]) > 0) and doc["duration"] == w[-1, 0]
    assert GRID.contains(w[:, 1:3]).all()
    assert doc["pusher"] == {"length": 0.05, "thickness": 0.01} and doc["task"] == "gather"
    assert doc["goals"] == [{"center": [0.6, -0.1], "half_size": [0.06, 0.06]}]
    assert doc["field_mass_pixels"] > 0 and (out / "plan.png").stat().st_size > 1000


def test_plan_from_a_photo_bad_input_exits_2_and_writes_nothing(photo, tmp_path, capsys):
    from nfd_taichi.cli import plan

    folder, calib = photo
    calib.save(tmp_path / "calib.json")
    other = calibrate_from_corners(calib.pixel_corners, Grid(n=32), image_size=(640, 480))
    other.save(tmp_path / "other.json")
    small = tmp_path / "small.png"
    write_rgb(small, read_rgb(folder / "photo.png")[:240, :320])
    out = tmp_path / "out"
    base = ["--observation", "image", "--goal", "0.6", "-0.1", *PLAN_SMALL, "--out", str(out)]
    cases = [
        (["--image", str(folder / "photo.png"), "--calibration", str(tmp_path / "other.json")],
         "made for the grid"),
        (["--image", str(small), "--calibration", str(tmp_path / "calib.json")],
         "expects (480, 640, 3)"),
        (["--image", str(folder / "photo.png"), "--calibration", str(tmp_path / "calib.json"),
          "--color", "90", "120", "40", "100", "255", "255"], "field is empty"),
        (["--image", str(folder / "photo.png")], "needs --image and --calibration"),
        (["--image", str(folder / "photo.png"), "--calibration", str(tmp_path / "calib.json"),
          "--obstacles"], "--obstacles"),
    ]  # fmt: skip
    for extra, message in cases:
        assert plan.main(base + extra) == 2, message
        assert message in capsys.readouterr().err
    argv = ["--image", str(folder / "photo.png"), *PLAN_SMALL, "--out", str(out)]
    assert plan.main(argv) == 2
    assert "need --observation image" in capsys.readouterr().err
    argv = ["--observation", "image", "--image", str(folder / "photo.png"), "--calibration",
            str(tmp_path / "calib.json"), *PLAN_SMALL, "--out", str(out)]  # fmt: skip
    assert plan.main(argv) == 2
    assert "--goal" in capsys.readouterr().err
    assert not out.exists()


def test_plan_with_the_camera_observation(tmp_path):
    from nfd_taichi.cli import plan

    small = [*PLAN_SMALL, "--pushes", "1", "--num-objects", "10"]
    out = tmp_path / "cam"
    assert plan.main([*small, "--observation", "camera", "--out", str(out)]) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["env"]["observation"] == "camera"
    (episode,) = json.loads((out / "episodes.json").read_text())["episodes"]
    assert len(episode["pushes"]) == 1 and 0 <= episode["pushes"][0]["success"] <= 1
    # the camera's last view and its calibration: the input of the photo-to-push path
    from nfd_taichi.perception import Calibration, read_rgb

    assert read_rgb(out / "camera_0.png").shape == (480, 640, 3)
    Calibration.load(out / "camera_calibration.json").check_grid(Grid())


# ---- timing and records ---------------------------------------------------------------------


def test_waypoint_times_follow_the_simulator_speed_rule():
    from nfd_taichi import execution
    from nfd_taichi.sim.env import segment_steps

    cfg = EnvConfig()
    assert (execution.PUSH_SPEED, execution.LOWER_HEIGHT, execution.LOWER_SPEED) == (
        cfg.push_speed, cfg.lower_height, cfg.lower_speed)  # fmt: skip
    rng = np.random.default_rng(0)
    w = np.c_[rng.uniform(0.35, 0.65, (12, 2)), rng.uniform(-3, 3, 12)]
    t = execution.waypoint_times(w, cfg.push_speed, cfg.pusher_length)
    for k in range(len(w) - 1):
        steps = segment_steps(w[k], w[k + 1], cfg.push_speed, cfg.pusher_length / 2, cfg.time_step)
        assert steps == max(1, int(np.ceil((t[k + 1] - t[k]) / cfg.time_step - 1e-9)))
    with pytest.raises(ValueError, match="outside the workspace"):
        execution.push_file(w + [0.5, 0, 0], GRID, pusher_length=0.05, pusher_thickness=0.01)


def test_observation_is_a_recorded_scene_option():
    from nfd_taichi.evaluation.rollout import SCENE_OPTIONS, RolloutConfig, run_key, scene_label
    from nfd_taichi.planning import PlannerConfig

    assert "observation" in SCENE_OPTIONS
    assert scene_label({"observation": "camera"}) == "observation=camera"
    assert scene_label({"observation": "segmentation"}) == ""
    key = run_key("test", "gather", "opt", PlannerConfig(), 0, scene={"observation": "camera"})
    assert "gather[observation=camera]/" in key
    RolloutConfig(scene={"observation": "camera"})
    with pytest.raises(ValueError, match="observation"):
        RolloutConfig(scene={"observation": "lidar"})
    with pytest.raises(ValueError, match="observation"):
        EnvConfig(observation="image")


def test_calibrate_help_gives_the_corner_order():
    done = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "calibrate.py"), "--help"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    text = " ".join(done.stdout.split())
    assert "(x_min, y_min), (x_max, y_min), (x_max, y_max), (x_min, y_max)" in text
