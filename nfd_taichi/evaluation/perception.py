"""Accuracy of the field perceived by the simulated RGB-D camera against the segmentation
field (the ground truth) over random scenes: mean squared error, IoU of occupied pixels and
relative mass error, for the camera as calibrated and with each fault on its own.

Scene ``k`` of a split is the gather scene of scene seed ``first + k`` (``seeds.scene_seed``),
with the cylinder obstacle on odd ``k``: ``sample_scene`` places the pile and goal, the env
drops and settles the pile with that seed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from ..grid import Grid
from ..perception import density_from_image
from ..reports import markdown_table, provenance, write_report
from ..scene import sample_scene
from ..sim.bodies import object_top_height
from ..sim.env import EnvConfig, PileEnv
from ..sim.rgbd_camera import CameraConfig, RGBDCamera, object_perception
from . import seeds
from .summary import mean_and_se

# each fault on its own, at the size a real set-up meets
FAULTS = {
    "none": {},
    "shift": {"pose_error": (0.01, 0.0)},
    "tilt": {"pose_error": (0.0, 2.0)},
    "noise": {"rgb_noise": 8.0, "depth_noise": 0.001},
    "blur": {"blur": 1.5},
    "lighting": {"lighting": "changed"},
}
FAULT_LABELS = {
    "none": "as calibrated",
    "shift": "camera moved 1 cm after calibration",
    "tilt": "camera turned 2° after calibration",
    "noise": "pixel noise (RGB σ 8/255, depth σ 1 mm)",
    "blur": "Gaussian blur σ 1.5 px",
    "lighting": "another light (direction, colour, intensity)",
}
# how the image is read: RGB-D as the env's camera observation does, and two simpler readings
METHODS = {
    "rgbd": "RGB-D: warp the tops' plane, points near the tops' height",
    "rgb": "RGB only: warp half the tops' height",
    "table": "RGB-D, warp the table plane, points 2 mm up",
}
# (method, fault) rows of the report; the table-plane reading on the clean image only
ROWS = [("rgbd", f) for f in FAULTS] + [("rgb", f) for f in FAULTS] + [("table", "none")]
METRICS = ("mse", "iou_any", "iou_half", "mass_error", "abs_mass_error")


def field_errors(perceived: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Mean squared error per pixel; IoU of the pixels holding any mass (> 0) and of those
    more than half covered (> 0.5); relative mass error ``Σp / Σs − 1`` and its size."""
    p, s = np.asarray(perceived, np.float64), np.asarray(truth, np.float64)
    if p.shape != s.shape:
        raise ValueError(f"perceived field {p.shape} and true field {s.shape} differ in shape")
    if not s.sum() > 0:
        raise ValueError("the true field is empty: no mass to compare with")

    def iou(a: np.ndarray, b: np.ndarray) -> float:
        union = (a | b).sum()
        return float((a & b).sum() / union) if union else 1.0

    mass = float(p.sum() / s.sum() - 1)
    return {
        "mse": float(((p - s) ** 2).mean()),
        "iou_any": iou(p > 0, s > 0),
        "iou_half": iou(p > 0.5, s > 0.5),
        "mass_error": mass,
        "abs_mass_error": abs(mass),
    }


def perception_options(method: str, top_height: float) -> tuple[bool, dict]:
    """(use depth, ``density_from_image`` options) of a ``METHODS`` reading."""
    if method == "rgbd":
        return True, object_perception(top_height)
    if method == "rgb":
        return False, object_perception(top_height, depth=False)
    if method == "table":
        return True, {"plane_height": 0.0, "min_height": 0.002}
    raise ValueError(f"unknown perception method {method!r}: choose from {sorted(METHODS)}")


def scene_errors(
    env: PileEnv, split: str, k: int, camera: CameraConfig | None = None
) -> dict[str, dict[str, float]]:
    """Reset scene ``k`` of ``split`` and score every ``ROWS`` reading: ``{"method/fault":
    field_errors}``. Each fault's camera draws its pose error and noise from the scene seed."""
    seed = seeds.scene_seed(split, k)
    scene = sample_scene("gather", np.random.default_rng(seed), env.grid, obstacle=k % 2 == 1)
    _, info = env.reset(seed=seed, options=scene)
    truth = info["true_field"]
    top = object_top_height(env.config.objects, env.config.object_size)
    base = camera or CameraConfig()
    out = {}
    for fault in FAULTS:
        cam = RGBDCamera(env.grid, replace(base, **FAULTS[fault], seed=seed))
        rgb, depth = cam.render(env.client)
        calib = cam.calibration()
        for method in (m for m, f in ROWS if f == fault):
            use_depth, options = perception_options(method, top)
            field = density_from_image(
                rgb, calib, env.grid, depth=depth if use_depth else None, allow_empty=True,
                **options,
            )  # fmt: skip
            out[f"{method}/{fault}"] = field_errors(field, truth)
    return out


