"""A perspective RGB-D camera on a stand, like the paper's RealSense: 640 × 480 pixels, 42°
vertical field of view, looking down at the workspace at an angle from beyond its far side,
rendered by pybullet's CPU renderer with lighting and shadows.

Its ``calibration()`` is what a user would measure: the workspace corners projected by the
nominal view and projection matrices, the intrinsics and the table plane. The faults of a
real camera are options: the camera off its calibrated pose, pixel noise, blur and a
different light.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import pybullet as pb
from pybullet_utils.bullet_client import BulletClient
from scipy.spatial.transform import Rotation

from ..grid import Grid
from ..perception import Calibration, calibrate_from_corners, density_from_image, workspace_corners

# the light of getCameraImage: a white key light from above one side, and a dimmer, warmer
# one from the other side
LIGHTINGS = {
    "default": {
        "lightDirection": [0.4, -0.3, 1.0],
        "lightColor": [1.0, 1.0, 1.0],
        "lightAmbientCoeff": 0.6,
        "lightDiffuseCoeff": 0.4,
        "lightSpecularCoeff": 0.05,
    },
    "changed": {
        "lightDirection": [-0.6, 0.5, 0.7],
        "lightColor": [1.0, 0.85, 0.65],
        "lightAmbientCoeff": 0.35,
        "lightDiffuseCoeff": 0.5,
        "lightSpecularCoeff": 0.3,
    },
}
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0])  # camera y up, z back -> y down, z forward
EYE_WORKSPACE = 0.4  # workspace side (m) that CameraConfig.eye is set for
TOP_FRACTION = 0.8  # with depth, object pixels lie at least this share of the tops' height up


def object_perception(top_height: float, depth: bool = True) -> dict:
    """``density_from_image`` options for objects whose tops are ``top_height`` (m) above the
    table. Seen at an angle, side faces widen an object towards the camera and its top lands
    displaced away from it on the table plane; so with depth the warp maps the plane of the
    tops and only points near their height count, and without depth the warp maps half that
    height, which centres the widening on the object."""
    if depth:
        return {"plane_height": top_height, "min_height": TOP_FRACTION * top_height}
    return {"plane_height": top_height / 2}


@dataclass(frozen=True)
class CameraConfig:
    """Image size, vertical field of view (degrees), the stand's pose relative to the grid
    centre on the table (metres: ``eye`` above and beyond the far side, looking at the
    centre; set for the 0.4 m workspace and scaled by the longer side of a larger one, so
    the workspace fills the image alike), depth range, and the faults: ``pose_error``
    (metres, degrees) moves the camera off the pose it was calibrated at, by that distance
    in a random direction and that angle about a random axis; ``rgb_noise`` (0-255 units)
    and ``depth_noise`` (m) are the standard deviations of Gaussian pixel noise; ``blur`` the
    Gaussian blur's sigma (pixels); ``lighting`` a ``LIGHTINGS`` name. ``seed`` draws the
    pose error and the noise."""

    width: int = 640
    height: int = 480
    fov: float = 42.0
    eye: tuple[float, float, float] = (0.3, 0.0, 0.55)
    near: float = 0.1
    far: float = 3.0
    pose_error: tuple[float, float] = (0.0, 0.0)
    rgb_noise: float = 0.0
    depth_noise: float = 0.0
    blur: float = 0.0
    lighting: str = "default"
    seed: int = 0

    def __post_init__(self) -> None:
        if int(self.width) != self.width or int(self.height) != self.height:
            raise ValueError(f"image size must be integers, got {self.width} × {self.height}")
        if self.width < 16 or self.height < 16:
            raise ValueError(f"image size {self.width} × {self.height} is too small")
        if not 1.0 < self.fov < 170.0:
            raise ValueError(f"fov must be in (1, 170) degrees, got {self.fov}")
        if not 0 < self.near < self.far:
            raise ValueError(f"need 0 < near < far, got {self.near}, {self.far}")
        if self.lighting not in LIGHTINGS:
            raise ValueError(f"lighting must be one of {sorted(LIGHTINGS)}, got {self.lighting!r}")
        for name in ("rgb_noise", "depth_noise", "blur"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"CameraConfig.{name} must be non-negative, got {v}")
        if len(self.pose_error) != 2 or not all(math.isfinite(v) for v in self.pose_error):
            raise ValueError(f"pose_error must be (metres, degrees), got {self.pose_error}")


def _look_at(eye, target, up) -> np.ndarray:
    """pybullet's (OpenGL) 4 × 4 view matrix, row-major."""
    return np.array(pb.computeViewMatrix(list(eye), list(target), list(up))).reshape(4, 4).T


