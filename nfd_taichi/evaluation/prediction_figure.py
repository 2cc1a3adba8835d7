"""The paper's Fig. 4b as a generated figure: for a few recorded pushes (a seeded choice), the
start field, the simulated field at the push's end, and each model's predicted push-end field
with its error (prediction minus truth)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

# the models shown: the default (mass-conserving), the U-Net of the paper's head, analytic OC
MODELS = {"default (mass-conserving)": None,
          "U-Net (gated head)": "nfd_taichi/checkpoints/nfd_8_16_gated.pt",
          "OC (analytic)": "oc"}  # fmt: skip


def save_prediction_fields(data: str | Path, path: str | Path, pushes: int = 3, seed: int = 0,
                           models: dict[str, str | None] | None = None) -> None:  # fmt: skip
    """Draw ``pushes`` pushes of the recording ``data`` (chosen by ``seed``) into ``path``:
    a row a push; start, truth, then prediction and error of each of ``models`` (name ->
    checkpoint, None the default, ``"oc"`` the analytic OC model), the error against the
    truth the prediction report scores it on."""
    from ..data.dataset import TransitionDataset
    from ..models import load_model
    from .figure_style import pyplot, save_figure
    from .prediction import (
        particle_model,
        predict_push_end,
        prediction_model,
        ready_for_data,
        render_recorded,
    )

    ds = TransitionDataset(data)
    every = [p for p in ds.pushes() if ds.step[p[0]] == 0]
    if len(every) < pushes:
        raise ValueError(f"{data}: {len(every)} whole pushes, fewer than {pushes}")
    chosen = [every[i] for i in np.random.default_rng(seed).choice(len(every), pushes, False)]
    models = MODELS if models is None else models
    loaded = {name: load_model(None, ds.grid) if spec is None else prediction_model(spec, ds)
              for name, spec in models.items()}  # fmt: skip
    for model in loaded.values():
        ready_for_data(model, ds)
    plt = pyplot()
    cols = 2 + 2 * len(loaded)
    fig, axes = plt.subplots(pushes, cols, squeeze=False, layout="constrained",
                             figsize=(1.6 * cols, 1.7 * pushes))  # fmt: skip
    extent = ds.grid.extent
    for row, rows in zip(axes, chosen, strict=True):
        start, truth = ds.s_t[rows[0]], ds.s_t1[rows[-1]]
        panels = [("start", start, "Greys"), ("truth at push end", truth, "Greys")]
        for name, model in loaded.items():
            pred = predict_push_end(model, ds, rows[None])[0].numpy()
            # a particle model is scored against the recorded objects rendered as it renders
            own = (
                render_recorded(model, ds, rows[-1:])[0].numpy() if particle_model(model) else truth
            )
            error = pred - own
            panels += [(name, pred, "Greys"),
                       (f"error, MSE {np.mean(error**2):.1e}", error, "RdBu_r")]  # fmt: skip
        for ax, (title, field, cmap) in zip(row, panels, strict=True):
            lim = (-0.5, 0.5) if cmap == "RdBu_r" else (0, 1)
            # image axis -2 is world x: transposed, so x runs across and y up
            image = ax.imshow(np.asarray(field).T, origin="lower", extent=extent, cmap=cmap,
                              vmin=lim[0], vmax=lim[1])  # fmt: skip
            ax.set_title(title, fontsize=6.5)
            ax.set_xticks([])
            ax.set_yticks([])
            ax.grid(False)
    fig.colorbar(image, ax=axes[:, -1], shrink=0.6, label="prediction − truth")
    fig.suptitle(f"Push-end prediction on {Path(data).name}: pushes chosen with seed {seed}",
                 fontsize=9)  # fmt: skip
    save_figure(fig, path, dpi=110)
