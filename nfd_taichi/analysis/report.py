"""The pieces of the locality report: the figure (paper Fig. 3), the table of correlation
lengths and the JSON records of the binned curves with their fits."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..reports import markdown_table
from .curves import CorrelationCurve
from .fit import ExpFit

# the data's curve in black; the models' in the shared palette's first colours
_DATASET = "dataset"


def plot_curves(path: str | Path, curves: list[CorrelationCurve], fits: list[ExpFit]) -> None:
    """A figure like the paper's Fig. 3: curves, exp(-d/ξ) fits (dotted) and the 1/e line."""
    from ..evaluation.figure_style import PALETTE, pyplot, save_figure, series_style

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.0, 3.6), layout="constrained")
    models = [c.name for c in curves if c.name != _DATASET]
    for c, f in zip(curves, fits, strict=True):
        style = series_style(models.index(c.name)) if c.name in models else {
            "color": PALETTE[-2], "linestyle": "-", "marker": "o"}  # fmt: skip
        xi = "∞" if f.unbounded else f"{f.xi:.4f} m"
        ax.plot(c.distance, c.value, ms=2.5, label=f"{c.name}  ξ={xi}", **style)
        if c.spread is not None:
            ax.fill_between(c.distance, c.value - c.spread, c.value + c.spread,
                            color=style["color"], alpha=0.15, lw=0)  # fmt: skip
        ax.plot(c.distance, np.exp(-c.distance / f.xi_fitted), ":", color=style["color"], lw=1)
    ax.axhline(1 / math.e, ls="--", color="0.5", lw=1, label="1/e")
    ax.set_xlabel("distance d (m)")
    ax.set_ylabel("C(d) / C(0)")
    ax.set_xlim(0, curves[0].edges[-1])
    ax.set_ylim(min(-0.05, float(np.nanmin([np.nanmin(c.value) for c in curves])) - 0.05), 1.15)
    top = ax.secondary_xaxis(
        "top", functions=(lambda d: d / curves[0].workspace, lambda f: f * curves[0].workspace)
    )
    top.set_xlabel("d / workspace side")
    ax.legend(loc="center right")
    save_figure(fig, path, dpi=120)


def curves_from_records(records: list[dict]) -> tuple[list[CorrelationCurve], list[ExpFit]]:
    """The curves and fits back from their report records (``curve_records``)."""
    curves, fits = [], []
    for r in records:
        distance = np.asarray(r["distance_m"], dtype=float)
        fraction = np.asarray(r["distance_fraction"], dtype=float)
        k = int(np.argmax(fraction > 0))  # the workspace side from any bin away from 0
        curves.append(CorrelationCurve(
            r["name"], distance, np.asarray(r["value"], dtype=float),
            np.asarray(r["pairs"]), np.asarray(r["edges_m"], dtype=float),
            float(distance[k] / fraction[k]),
            None if r.get("spread") is None else np.asarray(r["spread"], dtype=float),
            r.get("info", {}),
        ))  # fmt: skip

        def num(x):
            return math.inf if x is None else float(x)

        f = r["fit"]
        fits.append(ExpFit(num(f["xi_m"]), num(f["xi_fitted_m"]), float(f["rmse"]),
                           num(f["one_over_e_m"]), bool(f["unbounded"])))  # fmt: skip
    return curves, fits


def correlation_table(curves: list[CorrelationCurve], fits: list[ExpFit]) -> str:
    """Markdown table of ξ per curve."""
    rows = []
    for c, f in zip(curves, fits, strict=True):
        xi = f"∞ (fit {f.xi_fitted:.3g})" if f.unbounded else f"{f.xi:.4f}"
        frac = "∞" if f.unbounded else f"{f.xi / c.workspace:.3f}"
        e = "never" if not math.isfinite(f.one_over_e) else f"{f.one_over_e:.4f}"
        rows.append([c.name, xi, frac, e, f"{f.rmse:.3f}"])
    return markdown_table(["curve", "ξ (m)", "ξ / workspace", "d at 1/e (m)", "fit RMSE"], rows)


def curve_records(curves: list[CorrelationCurve], fits: list[ExpFit]) -> list[dict]:
    """Each curve's binned values (``CorrelationCurve.to_dict``) with its fit."""
    return [{**c.to_dict(), "fit": f.to_dict()} for c, f in zip(curves, fits, strict=True)]
