"""The camera's calibration against the workspace rectangle: the homography from image pixels to
the table frame, made from the four workspace corners seen in an image, and (for depth) the
camera intrinsics and the table plane in the camera frame.

Pixels follow OpenCV: ``(u, v)`` = (column, row), pixel centres at integers, ``(0, 0)`` the
centre of the top-left pixel. The table frame is the grid's world frame (metres). The corners
are given in ``CORNER_ORDER``: (x_min, y_min), (x_max, y_min), (x_max, y_max), (x_min, y_max),
i.e. counter-clockwise seen from above with x to the right and y up.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..atomic_io import atomic_write_json
from ..grid import Grid

CORNER_ORDER = ("(x_min, y_min)", "(x_max, y_min)", "(x_max, y_max)", "(x_min, y_max)")
MIN_CORNER_AREA = 16.0  # px²: four corners spanning less than this are a degenerate quadrilateral


def workspace_corners(grid: Grid | None = None) -> np.ndarray:
    """The grid's four corners ``[4, 2]`` (x, y) metres, in ``CORNER_ORDER``."""
    g = grid or Grid()
    return np.array(
        [[g.x_min, g.y_min], [g.x_max, g.y_min], [g.x_max, g.y_max], [g.x_min, g.y_max]],
        dtype=np.float64,
    )


def _corners(pixel_corners) -> np.ndarray:
    try:
        c = np.array(pixel_corners, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"corners must be 4 (u, v) pixel pairs, got {pixel_corners!r}") from e
    if c.size == 8:
        c = c.reshape(4, 2)
    if c.shape != (4, 2):
        raise ValueError(f"corners must be 4 (u, v) pixel pairs, got shape {c.shape}")
    if not np.isfinite(c).all():
        raise ValueError("corners contain NaN or inf")
    return c


def _check_convex(c: np.ndarray) -> None:
    pts = c.astype(np.float32).reshape(-1, 1, 2)
    area = abs(cv2.contourArea(pts))
    if area < MIN_CORNER_AREA or not cv2.isContourConvex(pts):
        raise ValueError(
            f"the corners {c.round(1).tolist()} do not form a convex quadrilateral (area "
            f"{area:.1f} px²): give the workspace corners in the order {', '.join(CORNER_ORDER)}"
        )


def _image_size(image_size) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in image_size)
    except (TypeError, ValueError) as e:
        raise ValueError(f"image_size must be (width, height) pixels, got {image_size!r}") from e
    if w < 1 or h < 1 or (w, h) != tuple(image_size):
        raise ValueError(f"image_size must be positive integers (width, height), got {image_size}")
    return w, h