def evaluate_perception(
    split: str = "test",
    scenes: int = 200,
    grid: Grid | None = None,
    camera: CameraConfig | None = None,
    on_scene: Callable[[int, dict], None] | None = None,
) -> dict:
    """Scenes ``0..scenes-1`` of ``split``: per scene the errors of every row, and per row
    the mean and standard error of each metric over the scenes."""
    if scenes < 1:
        raise ValueError(f"scenes must be at least 1, got {scenes}")
    seeds.scene_seed(split, scenes - 1)  # the split holds this many scenes
    env = PileEnv(EnvConfig(grid=grid or Grid()))
    per_scene = []
    try:
        for k in range(scenes):
            errors = scene_errors(env, split, k, camera)
            per_scene.append({"scene": k, "seed": seeds.scene_seed(split, k), "errors": errors})
            if on_scene is not None:
                on_scene(k, errors)
    finally:
        env.close()
    rows = []
    for method, fault in ROWS:
        values = [s["errors"][f"{method}/{fault}"] for s in per_scene]
        row = {"method": method, "fault": fault, "scenes": len(values)}
        for m in METRICS:
            row[m], row[f"{m}_se"] = mean_and_se([v[m] for v in values])
        rows.append(row)
    return {
        "camera": asdict(camera or CameraConfig()),
        "faults": FAULTS,
        "methods": METHODS,
        "env": EnvConfig(grid=grid or Grid()).to_dict(),
        "rows": rows,
        "per_scene": per_scene,
    }


def perception_table(rows: list[dict]) -> str:
    """The markdown table of ``evaluate_perception`` rows (mean ± standard error)."""

    def pm(r: dict, m: str, fmt: str) -> str:
        se = r[f"{m}_se"]
        return f"{r[m]:{fmt}}" + ("" if np.isnan(se) else f" ± {se:{fmt.lstrip('+')}}")

    headers = ["reading", "fault", "MSE", "IoU (> 0)", "IoU (> 0.5)", "mass error", "|mass error|"]
    body = [
        [
            METHODS[r["method"]],
            FAULT_LABELS[r["fault"]],
            pm(r, "mse", ".2e"),
            pm(r, "iou_any", ".3f"),
            pm(r, "iou_half", ".3f"),
            pm(r, "mass_error", "+.3f"),
            pm(r, "abs_mass_error", ".3f"),
        ]
        for r in rows
    ]
    return markdown_table(headers, body)


def write_perception_report(stem: str | Path, result: dict, split: str, command: str) -> None:
    """``STEM.{md,json}``: the table, the camera and the per-scene errors."""
    n = len(result["per_scene"])
    lo, hi = seeds.scene_seed(split, 0), seeds.scene_seed(split, n - 1)
    seed_record = {
        "split": split,
        "scenes": [0, n],
        "scene_seeds": [lo, hi],
        "description": f"{split} split, scenes 0-{n - 1} (scene seeds {lo}-{hi}; cylinder "
        "obstacle on odd scenes)",
    }
    cam = result["camera"]
    eye = cam["eye"]
    body = perception_table(result["rows"]) + (
        f"\nPerceived field against the segmentation field on {n} settled gather piles of "
        f"{result['env']['num_objects']} {result['env']['objects']}; ± is the standard error "
        "over scenes. Mass error is Σ perceived / Σ true − 1. The camera: "
        f"{cam['width']} × {cam['height']} px, {cam['fov']:g}° vertical field of view, "
        f"{eye[2]:g} m above the table and {eye[0]:g} m beyond the workspace centre along x, "
        "looking at the centre; pybullet's tiny renderer with shadows; calibrated from the "
        "projected workspace corners at its nominal pose.\n"
    )
    write_report(
        stem, "Perceived density field vs the segmentation field", body, result,
        provenance(command, seed_record),
    )  # fmt: skip
