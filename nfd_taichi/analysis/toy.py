"""The paper's appendix toy example: a shallow FCN learns a pusher scene reduced to its rule.

On a small pixel grid a bar (the pusher) moves up one pixel a step; a particle in the row
the bar enters moves one pixel ahead of it, and particles do not interact (several may share
a pixel). The field is each pixel's occupancy. The model is the project's U-Net
(``NFDModel.forward``: field and the rendered bar before and after the step in, field out)
at two levels of 8 and 16 channels with the gated head, trained on random episodes of this
scene and rolled out on held-out ones.

Axes follow the project's convention: index ``[..., i, j]``, ``i`` along x, ``j`` along y
(up), so the bar moves along the last axis.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

SHAPE = (32, 32)  # pixels along x and y
STEPS = 12  # steps an episode
BAR = (4, 10)  # bar width range, pixels
PARTICLES = (15, 40)  # particles an episode


def toy_episode(rng: np.random.Generator, steps: int = STEPS, shape: tuple[int, int] = SHAPE
                ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """One episode: occupancy fields and bar images ``[steps + 1, X, Y]`` (float32), the bar
    starting low enough to move ``steps`` pixels up with a row to spare for its riders."""
    nx, ny = shape
    if ny < steps + 6:
        raise ValueError(f"a grid {ny} pixels high cannot hold {steps} steps of the bar")
    width = int(rng.integers(BAR[0], BAR[1] + 1))
    x0 = int(rng.integers(0, nx - width + 1))
    row = int(rng.integers(0, ny - steps - 3))
    n = int(rng.integers(PARTICLES[0], PARTICLES[1] + 1))
    px = rng.integers(0, nx, n)
    py = rng.integers(row + 1, ny, n)  # none under the bar at the start
    fields = np.zeros((steps + 1, nx, ny), np.float32)
    bars = np.zeros((steps + 1, nx, ny), np.float32)
    for t in range(steps + 1):
        if t:
            row += 1  # the bar enters this row; what lies in it, under the bar, moves ahead
            hit = (px >= x0) & (px < x0 + width) & (py == row)
            py = np.where(hit, row + 1, py)
        fields[t][px, py] = 1.0
        bars[t, x0 : x0 + width, row] = 1.0
    return fields, bars


def toy_transitions(episodes: int, seed: int, steps: int = STEPS) -> tuple[torch.Tensor, ...]:
    """``(s_t, r_t, r_t1, s_t1)`` ``[episodes · steps, X, Y]`` of seeded random episodes."""
    rng = np.random.default_rng(seed)
    eps = [toy_episode(rng, steps) for _ in range(episodes)]
    s = torch.from_numpy(np.stack([f for f, _ in eps]))
    r = torch.from_numpy(np.stack([b for _, b in eps]))
    flat = lambda a: a.flatten(0, 1)  # noqa: E731
    return flat(s[:, :-1]), flat(r[:, :-1]), flat(r[:, 1:]), flat(s[:, 1:])


@dataclass
class ToyResult:
    model: torch.nn.Module
    one_step_mse: float  # held-out transitions, the FCN
    unchanged_mse: float  # the same transitions predicted as "nothing moves"
    rollout_mse: float  # held-out episodes rolled out from their first field
    test_episode: tuple[np.ndarray, np.ndarray]  # fields, bars of the first held-out episode
    test_rollout: np.ndarray  # the FCN's rollout of that episode from its first field
    losses: list[float]


def _fit(seed: int, data: tuple[torch.Tensor, ...], iters: int, batch: int, lr: float
         ) -> tuple[torch.nn.Module, list[float]]:  # fmt: skip
    from ..models.nfd import NFDModel
    from ..models.nfd_config import ModelConfig

    torch.manual_seed(seed)
    model = NFDModel(config=ModelConfig(channels=(8, 16), head="gated", stem=1, skip="add"))
    s, r0, r1, s1 = data
    g = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    losses = []
    for _ in range(iters):
        i = torch.randint(0, len(s), (batch,), generator=g)
        loss = torch.mean((model(s[i], r0[i], r1[i]) - s1[i]) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return model.eval(), losses


def _mse(model, data: tuple[torch.Tensor, ...]) -> float:
    with torch.no_grad():
        return float(torch.mean((model(*data[:3]) - data[3]) ** 2))


def train_toy_fcn(seed: int = 0, train_episodes: int = 300, test_episodes: int = 50,
                  iters: int = 600, restarts: int = 3, batch: int = 64, lr: float = 3e-3
                  ) -> ToyResult:  # fmt: skip
    """Train the two-level U-Net on ``train_episodes`` random episodes (seed ``seed``) from
    ``restarts`` initialisations, keep the one with the least MSE on ``test_episodes``
    validation episodes (seed ``seed + 2``: some initialisations never learn to put a
    particle down ahead of the bar), and score it on ``test_episodes`` others (seed
    ``seed + 1``): one-step MSE against "nothing moves", and the MSE of rolling each
    held-out episode out from its first field."""
    data = toy_transitions(train_episodes, seed)
    val = toy_transitions(test_episodes, seed + 2)
    fits = [_fit(seed * 1000 + k, data, iters, batch, lr) for k in range(restarts)]
    model, losses = min(fits, key=lambda f: _mse(f[0], val))
    rng = np.random.default_rng(seed + 1)
    test = [toy_episode(rng) for _ in range(test_episodes)]
    fields = torch.from_numpy(np.stack([f for f, _ in test]))
    bars = torch.from_numpy(np.stack([b for _, b in test]))
    flat = lambda a: a.flatten(0, 1)  # noqa: E731
    held = (flat(fields[:, :-1]), flat(bars[:, :-1]), flat(bars[:, 1:]), flat(fields[:, 1:]))
    with torch.no_grad():
        roll = [fields[:, 0]]
        for t in range(fields.shape[1] - 1):
            roll.append(model(roll[-1], bars[:, t], bars[:, t + 1]))
        roll = torch.stack(roll, 1)
    return ToyResult(
        model=model,
        one_step_mse=_mse(model, held),
        unchanged_mse=float(torch.mean((held[0] - held[3]) ** 2)),
        rollout_mse=float(torch.mean((roll[:, 1:] - fields[:, 1:]) ** 2)),
        test_episode=test[0],
        test_rollout=roll[0].numpy(),
        losses=losses,
    )


def _rgb(field: np.ndarray, bar: np.ndarray) -> np.ndarray:
    """White ground, particles red by occupancy, the bar blue; rows = y, top = y max."""
    f = np.clip(field, 0, 1)[..., None]
    rgb = (1 - f) * np.ones(3) + f * np.array([0.84, 0.37, 0.0])
    rgb[bar > 0.5] = np.array([0.0, 0.45, 0.7])
    return np.clip(rgb, 0, 1).transpose(1, 0, 2)[::-1]


def save_toy_figure(result: ToyResult, path: str | Path, frames: int = 7) -> None:
    """The first held-out episode: the scene's own steps above, the FCN's rollout from the
    first field below (the bar given at every step), ``frames`` evenly spaced steps."""
    from ..evaluation.figure_style import pyplot, save_figure

    (fields, bars), roll = result.test_episode, result.test_rollout
    steps = np.unique(np.linspace(0, len(fields) - 1, frames).round().astype(int))
    plt = pyplot()
    fig, axes = plt.subplots(2, len(steps), squeeze=False, layout="constrained",
                             figsize=(1.25 * len(steps), 2.9))  # fmt: skip
    for col, t in enumerate(steps):
        for row, (name, f) in enumerate((("scene", fields[t]), ("shallow FCN", roll[t]))):
            ax = axes[row, col]
            ax.imshow(_rgb(f, bars[t]), interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.grid(False)
            ax.set_title(f"{name}, step {t}", fontsize=6.5)
    fig.suptitle(f"Toy scene: the bar (blue) moves up a pixel a step, particles (orange) do not "
                 f"interact. Held-out MSE a pixel: one step {result.one_step_mse:.1e} "
                 f"(nothing moves: {result.unchanged_mse:.1e}), rollout "
                 f"{result.rollout_mse:.1e}", fontsize=7)  # fmt: skip
    save_figure(fig, path, dpi=120)
