"""Image files of the perception path: RGB photos (any format OpenCV reads) and depth images
(``.npy`` in metres, or 16-bit PNG in millimetres as RGB-D cameras save them)."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from ..atomic_io import atomic_write


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """uint8 RGB ``[h, w, 3]`` of an 8-bit colour image file (an alpha channel is dropped)."""
    if not Path(path).is_file():
        raise ValueError(f"image {path} does not exist")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{path} is not an image: OpenCV reads no image format from it")
    if img.dtype != np.uint8:
        raise ValueError(f"{path}: an 8-bit colour image is needed, got {img.dtype} pixels")
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        channels = 1 if img.ndim == 2 else img.shape[2]
        raise ValueError(f"{path}: a colour (RGB) image is needed, got {channels} channel(s)")
    code = cv2.COLOR_BGR2RGB if img.shape[2] == 3 else cv2.COLOR_BGRA2RGB
    return cv2.cvtColor(img, code)


def check_image_suffix(path: str | os.PathLike) -> None:
    """``ValueError`` unless OpenCV writes images of ``path``'s format (its suffix; none:
    PNG), checked before a command writes anything."""
    suffix = Path(path).suffix or ".png"
    if not cv2.haveImageWriter(f"x{suffix}"):
        raise ValueError(f"{path}: OpenCV cannot write {suffix} images (use .png or .jpg)")


def write_rgb(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """Write uint8 RGB ``[h, w, 3]`` as an image file of the path's format (PNG: lossless)."""
    suffix = Path(path).suffix or ".png"
    check_image_suffix(path)
    ok, data = cv2.imencode(suffix, cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError(f"{path}: OpenCV cannot write {suffix} images")
    atomic_write(path, lambda tmp: Path(tmp).write_bytes(data.tobytes()), suffix)


def read_depth(path: str | os.PathLike) -> np.ndarray:
    """float32 depth ``[h, w]`` in metres along the optical axis (0 = no reading)."""
    path = Path(path)
    if path.suffix == ".npy":
        try:
            depth = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise ValueError(f"{path}: not a readable .npy depth image ({e})") from e
        if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.number):
            raise ValueError(f"{path}: a depth image is a 2-d array of metres, got {depth.shape}")
        return depth.astype(np.float32)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2 or img.dtype != np.uint16:
        raise ValueError(f"{path}: a depth image is .npy (metres) or a 16-bit PNG (millimetres)")
    return img.astype(np.float32) / 1000.0
