"""The one look of every figure the repository writes: a colour-blind-safe palette
(Okabe–Ito) with a line style and marker per colour, at most ``MAX_LINES`` lines a panel,
legend labels in words, and a modest resolution so the PNGs stay small."""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

from ..atomic_io import atomic_write

# Okabe & Ito (2008), ordered so the first colours are the most distinct on white; the
# yellow reads worst on white and comes last
PALETTE = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#000000",
           "#F0E442")  # fmt: skip
LINESTYLES = ("-", "--", "-.", ":")
MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")
MAX_LINES = len(PALETTE)
DPI = 90

# named colours for what is not a series: goal zones, obstacles, objects, a planned push
GOAL, OBSTACLE, OBJECTS, PUSH = PALETTE[2], PALETTE[1], PALETTE[4], PALETTE[0]

# the search planners in words, as figures title them
PLANNER_LABELS = {"rs": "NFD-RS", "opt": "NFD-Opt", "curve": "NFD-Curve"}

_HASH = re.compile(r"\s*\[[0-9a-f]{8}\]")  # the weights tag ``record_model`` appends

T = TypeVar("T")


def series_style(i: int) -> dict[str, Any]:
    """Colour, line style and marker of the ``i``-th line of a panel (``i < MAX_LINES``):
    each differs from every other line's in colour, and in line style from its neighbours'."""
    if not 0 <= i < MAX_LINES:
        raise ValueError(f"a panel draws at most {MAX_LINES} lines, not line {i + 1}")
    return {"color": PALETTE[i], "linestyle": LINESTYLES[i % len(LINESTYLES)],
            "marker": MARKERS[i]}  # fmt: skip


def planner_label(planner: str) -> str:
    """``PLANNER_LABELS[planner]``; ``ValueError`` for a planner without a search."""
    if planner not in PLANNER_LABELS:
        raise ValueError(f"planner {planner!r}: expected one of {list(PLANNER_LABELS)}")
    return PLANNER_LABELS[planner]


def strip_hash(text: str) -> str:
    """``text`` without its weights tags (``NFD 8/16 [07d4d4be]`` -> ``NFD 8/16``)."""
    return _HASH.sub("", text).strip()


def panels_of(items: Sequence[T], family: Callable[[T], str], limit: int = MAX_LINES
              ) -> list[tuple[list[str], list[T]]]:  # fmt: skip
    """``items`` (one panel's lines, more than ``limit`` of them) split into panels of at most
    ``limit``: whole families together where they fit, a larger family in even parts. Returns
    each panel's family names and items, families in their first item's order."""
    groups: dict[str, list[T]] = {}
    for it in items:
        groups.setdefault(family(it), []).append(it)
    parts: list[tuple[str, list[T]]] = []
    for name, members in groups.items():
        n = -(-len(members) // limit)
        size = -(-len(members) // n)
        parts += [(name, members[k : k + size]) for k in range(0, len(members), size)]
    panels: list[tuple[list[str], list[T]]] = []
    for name, members in parts:  # first fit: each part joins the first panel with room
        room = [p for p in panels if len(p[1]) + len(members) <= limit]
        if room:
            room[0][0].append(name)
            room[0][1].extend(members)
        else:
            panels.append(([name], list(members)))
    return panels


def pyplot():
    """``matplotlib.pyplot`` on the file-only backend, with the shared font sizes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"font.size": 8, "axes.titlesize": 9, "legend.fontsize": 7,
                         "axes.grid": True, "grid.alpha": 0.3, "legend.frameon": False})  # fmt: skip
    return plt


def save_figure(fig, path: str | Path, dpi: int = DPI) -> None:
    """Write ``fig`` as a PNG atomically and close it."""
    import matplotlib.pyplot as plt

    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi,
                                               bbox_inches="tight"), ".png")  # fmt: skip
    plt.close(fig)


def draw_scene(ax, field, grid, goals: Sequence[dict], obstacle=None, goal_width: float = 1.2
               ) -> None:  # fmt: skip
    """A field panel: ``field [H, W]`` in grey (x across, y up), the ``obstacle`` mask
    ``[H, W]`` (or None) in red, each goal zone's outline, the workspace's limits, no ticks."""
    import numpy as np
    from matplotlib.patches import Rectangle

    ax.imshow(np.asarray(field).T, origin="lower", extent=grid.extent, cmap="Greys", vmin=0,
              vmax=1)  # fmt: skip
    if obstacle is not None and np.asarray(obstacle).any():
        solid = np.ma.masked_where(np.asarray(obstacle).T < 0.5, np.ones(grid.shape).T)
        ax.imshow(solid, origin="lower", extent=grid.extent, cmap="Reds", vmin=0, vmax=1.5,
                  alpha=0.8)  # fmt: skip
    for g in goals:
        (cx, cy), (hx, hy) = g["center"], g["half_size"]
        ax.add_patch(Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, fill=False, ec=GOAL,
                               lw=goal_width))  # fmt: skip
    ax.set_xlim(grid.x_min, grid.x_max)
    ax.set_ylim(grid.y_min, grid.y_max)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.grid(False)
