"""Pictures of a pushing episode: a PNG of fields, goals and executed pushes, and a GIF.

Both take the record of ``evaluation.episode.run_episode`` (with ``keep_frames=True`` for the GIF) and
write atomically (temp file in the target folder, then ``os.replace``).
"""

from __future__ import annotations

import os

import numpy as np

from ..atomic_io import atomic_write
from ..grid import Grid
from .figure_style import GOAL, OBJECTS, OBSTACLE, PUSH


def panel_inches(grid: Grid, longer: float = 4.2) -> tuple[float, float]:
    """Width and height (inches) of a panel showing ``grid`` with x across and y up: the
    workspace's aspect, its longer side ``longer`` inches."""
    sx, sy = grid.sides
    return longer * sx / max(sx, sy), longer * sy / max(sx, sy)


def save_episode_figure(record: dict, grid: Grid, path: str | os.PathLike) -> None:
    """Initial and final field with the goal zones, obstacles and every executed push (in
    the shared figure style; the pushes' colour runs from the first to the last)."""
    from matplotlib.patches import Circle, Rectangle

    from .figure_style import pyplot, save_figure

    plt = pyplot()

    frames = record.get("frames")
    w, h = panel_inches(grid)
    fig, axes = plt.subplots(1, 2, figsize=(2 * w + 0.6, h + 0.4))  # 9 × 4.6 for a square
    titles = ("start", f"after {len(record['pushes'])} pushes")
    for ax, title, idx in zip(axes, titles, (0, -1), strict=True):
        if frames:
            ax.imshow(
                np.asarray(frames[idx]).T,
                origin="lower",
                extent=grid.extent,
                cmap="Greys",
                vmin=0,
                vmax=1,
            )
        for g in record["goals"]:
            (cx, cy), (hx, hy) = g["center"], g["half_size"]
            ax.add_patch(Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, fill=False, ec=GOAL, lw=2))
        for o in record["scene"].get("obstacles", []):
            if o.get("shape") == "cylinder":
                ax.add_patch(Circle(o["center"], o["radius"], color=OBSTACLE, alpha=0.6))
        cmap = plt.get_cmap("viridis")
        n = max(len(record["pushes"]), 1)
        for k, p in enumerate(record["pushes"]):
            w = np.asarray(p["waypoints"])
            ax.plot(w[:, 0], w[:, 1], "-", color=cmap(k / n), lw=1.5)
            ax.plot(w[0, 0], w[0, 1], "o", color=cmap(k / n), ms=3)
        obj = np.asarray(
            record["initial"]["object_poses"] if idx == 0 else record["final_object_poses"]
        )
        ax.plot(obj[:, 0], obj[:, 1], ".", color=OBJECTS, ms=2)
        ax.set_xlim(grid.x_min, grid.x_max)
        ax.set_ylim(grid.y_min, grid.y_max)
        ax.set_aspect("equal")
        ax.grid(False)
        ax.set_title(title)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    last = record["pushes"][-1] if record["pushes"] else None
    if last is not None:
        fig.suptitle(
            f"{record['task']} / {record['planner']['planner']}: normalized cost "
            f"{last['normalized_cost']:.3f}, success {last['success']:.2f}"
        )
    fig.tight_layout()
    save_figure(fig, path, dpi=100)


def save_plan_figure(
    field: np.ndarray, waypoints: np.ndarray, goals: list[dict], grid: Grid, path
) -> None:
    """One planned push over the field it was planned on, with the goal zones."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    w, h = panel_inches(grid)
    fig, ax = plt.subplots(figsize=(w + 0.6, h + 0.4))  # 4.8 × 4.6 for a square
    ax.imshow(np.asarray(field).T, origin="lower", extent=grid.extent, cmap="Greys", vmin=0,
              vmax=1)  # fmt: skip
    for g in goals:
        (cx, cy), (hx, hy) = g["center"], g["half_size"]
        ax.add_patch(Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, fill=False, ec=GOAL,
                               lw=2))  # fmt: skip
    w = np.asarray(waypoints)
    ax.plot(w[:, 0], w[:, 1], "-", color=PUSH, lw=1.5)
    ax.plot(w[0, 0], w[0, 1], "o", color=PUSH, ms=4)
    ax.set_xlim(grid.x_min, grid.x_max)
    ax.set_ylim(grid.y_min, grid.y_max)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("perceived field and the planned push")
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=100, format="png"), ".png")
    plt.close(fig)


def episode_frames_rgb(record: dict, grid: Grid, scale: int = 4) -> list[np.ndarray]:
    """uint8 RGB frames (world x to the right, y up): field in grey, goals green, obstacles
    red, the pusher (where the frame has one) blue."""
    goal = np.zeros(grid.shape, dtype=bool)
    for g in record["goals"]:
        goal |= grid.box_mask(g["center"], g["half_size"]).numpy()
    obstacle = np.zeros(grid.shape, dtype=bool)
    for o in record["scene"].get("obstacles", []):
        if o.get("shape") == "cylinder":
            obstacle |= grid.disk_mask(o["center"], o["radius"]).numpy()
    import torch

    from ..fields.rasterize import render_pusher_dense

    poses = record.get("frame_poses") or [None] * len(record["frames"])
    length = record.get("pusher", {}).get("length", 0.05)
    thickness = record.get("pusher", {}).get("thickness", 0.01)
    out = []
    for f, pose in zip(record["frames"], poses, strict=True):
        v = 1.0 - np.clip(np.asarray(f, dtype=np.float64), 0, 1)  # mass dark on white
        rgb = np.stack([v, v, v], -1)
        rgb[goal] *= np.array([0.75, 1.0, 0.75])
        rgb[obstacle] = np.array([0.9, 0.2, 0.2])
        if pose is not None:
            blade = render_pusher_dense(
                torch.tensor(pose, dtype=torch.float64), grid, length, thickness
            ).numpy()
            rgb[blade > 0.5] = np.array([0.2, 0.35, 0.9])
        img = (rgb.transpose(1, 0, 2)[::-1] * 255).astype(np.uint8)  # rows = y, top = y_max
        out.append(np.kron(img, np.ones((scale, scale, 1), dtype=np.uint8)))
    return out


def save_episode_gif(record: dict, grid: Grid, path: str | os.PathLike, fps: float = 10.0) -> None:
    """Animation of every field observed during the episode (needs ``record["frames"]``)."""
    import imageio.v2 as imageio

    if not record.get("frames"):
        raise ValueError("the episode record has no frames (run it with keep_frames=True)")
    frames = episode_frames_rgb(record, grid)
    atomic_write(
        path, lambda tmp: imageio.mimsave(tmp, frames, format="GIF", duration=1.0 / fps), ".gif"
    )
