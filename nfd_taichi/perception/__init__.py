"""From a camera image to the density field (the real-robot path): a ``Calibration`` of the
camera against the workspace rectangle (``calibration``), the field of an RGB(-D) image
(``density``) and the image files (``images``). OpenCV only; no pybullet, no torch."""

from .calibration import CORNER_ORDER, Calibration, calibrate_from_corners, workspace_corners
from .density import MIN_HEIGHT, OBJECT_HSV, color_mask, density_from_image, height_above_table
from .images import read_depth, read_rgb, write_rgb

__all__ = [
    "CORNER_ORDER",
    "MIN_HEIGHT",
    "OBJECT_HSV",
    "Calibration",
    "calibrate_from_corners",
    "color_mask",
    "density_from_image",
    "height_above_table",
    "read_depth",
    "read_rgb",
    "workspace_corners",
    "write_rgb",
]