class RGBDCamera:
    """Renders ``(rgb uint8 [h, w, 3], depth float32 [h, w] m)`` of a pybullet scene and turns
    them into the density field on ``grid`` through ``nfd_taichi.perception``."""

    def __init__(self, grid: Grid | None = None, config: CameraConfig | None = None) -> None:
        self.grid = grid or Grid()
        self.config = config or CameraConfig()
        cfg = self.config
        cx, cy = self.grid.center
        # the stand of the 0.4 m workspace moved out with a larger one: the same view angles
        scale = max(1.0, max(self.grid.sides) / EYE_WORKSPACE)
        ex, ey, ez = (scale * v for v in cfg.eye)
        self.eye = np.array([cx + ex, cy + ey, ez])
        self.target = np.array([cx, cy, 0.0])
        self.up = np.array([0.0, 0.0, 1.0])  # no roll: image up = away from the camera
        self.view = _look_at(self.eye, self.target, self.up)
        self.projection = (
            np.array(pb.computeProjectionMatrixFOV(cfg.fov, cfg.width / cfg.height, cfg.near,
                                                   cfg.far)).reshape(4, 4).T
        )  # fmt: skip
        self.rng = np.random.default_rng(cfg.seed)
        self.true_view = self._displaced_view()
        self._calibration: Calibration | None = None

    def _displaced_view(self) -> np.ndarray:
        """The view the camera really has: its calibrated one moved by ``pose_error``."""
        dist, angle = self.config.pose_error
        if dist == 0 and angle == 0:
            return self.view
        d = self.rng.normal(size=3)
        axis = self.rng.normal(size=3)
        rot = Rotation.from_rotvec(math.radians(angle) * axis / np.linalg.norm(axis))
        eye = self.eye + dist * d / np.linalg.norm(d)
        return _look_at(eye, eye + rot.apply(self.target - self.eye), rot.apply(self.up))

    # ---- what a calibration measures --------------------------------------------------------

    def intrinsics(self) -> np.ndarray:
        """OpenCV camera matrix of the projection (square pixels; the principal point where
        ``project`` puts the optical axis)."""
        cfg = self.config
        f = cfg.height / (2 * math.tan(math.radians(cfg.fov) / 2))
        return np.array([[f, 0, cfg.width / 2], [0, f, cfg.height / 2 - 1], [0, 0, 1]])

    def project(self, points_xyz, view: np.ndarray | None = None) -> np.ndarray:
        """Image pixels ``[N, 2]`` (u, v) of world points ``[N, 3]`` through the view and
        projection matrices (the calibrated view by default)."""
        p = np.asarray(points_xyz, dtype=np.float64).reshape(-1, 3)
        clip = self.projection @ (self.view if view is None else view) @ np.c_[p, np.ones(len(p))].T
        ndc = clip[:2] / clip[3]
        cfg = self.config
        # the tiny renderer samples pixel (u, v) at window coordinates (u, height - 1 - v),
        # not at pixel centres (measured with flat markers: 0.5 mm off otherwise)
        u = (ndc[0] + 1) / 2 * cfg.width
        v = (1 - ndc[1]) / 2 * cfg.height - 1
        return np.stack([u, v], axis=1)

    def table_plane(self) -> np.ndarray:
        """The table (world z = 0) in the calibrated camera's OpenCV frame: ``(a, b, c, d)``
        with ``a X + b Y + c Z + d`` the height above it."""
        rot = OPENGL_TO_OPENCV @ self.view[:3, :3]
        t = OPENGL_TO_OPENCV @ self.view[:3, 3]
        n = rot @ np.array([0.0, 0.0, 1.0])
        return np.array([*n, -n @ t])

    def calibration(self) -> Calibration:
        """The calibration at the nominal pose: projected workspace corners, intrinsics and
        table plane (a camera with ``pose_error`` no longer matches it)."""
        if self._calibration is None:
            corners = np.c_[workspace_corners(self.grid), np.zeros(4)]
            cfg = self.config
            self._calibration = calibrate_from_corners(
                self.project(corners),
                self.grid,
                image_size=(cfg.width, cfg.height),
                intrinsics=self.intrinsics(),
                table_plane=self.table_plane(),
            )
        return self._calibration

    # ---- images -----------------------------------------------------------------------------

    def render(self, client: BulletClient) -> tuple[np.ndarray, np.ndarray]:
        """``(rgb uint8 [h, w, 3], depth float32 [h, w])``: depth in metres along the optical
        axis, as an RGB-D camera reports it; with the configured faults."""
        cfg = self.config
        _, _, rgba, zbuf, _ = client.getCameraImage(
            cfg.width,
            cfg.height,
            viewMatrix=self.true_view.T.ravel().tolist(),
            projectionMatrix=self.projection.T.ravel().tolist(),
            renderer=pb.ER_TINY_RENDERER,
            shadow=1,
            flags=pb.ER_NO_SEGMENTATION_MASK,
            **LIGHTINGS[cfg.lighting],
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(cfg.height, cfg.width, 4)[..., :3]
        zbuf = np.asarray(zbuf, dtype=np.float64).reshape(cfg.height, cfg.width)
        # the depth buffer is non-linear in distance (OpenGL)
        depth = cfg.far * cfg.near / (cfg.far - (cfg.far - cfg.near) * zbuf)
        if cfg.blur > 0:
            rgb = cv2.GaussianBlur(rgb, (0, 0), cfg.blur)
        if cfg.rgb_noise > 0:
            noisy = rgb + self.rng.normal(0.0, cfg.rgb_noise, rgb.shape)
            rgb = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
        if cfg.depth_noise > 0:
            depth = depth + self.rng.normal(0.0, cfg.depth_noise, depth.shape)
        return np.ascontiguousarray(rgb), depth.astype(np.float32)

    def perceive(self, client: BulletClient, use_depth: bool = True, **options) -> np.ndarray:
        """The density field of one rendered image (``perception.density_from_image``
        ``options``), with the calibration at the nominal pose."""
        rgb, depth = self.render(client)
        return density_from_image(
            rgb, self.calibration(), self.grid, depth=depth if use_depth else None, **options
        )
