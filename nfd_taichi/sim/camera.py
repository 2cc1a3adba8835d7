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


def orthographic_projection(half_width: float, half_height: float) -> list[float]:
    """OpenGL orthographic projection, column-major (pybullet's layout); pybullet only
    offers perspective matrices."""
    n, f = NEAR, FAR
    return [
        1.0 / half_width, 0, 0, 0,
        0, 1.0 / half_height, 0, 0,
        0, 0, -2.0 / (f - n), 0,
        0, 0, -(f + n) / (f - n), 1,
    ]  # fmt: skip


class TopDownCamera:
    """Renders the grid's square at ``supersample`` × its resolution and pools to ``[n, n]``."""

    def __init__(self, grid: Grid, supersample: int = 4) -> None:
        if int(supersample) != supersample or supersample < 1:
            raise ValueError(f"supersample must be a positive integer, got {supersample}")
        self.grid = grid
        self.supersample = int(supersample)
        cx, cy = grid.center
        self.view = pb.computeViewMatrix(
            cameraEyePosition=[cx, cy, CAMERA_HEIGHT],
            cameraTargetPosition=[cx, cy, 0.0],
            cameraUpVector=[-1.0, 0.0, 0.0],
        )
        self.projection = orthographic_projection(grid.size / 2, grid.size / 2)

    @property
    def pixels(self) -> int:
        return self.grid.n * self.supersample

    def segmentation(self, client: BulletClient) -> np.ndarray:
        """Body id seen at each fine pixel, ``[n·ss, n·ss]`` int (-1 = background)."""
        m = self.pixels
        _, _, _, _, seg = client.getCameraImage(
            m,
            m,
            viewMatrix=self.view,
            projectionMatrix=self.projection,
            renderer=pb.ER_TINY_RENDERER,
            shadow=0,
        )
        return np.asarray(seg, dtype=np.int64).reshape(m, m)

    def density(self, client: BulletClient, body_ids: list[int] | np.ndarray) -> np.ndarray:
        """Covered fraction of each grid pixel by the given bodies, float32 ``[n, n]``."""
        seg = self.segmentation(client)
        covered = np.isin(seg, np.asarray(body_ids, dtype=np.int64))
        n, ss = self.grid.n, self.supersample
        return covered.reshape(n, ss, n, ss).mean(axis=(1, 3), dtype=np.float64).astype(np.float32)
