"""The rectangular workspace grid shared by every part of the toolkit (square by default).

Axis convention (used everywhere, tested in ``tests/test_grid.py``):
image index ``[..., i, j]`` — axis -2 (row ``i``, ``H`` rows) runs along world **x**, axis -1
(column ``j``, ``W`` columns) along world **y**. Pixel ``(i, j)`` has its centre at
``x = x_min + (i + 0.5) * resolution``, ``y = y_min + (j + 0.5) * resolution``.
To show a field with world x to the right and y up, plot ``field.T`` with ``origin="lower"``
(``Grid.extent`` gives matplotlib's extent for that).

Pixels are square: one ``resolution`` for both axes. A square grid is ``Grid(size, n)``; a
rectangle ``Grid(size=(size_x, size_y), n=(H, W))`` or ``Grid.rect(size_x, size_y,
resolution)``. Square grids store plain numbers, so ``to_dict`` of a square grid is
``{"size": s, "n": n, "center": [x, y]}`` whichever way it was made.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch

# relative tolerance on "the same pixel side" and "a whole number of pixels": sizes such as
# 0.6 m at 6.25 mm pixels are not exact in binary floating point
_REL_TOL = 1e-9


def _pair(value, name: str) -> tuple:
    """``value`` as a pair: a number stands for both axes."""
    if isinstance(value, (list, tuple, np.ndarray)):
        if len(value) != 2:
            raise ValueError(f"Grid {name} must be a number or an (x, y) pair, got {value!r}")
        return tuple(value)
    return (value, value)


@dataclass(frozen=True)
class Grid:
    """Workspace of ``size`` metres (one side, or ``(size_x, size_y)``) split into ``n`` pixels
    a side (or ``(H, W)``: rows along x, columns along y), centred at ``center``."""

    size: float | tuple[float, float] = 0.4
    n: int | tuple[int, int] = 64
    center: tuple[float, float] = (0.5, 0.0)

    def __post_init__(self) -> None:
        sizes, ns = _pair(self.size, "size"), _pair(self.n, "n")
        try:
            sizes_ok = all(s > 0 and np.isfinite(s) for s in sizes)
            ns_ok = all(int(k) == k and k >= 2 for k in ns)
        except (TypeError, ValueError):
            sizes_ok = ns_ok = False
        if not sizes_ok:
            raise ValueError(
                f"Grid size must be a positive finite number of metres, got {self.size}"
            )
        if not ns_ok:
            raise ValueError(f"Grid n must be an integer >= 2, got {self.n}")
        (sx, sy), (h, w) = (float(s) for s in sizes), (int(k) for k in ns)
        if not math.isclose(sx / h, sy / w, rel_tol=_REL_TOL):
            raise ValueError(
                f"Grid pixels must be square: {sx:g} m / {h} px along x is {sx / h:.6g} m but "
                f"{sy:g} m / {w} px along y is {sy / w:.6g} m"
            )
        if sx == sy and h == w:
            # a square keeps plain numbers (as given): equal to, and the same dict as,
            # Grid(size, n), the form stored in checkpoints, records and run keys
            if isinstance(self.size, (list, tuple, np.ndarray)):
                object.__setattr__(self, "size", sx)
            if isinstance(self.n, (list, tuple, np.ndarray)):
                object.__setattr__(self, "n", h)
        else:
            object.__setattr__(self, "size", (sx, sy))
            object.__setattr__(self, "n", (h, w))
        object.__setattr__(self, "center", (float(self.center[0]), float(self.center[1])))

    @classmethod
    def rect(
        cls,
        size_x: float,
        size_y: float,
        resolution: float,
        center: tuple[float, float] = (0.5, 0.0),
    ) -> Grid:
        """A ``size_x × size_y`` metre workspace of ``resolution`` metre pixels; each side must
        be a whole number of pixels (``ValueError`` otherwise)."""
        if not (resolution > 0 and math.isfinite(resolution)):
            raise ValueError(
                f"Grid resolution must be a positive number of metres, got {resolution}"
            )
        counts = []
        for name, side in (("size_x", size_x), ("size_y", size_y)):
            if not (side > 0 and math.isfinite(side)):
                raise ValueError(f"Grid {name} must be a positive number of metres, got {side}")
            k = side / resolution
            if abs(k - round(k)) > _REL_TOL * max(1.0, k) or round(k) < 2:
                raise ValueError(
                    f"Grid {name} {side:g} m is not a whole number (>= 2) of "
                    f"{resolution:g} m pixels ({k:.4g})"
                )
            counts.append(int(round(k)))
        return cls(size=(float(size_x), float(size_y)), n=tuple(counts), center=center)

    def with_sides(self, size_x: float, size_y: float) -> Grid:
        """A ``size_x × size_y`` metre workspace of this grid's resolution and centre (a
        model's training grid gives the tables it runs on); ``ValueError`` unless each side
        is a whole number of its pixels."""
        return Grid.rect(size_x, size_y, self.resolution, self.center)

    @property
    def is_square(self) -> bool:
        return not isinstance(self.n, tuple)

    @property
    def sides(self) -> tuple[float, float]:
        """Side lengths ``(size_x, size_y)`` in metres."""
        return self.size if isinstance(self.size, tuple) else (self.size, self.size)

    @property
    def size_x(self) -> float:
        return self.sides[0]

    @property
    def size_y(self) -> float:
        return self.sides[1]

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)``: rows along world x, columns along world y."""
        return self.n if isinstance(self.n, tuple) else (self.n, self.n)

    @property
    def resolution(self) -> float:
        """Pixel side in metres (the same along both axes)."""
        return self.size_x / self.shape[0]

    @property
    def x_min(self) -> float:
        return self.center[0] - self.size_x / 2

    @property
    def y_min(self) -> float:
        return self.center[1] - self.size_y / 2

    @property
    def x_max(self) -> float:
        return self.center[0] + self.size_x / 2

    @property
    def y_max(self) -> float:
        return self.center[1] + self.size_y / 2

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """matplotlib ``imshow(field.T, origin="lower", extent=grid.extent)``."""
        return (self.x_min, self.x_max, self.y_min, self.y_max)

    def same_resolution(self, other: Grid) -> bool:
        """Whether ``other`` has this grid's pixel side (up to float rounding)."""
        return math.isclose(self.resolution, other.resolution, rel_tol=_REL_TOL)

    def pixel_centers(
        self, dtype: torch.dtype = torch.float32
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """World coordinates ``(X, Y)`` of every pixel centre, each ``[H, W]`` (indexing ``ij``)."""
        h, w = self.shape
        cx = (torch.arange(h, dtype=dtype) + 0.5) * self.resolution
        cy = (torch.arange(w, dtype=dtype) + 0.5) * self.resolution
        return torch.meshgrid(cx + self.x_min, cy + self.y_min, indexing="ij")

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
        """Boolean ``[H, W]`` mask of pixels whose centres lie in an axis-aligned box (metres)."""
        X, Y = self.pixel_centers(torch.float64)
        return ((X - center[0]).abs() <= half_size[0]) & ((Y - center[1]).abs() <= half_size[1])

    def disk_mask(self, center: tuple[float, float], radius: float) -> torch.Tensor:
        """Boolean ``[H, W]`` mask of pixels whose centres lie within ``radius`` of ``center``."""
        X, Y = self.pixel_centers(torch.float64)
        return (X - center[0]) ** 2 + (Y - center[1]) ** 2 <= radius**2

    def check_field(self, field: torch.Tensor, name: str = "field") -> None:
        """Raise ``ValueError`` unless ``field`` ends in this grid's ``[H, W]``."""
        if field.dim() < 2 or tuple(field.shape[-2:]) != self.shape:
            raise ValueError(
                f"{name} must end in the grid shape {self.shape}, got shape {tuple(field.shape)}"
            )

    def to_dict(self) -> dict:
        """``{"size", "n", "center"}``: numbers for a square grid, ``[x, y]`` and ``[H, W]``
        lists for a rectangle."""
        if self.is_square:
            return {"size": self.size, "n": self.n, "center": list(self.center)}
        return {"size": list(self.sides), "n": list(self.shape), "center": list(self.center)}

    @classmethod
    def from_dict(cls, d: dict) -> Grid:
        """The grid of ``to_dict`` (square or rectangular)."""

        def num(v, kind):
            return tuple(kind(x) for x in v) if isinstance(v, (list, tuple)) else kind(v)

        return cls(size=num(d["size"], float), n=num(d["n"], int), center=tuple(d["center"]))


__all__ = ["Grid", "asdict"]
