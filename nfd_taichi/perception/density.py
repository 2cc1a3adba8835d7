"""The density field of a camera image: warp to the workspace rectangle, threshold the objects'
colour (and their height above the table, with depth), pool to the grid.

The field has the simulated field's meaning: the fraction of each grid pixel covered by
objects, ``[H, W]`` float32 in [0, 1] with the grid's ``[i, j]`` = (x, y) convention.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..grid import Grid
from .calibration import Calibration

# OpenCV HSV units (H 0-179, S and V 0-255): the orange of the simulated objects
# (``sim.bodies.OBJECT_RGBA``, hue 11) in light and in shadow, not the grey table
OBJECT_HSV = ((3, 120, 40), (22, 255, 255))
MIN_HEIGHT = 0.002  # m above the table: lower is the table itself, within depth noise


def _hsv_range(color) -> tuple[np.ndarray, np.ndarray]:
    try:
        lo, hi = (np.array(c, dtype=np.float64) for c in color)
    except (TypeError, ValueError) as e:
        raise ValueError(f"color must be ((h, s, v), (h, s, v)) bounds, got {color!r}") from e
    top = np.array([179, 255, 255])
    if lo.shape != (3,) or hi.shape != (3,) or (lo < 0).any() or (hi > top).any():
        raise ValueError(
            f"color bounds must be (h, s, v) with h in 0-179 and s, v in 0-255, got {color!r}"
        )
    if (lo[1:] > hi[1:]).any():
        raise ValueError(f"color: the lower saturation and value exceed the upper ({color!r})")
    return lo.astype(np.uint8), hi.astype(np.uint8)


def color_mask(rgb: np.ndarray, color=OBJECT_HSV) -> np.ndarray:
    """uint8 mask (255 = object colour) of an RGB image; a lower hue above the upper one
    wraps round red (e.g. ``((170, ...), (10, ...))``)."""
    lo, hi = _hsv_range(color)
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    if lo[0] <= hi[0]:
        return cv2.inRange(hsv, lo, hi)
    upper = cv2.inRange(hsv, lo, np.array([179, hi[1], hi[2]], np.uint8))
    lower = cv2.inRange(hsv, np.array([0, lo[1], lo[2]], np.uint8), hi)
    return cv2.bitwise_or(upper, lower)


def height_above_table(depth: np.ndarray, calibration: Calibration) -> np.ndarray:
    """Height (m) above the table plane of each pixel's point, float32 ``[H, W]``; NaN where
    the depth (metres along the optical axis, 0 = no reading) is missing."""
    if not calibration.has_depth:
        raise ValueError("a depth image needs a calibration with intrinsics and table_plane")
    calibration.check_image(depth, "depth", channels=None)
    z = np.asarray(depth, dtype=np.float64)
    w, h = calibration.image_size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pixels = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    rays = cv2.undistortPoints(pixels, calibration.intrinsics, None).reshape(h, w, 2)
    a, b, c, d = calibration.table_plane
    height = z * (a * rays[..., 0] + b * rays[..., 1] + c) + d
    height[~(np.isfinite(z) & (z > 0))] = np.nan
    return height.astype(np.float32)


def density_from_image(
    rgb: np.ndarray,
    calibration: Calibration,
    grid: Grid | None = None,
    *,
    depth: np.ndarray | None = None,
    color=OBJECT_HSV,
    min_height: float = MIN_HEIGHT,
    plane_height: float = 0.0,
    supersample: int = 4,
    allow_empty: bool = False,
) -> np.ndarray:
    """Density field ``[H, W]`` float32 in [0, 1] of an RGB image (uint8 ``[h, w, 3]``).

    The image is warped by the calibration's homography onto the workspace at
    ``supersample`` × the grid's resolution, its pixels of the ``color`` HSV range (and, with
    ``depth`` in metres, at least ``min_height`` above the table) count as object, and each
    grid pixel gets the fraction of its fine pixels that do. A field with no object pixel
    raises ``ValueError`` unless ``allow_empty``.
    """
    g = grid or Grid()
    calibration.check_grid(g)
    rgb = np.asarray(rgb)
    calibration.check_image(rgb, "rgb")
    if rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be uint8 (0-255), got {rgb.dtype}")
    if int(supersample) != supersample or supersample < 1:
        raise ValueError(f"supersample must be a positive integer, got {supersample}")
    rows, cols = (k * int(supersample) for k in g.shape)
    warp = calibration.warp_matrix(int(supersample), plane_height)
    # out-of-image parts of the workspace come out black: not the object colour
    warped = cv2.warpPerspective(rgb, warp, (cols, rows), flags=cv2.INTER_LINEAR)
    mask = color_mask(warped, color)
    if depth is not None:
        if not (np.isfinite(min_height) and min_height >= 0):
            raise ValueError(
                f"min_height must be a non-negative number of metres, got {min_height}"
            )
        height = height_above_table(depth, calibration)
        # nearest: a blend of an object's top and the table behind it is neither
        high = cv2.warpPerspective(
            height, warp, (cols, rows), flags=cv2.INTER_NEAREST, borderValue=float("nan")
        )
        with np.errstate(invalid="ignore"):
            mask[~(high >= min_height)] = 0
    if not allow_empty and not mask.any():
        raise ValueError(
            f"no pixel of the workspace has the object colour HSV {tuple(color[0])}-"
            f"{tuple(color[1])}"
            + (f" at {min_height} m or more above the table" if depth is not None else "")
            + ": the field is empty (check the colour range, the lighting and the calibration)"
        )
    field = cv2.resize(mask.astype(np.float32) / 255.0, g.shape[::-1], interpolation=cv2.INTER_AREA)
    return np.clip(field, 0.0, 1.0).astype(np.float32)