def _intrinsics(k) -> np.ndarray:
    k = np.array(k, dtype=np.float64)
    if k.shape != (3, 3) or not np.isfinite(k).all():
        raise ValueError(f"intrinsics must be a finite 3 × 3 camera matrix, got shape {k.shape}")
    if not (k[0, 0] > 0 and k[1, 1] > 0) or not np.allclose(k[2], [0, 0, 1]):
        raise ValueError("intrinsics must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
    return k


def _plane(p) -> np.ndarray:
    """``(a, b, c, d)`` scaled to a unit normal pointing to the camera's side of the table, so
    that ``a X + b Y + c Z + d`` is the height (m) of a camera-frame point above it."""
    p = np.array(p, dtype=np.float64).reshape(-1)
    norm = float(np.linalg.norm(p[:3])) if p.shape == (4,) else 0.0
    if p.shape != (4,) or not np.isfinite(p).all() or norm == 0:
        raise ValueError(f"table_plane must be 4 finite numbers (a, b, c, d), got {p.tolist()}")
    p = p / norm
    if abs(p[3]) < 1e-9:
        raise ValueError("table_plane passes through the camera centre")
    return p if p[3] > 0 else -p  # the camera (the origin) lies above the table


@dataclass(frozen=True, eq=False)
class Calibration:
    """``homography`` maps image pixels ``(u, v, 1)`` to table-frame ``(x, y, 1)`` metres on
    the table plane; it was made for ``grid`` from ``pixel_corners`` (``CORNER_ORDER``) in an
    image of ``image_size`` (width, height). ``intrinsics`` (3 × 3) and ``table_plane``
    (``a X + b Y + c Z + d`` = height above the table, camera frame: x right, y down, z
    forward) are needed for depth images only."""

    homography: np.ndarray
    grid: Grid
    image_size: tuple[int, int]
    pixel_corners: np.ndarray
    intrinsics: np.ndarray | None = None
    table_plane: np.ndarray | None = None

    @property
    def has_depth(self) -> bool:
        """Whether depth images can be read: intrinsics and table plane are known."""
        return self.intrinsics is not None and self.table_plane is not None

    # ---- checks ---------------------------------------------------------------------------

    def check_grid(self, grid: Grid) -> None:
        """Raise ``ValueError`` unless this calibration was made for ``grid``."""
        if grid != self.grid:
            raise ValueError(
                f"the calibration was made for the grid {self.grid.to_dict()}, not for "
                f"{grid.to_dict()}: calibrate again for this grid"
            )

    def check_image(self, image: np.ndarray, name: str = "image", channels: int | None = 3):
        """Raise ``ValueError`` unless ``image`` is ``[height, width(, channels)]`` of this
        calibration's image size."""
        w, h = self.image_size
        want = (h, w) if channels is None else (h, w, channels)
        shape = tuple(np.shape(image))
        if shape != want:
            raise ValueError(
                f"{name} has shape {shape}; the calibration expects {want} (a {w} × {h} image"
                + ("" if channels is None else f" with {channels} channels")
                + ")"
            )

    # ---- geometry -------------------------------------------------------------------------

    def homography_at(self, plane_height: float = 0.0) -> np.ndarray:
        """Image pixels to table-frame (x, y) for points ``plane_height`` metres above the
        table (the table itself at 0): an oblique camera sees the top of an object displaced
        away from it on the table plane, and this plane's homography puts it back."""
        if plane_height == 0:
            return self.homography
        if not math.isfinite(plane_height):
            raise ValueError(f"plane_height must be finite, got {plane_height}")
        if not self.has_depth:
            raise ValueError("plane_height needs a calibration with intrinsics and table_plane")
        n, d = self.table_plane[:3], self.table_plane[3]
        rays = cv2.undistortPoints(self.pixel_corners.reshape(-1, 1, 2), self.intrinsics, None)
        rays = np.c_[rays.reshape(-1, 2), np.ones(4)]
        on_table = rays * (-d / (rays @ n))[:, None]
        lifted = on_table + plane_height * n  # straight above the corners
        if np.any(lifted @ n + d >= d):
            raise ValueError(f"plane_height {plane_height} m is at or above the camera")
        zero = np.zeros(3)
        pixels, _ = cv2.projectPoints(lifted, zero, zero, self.intrinsics, None)
        h = cv2.getPerspectiveTransform(
            pixels.reshape(4, 2).astype(np.float32), workspace_corners(self.grid).astype(np.float32)
        )
        return h / h[2, 2]

    def warp_matrix(self, supersample: int = 1, plane_height: float = 0.0) -> np.ndarray:
        """Homography from image pixels to the pixels of the workspace image at
        ``supersample`` × the grid's resolution: column = grid axis j (world y), row = grid
        axis i (world x), so the warped image lands on the grid's ``[i, j]`` convention."""
        g = self.grid
        s = supersample / g.resolution
        to_pixels = np.array(
            [[0.0, s, -g.y_min * s - 0.5], [s, 0.0, -g.x_min * s - 0.5], [0.0, 0.0, 1.0]]
        )
        return to_pixels @ self.homography_at(plane_height)

    def image_to_table(self, pixels, plane_height: float = 0.0) -> np.ndarray:
        """Table-frame ``[N, 2]`` (x, y) metres of image pixels ``[N, 2]`` seen on the plane
        ``plane_height`` above the table."""
        p = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        return cv2.perspectiveTransform(p, self.homography_at(plane_height)).reshape(-1, 2)

    def table_to_image(self, xy, plane_height: float = 0.0) -> np.ndarray:
        """Image pixels ``[N, 2]`` of table-frame points ``[N, 2]`` at ``plane_height``."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 1, 2)
        h = np.linalg.inv(self.homography_at(plane_height))
        return cv2.perspectiveTransform(p, h).reshape(-1, 2)

    # ---- files ----------------------------------------------------------------------------

    def to_dict(self) -> dict:
        return {
            "corner_order": list(CORNER_ORDER),
            "pixel_corners": self.pixel_corners.tolist(),
            "image_size": list(self.image_size),
            "grid": self.grid.to_dict(),
            "homography": self.homography.tolist(),
            "intrinsics": None if self.intrinsics is None else self.intrinsics.tolist(),
            "table_plane": None if self.table_plane is None else self.table_plane.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> Calibration:
        """The calibration of ``to_dict``, validated again; a stored homography must agree
        with the corners."""
        try:
            calib = calibrate_from_corners(
                d["pixel_corners"],
                Grid.from_dict(d["grid"]),
                image_size=d["image_size"],
                intrinsics=d.get("intrinsics"),
                table_plane=d.get("table_plane"),
            )
        except (KeyError, TypeError) as e:
            raise ValueError(
                f"a calibration needs pixel_corners, grid and image_size; got keys {sorted(d)}"
            ) from e
        stored = d.get("homography")
        if stored is not None:
            h = np.array(stored, dtype=np.float64)
            if h.shape != (3, 3) or not np.allclose(
                h / h[2, 2], calib.homography, rtol=1e-6, atol=1e-9
            ):
                raise ValueError("the stored homography does not match the stored corners")
        return calib

    def save(self, path: str | os.PathLike) -> None:
        atomic_write_json(Path(path), self.to_dict())

    @classmethod
    def load(cls, path: str | os.PathLike) -> Calibration:
        """Read a calibration JSON file; unreadable or invalid files raise ``ValueError``."""
        if not Path(path).is_file():
            raise ValueError(f"calibration {path} does not exist")
        try:
            d = json.loads(Path(path).read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            raise ValueError(f"{path} is not a calibration: not a JSON file") from None
        if not isinstance(d, dict):
            raise ValueError(
                f"{path} is not a calibration: a calibration file holds one JSON object"
            )
        try:
            return cls.from_dict(d)
        except ValueError as e:
            raise ValueError(f"{path} is not a calibration nfd-calibrate wrote: {e}") from e


def calibrate_from_corners(
    pixel_corners,
    grid: Grid | None = None,
    *,
    image_size: tuple[int, int],
    intrinsics=None,
    table_plane=None,
) -> Calibration:
    """The calibration of an image in which the workspace corners appear at
    ``pixel_corners`` ``[4, 2]`` (u, v), given in ``CORNER_ORDER``: (x_min, y_min),
    (x_max, y_min), (x_max, y_max), (x_min, y_max) of ``grid``.

    The corners must lie in the ``image_size`` (width, height) image and form a convex
    quadrilateral. ``intrinsics`` and ``table_plane`` (both or neither) enable depth images.
    """
    g = grid or Grid()
    c = _corners(pixel_corners)
    w, h = _image_size(image_size)
    outside = ~((c[:, 0] >= -0.5) & (c[:, 0] <= w - 0.5) & (c[:, 1] >= -0.5) & (c[:, 1] <= h - 0.5))
    if outside.any():
        k = int(np.argmax(outside))
        raise ValueError(
            f"corner {k} {CORNER_ORDER[k]} at ({c[k, 0]:.1f}, {c[k, 1]:.1f}) lies outside the "
            f"{w} × {h} image"
        )
    _check_convex(c)
    if (intrinsics is None) != (table_plane is None):
        raise ValueError("depth needs both intrinsics and table_plane (or neither)")
    k_mat = None if intrinsics is None else _intrinsics(intrinsics)
    plane = None if table_plane is None else _plane(table_plane)
    homography = cv2.getPerspectiveTransform(
        c.astype(np.float32), workspace_corners(g).astype(np.float32)
    )
    homography = homography / homography[2, 2]
    if not (np.isfinite(homography).all() and math.isfinite(np.linalg.cond(homography))):
        raise ValueError("the corners give no invertible homography")  # pragma: no cover
    return Calibration(homography, g, (w, h), c, k_mat, plane)
