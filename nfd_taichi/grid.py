"""The square workspace grid shared by every part of the toolkit.

Axis convention (used everywhere, tested in ``tests/test_grid.py``):
image index ``[..., i, j]`` — axis -2 (row ``i``) runs along world **x**, axis -1 (column
``j``) along world **y**. Pixel ``(i, j)`` has its centre at
``x = x_min + (i + 0.5) * resolution``, ``y = y_min + (j + 0.5) * resolution``.
To show a field with world x to the right and y up, plot ``field.T`` with ``origin="lower"``
(``Grid.extent`` gives matplotlib's extent for that).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class Grid:
    """Square workspace of side ``size`` metres, ``n`` × ``n`` pixels, centred at ``center``."""

    size: float = 0.4
    n: int = 64
    center: tuple[float, float] = (0.5, 0.0)

    def __post_init__(self) -> None:
        if not (self.size > 0 and np.isfinite(self.size)):
            raise ValueError(
                f"Grid size must be a positive finite number of metres, got {self.size}"
            )
        if int(self.n) != self.n or self.n < 2:
            raise ValueError(f"Grid n must be an integer >= 2, got {self.n}")
        object.__setattr__(self, "center", (float(self.center[0]), float(self.center[1])))

    @property
    def shape(self) -> tuple[int, int]:
        return (self.n, self.n)

    @property
    def resolution(self) -> float:
        """Pixel side in metres."""
        return self.size / self.n

    @property
    def x_min(self) -> float:
        return self.center[0] - self.size / 2

    @property
    def y_min(self) -> float:
        return self.center[1] - self.size / 2

    @property
    def x_max(self) -> float:
        return self.center[0] + self.size / 2

    @property
    def y_max(self) -> float:
        return self.center[1] + self.size / 2

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """matplotlib ``imshow(field.T, origin="lower", extent=grid.extent)``."""
        return (self.x_min, self.x_max, self.y_min, self.y_max)

    def pixel_centers(
        self, dtype: torch.dtype = torch.float32
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """World coordinates ``(X, Y)`` of every pixel centre, each ``[n, n]`` (indexing ``ij``)."""
        c = (torch.arange(self.n, dtype=dtype) + 0.5) * self.resolution
        return torch.meshgrid(c + self.x_min, c + self.y_min, indexing="ij")

    def world_to_pixel(self, xy: np.ndarray | torch.Tensor):
        """Continuous pixel coordinates ``(i, j)`` of world points ``[..., 2]``; centres at +0.5."""
        offset = (
            xy.new_tensor([self.x_min, self.y_min])
            if torch.is_tensor(xy)
            else np.array([self.x_min, self.y_min])
        )
        return (xy - offset) / self.resolution

    def pixel_to_world(self, ij: np.ndarray | torch.Tensor):
        """World coordinates of continuous pixel coordinates ``[..., 2]`` (inverse of world_to_pixel)."""
        offset = (
            ij.new_tensor([self.x_min, self.y_min])
            if torch.is_tensor(ij)
            else np.array([self.x_min, self.y_min])
        )
        return ij * self.resolution + offset

    def contains(self, xy: np.ndarray | torch.Tensor, margin: float = 0.0):
        """Boolean ``[...]``: whether world points ``[..., 2]`` lie inside the workspace."""
        x, y = xy[..., 0], xy[..., 1]
        return (
            (x >= self.x_min + margin)
            & (x <= self.x_max - margin)
            & (y >= self.y_min + margin)
            & (y <= self.y_max - margin)
        )

    def box_mask(self, center: tuple[float, float], half_size: tuple[float, float]) -> torch.Tensor:
        """Boolean ``[n, n]`` mask of pixels whose centres lie in an axis-aligned box (metres)."""
        X, Y = self.pixel_centers(torch.float64)
        return ((X - center[0]).abs() <= half_size[0]) & ((Y - center[1]).abs() <= half_size[1])

    def disk_mask(self, center: tuple[float, float], radius: float) -> torch.Tensor:
        """Boolean ``[n, n]`` mask of pixels whose centres lie within ``radius`` of ``center``."""
        X, Y = self.pixel_centers(torch.float64)
        return (X - center[0]) ** 2 + (Y - center[1]) ** 2 <= radius**2

    def check_field(self, field: torch.Tensor, name: str = "field") -> None:
        """Raise ``ValueError`` unless ``field`` ends in this grid's ``[n, n]``."""
        if field.dim() < 2 or tuple(field.shape[-2:]) != self.shape:
            raise ValueError(
                f"{name} must end in the grid shape {self.shape}, got shape {tuple(field.shape)}"
            )

    def to_dict(self) -> dict:
        return {"size": self.size, "n": self.n, "center": list(self.center)}

    @classmethod
    def from_dict(cls, d: dict) -> Grid:
        return cls(size=float(d["size"]), n=int(d["n"]), center=tuple(d["center"]))


__all__ = ["Grid", "asdict"]
