"""Orthographic top-down segmentation render of the workspace, pooled into a density field.

The camera looks straight down with its image "up" along world -x, so image row ``i`` runs
along +x and column ``j`` along +y: the render lands on the grid's ``[i, j]`` convention
without flips (checked with a marker object in tests/test_sim.py).
"""

from __future__ import annotations

import numpy as np
import pybullet as pb
from pybullet_utils.bullet_client import BulletClient

from ..grid import Grid

CAMERA_HEIGHT = 1.0
NEAR, FAR = 0.5, 1.5


def orthographic_projection(left: float, right: float, bottom: float, top: float) -> list[float]:
    """OpenGL orthographic projection of the camera-space rectangle, column-major (pybullet's
    layout); pybullet only offers perspective matrices."""
    n, f = NEAR, FAR
    return [
        2.0 / (right - left), 0, 0, 0,
        0, 2.0 / (top - bottom), 0, 0,
        0, 0, -2.0 / (f - n), 0,
        -(right + left) / (right - left), -(top + bottom) / (top - bottom), -(f + n) / (f - n), 1,
    ]  # fmt: skip


class TopDownCamera:
    """Renders grid pixels at ``supersample`` × the grid resolution and pools to ``[H, W]``.

    Only the grid-aligned window around the given object centres is rendered (the rest is
    empty by construction), which is several times cheaper than the whole workspace."""

    def __init__(self, grid: Grid, supersample: int = 4) -> None:
        if int(supersample) != supersample or supersample < 1:
            raise ValueError(f"supersample must be a positive integer, got {supersample}")
        self.grid = grid
        self.supersample = int(supersample)
        cx, cy = grid.center
        # image "up" = world -x: rows run along +x, columns along +y (the grid's [i, j])
        self.view = pb.computeViewMatrix(
            cameraEyePosition=[cx, cy, CAMERA_HEIGHT],
            cameraTargetPosition=[cx, cy, 0.0],
            cameraUpVector=[-1.0, 0.0, 0.0],
        )

    def window(self, centers_xy: np.ndarray | None, radius: float) -> tuple[int, int, int, int]:
        """Grid pixel window ``(i0, i1, j0, j1)`` covering every object of that ``radius``."""
        h, w = self.grid.shape
        if centers_xy is None:
            return 0, h, 0, w
        xy = np.asarray(centers_xy, dtype=np.float64).reshape(-1, 2)
        if len(xy) == 0 or not np.isfinite(xy).all():
            return 0, h, 0, w
        r = radius / self.grid.resolution + 1.0
        ij = self.grid.world_to_pixel(xy)
        n = np.array([h, w])
        lo = np.clip(np.floor(ij.min(axis=0) - r), 0, n).astype(int)
        hi = np.clip(np.ceil(ij.max(axis=0) + r), 0, n).astype(int)
        return int(lo[0]), int(hi[0]), int(lo[1]), int(hi[1])

    def segmentation(
        self, client: BulletClient, window: tuple[int, int, int, int] | None = None
    ) -> np.ndarray:
        """Body id seen at each fine pixel of a grid window, ``[rows·ss, cols·ss]``."""
        g, ss = self.grid, self.supersample
        i0, i1, j0, j1 = window or (0, g.shape[0], 0, g.shape[1])
        res, (cx, cy) = g.resolution, g.center
        x0, x1 = g.x_min + i0 * res - cx, g.x_min + i1 * res - cx
        y0, y1 = g.y_min + j0 * res - cy, g.y_min + j1 * res - cy
        # camera right = world +y, camera up = world -x
        proj = orthographic_projection(y0, y1, -x1, -x0)
        rows, cols = (i1 - i0) * ss, (j1 - j0) * ss
        _, _, _, _, seg = client.getCameraImage(
            cols,
            rows,
            viewMatrix=self.view,
            projectionMatrix=proj,
            renderer=pb.ER_TINY_RENDERER,
            shadow=0,
        )
        return np.asarray(seg, dtype=np.int64).reshape(rows, cols)

    def density(
        self,
        client: BulletClient,
        body_ids: list[int] | np.ndarray,
        centers_xy: np.ndarray | None = None,
        radius: float = 0.0,
    ) -> np.ndarray:
        """Covered fraction of each grid pixel by the given bodies, float32 ``[H, W]``.

        With ``centers_xy`` (the bodies' centres) and ``radius`` (their largest half
        extent), only the window around them is rendered."""
        g, ss = self.grid, self.supersample
        out = np.zeros(g.shape, dtype=np.float32)
        i0, i1, j0, j1 = self.window(centers_xy, radius)
        if i1 <= i0 or j1 <= j0:
            return out
        seg = self.segmentation(client, (i0, i1, j0, j1))
        covered = np.isin(seg, np.asarray(body_ids, dtype=np.int64))
        h, w = i1 - i0, j1 - j0
        out[i0:i1, j0:j1] = covered.reshape(h, ss, w, ss).mean(axis=(1, 3), dtype=np.float64)
        return out
