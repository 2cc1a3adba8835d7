"""The pieces of the locality report: the figure (paper Fig. 3), the table of correlation
lengths and the JSON records of the binned curves with their fits."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..atomic_io import atomic_write
from ..reports import markdown_table
from .curves import CorrelationCurve
from .fit import ExpFit

_STYLE = {"dataset": "k", "FCN (untrained)": "tab:red", "MLP (untrained)": "tab:blue"}


def plot_curves(path: str | Path, curves: list[CorrelationCurve], fits: list[ExpFit]) -> None:
    """A figure like the paper's Fig. 3: curves, exp(-d/ξ) fits (dotted) and the 1/e line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.0, 3.6), dpi=150)
    for k, (c, f) in enumerate(zip(curves, fits, strict=True)):
        color = _STYLE.get(c.name, f"C{k + 2}")
        xi = "∞" if f.unbounded else f"{f.xi:.4f} m"
        ax.plot(c.distance, c.value, "-o", ms=2.5, color=color, label=f"{c.name}  ξ={xi}")
        if c.spread is not None:
            ax.fill_between(
                c.distance, c.value - c.spread, c.value + c.spread, color=color, alpha=0.15, lw=0
            )
        ax.plot(c.distance, np.exp(-c.distance / f.xi_fitted), ":", color=color, lw=1)
    ax.axhline(1 / math.e, ls="--", color="0.5", lw=1, label="1/e")
    ax.set_xlabel("distance d (m)")
    ax.set_ylabel("C(d) / C(0)")
    ax.set_xlim(0, curves[0].edges[-1])
    ax.set_ylim(min(-0.05, float(np.nanmin([np.nanmin(c.value) for c in curves])) - 0.05), 1.15)
    top = ax.secondary_xaxis(
        "top", functions=(lambda d: d / curves[0].workspace, lambda f: f * curves[0].workspace)
    )
    top.set_xlabel("d / workspace side")
    ax.legend(fontsize=7, frameon=False, loc="center right")
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"), ".png")
    plt.close(fig)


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
