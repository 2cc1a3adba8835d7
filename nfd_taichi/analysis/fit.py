"""Least-squares ``exp(-d/ξ)`` fits of normalised correlation curves (ξ in metres)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# A fitted ξ beyond this multiple of the largest binned distance means the curve falls by less
# than 1 - exp(-1/5) ≈ 18% over the whole range — flat within the sampling noise of C(0) for
# the model curves: reported as unbounded (ξ = inf; the fitted value is kept in ``xi_fitted``).
UNBOUNDED_FACTOR = 5.0


@dataclass(frozen=True)
class ExpFit:
    """Least-squares ``exp(-d/ξ)`` fit to a normalised curve (ξ in metres)."""

    xi: float  # math.inf when unbounded
    xi_fitted: float  # the optimiser's value, even when beyond the range
    rmse: float
    one_over_e: float  # first distance where the curve falls to 1/e (linear interp.); inf if never
    unbounded: bool

    def to_dict(self) -> dict:
        def num(x: float):
            return x if math.isfinite(x) else None

        return {
            "xi_m": num(self.xi),
            "xi_fitted_m": num(self.xi_fitted),
            "rmse": self.rmse,
            "one_over_e_m": num(self.one_over_e),
            "unbounded": self.unbounded,
        }


def fit_correlation_length(distance: np.ndarray, value: np.ndarray) -> ExpFit:
    """Fit ``value ≈ exp(-distance/ξ)`` (value already normalised to 1 at d = 0).

    ξ is reported as ``inf`` (unbounded) when the fit exceeds ``UNBOUNDED_FACTOR`` × the
    largest distance: the curve is then flat on the range measured.
    """
    from scipy.optimize import curve_fit

    d = np.asarray(distance, dtype=np.float64)
    y = np.asarray(value, dtype=np.float64)
    if d.shape != y.shape or d.ndim != 1:
        raise ValueError(f"distance and value must be 1-D of one length, got {d.shape}, {y.shape}")
    ok = np.isfinite(d) & np.isfinite(y)
    if ok.sum() < 2:
        raise ValueError("need at least two finite points to fit a correlation length")
    d, y = d[ok], y[ok]
    d_max = float(d.max())
    if not d_max > 0:
        raise ValueError("distances must span a positive range")
    limit = 1e3 * d_max
    below = np.nonzero(y < 1 / math.e)[0]
    if len(below):
        k = below[0]
        d0, d1, y0, y1 = d[k - 1], d[k], y[k - 1], y[k]
        one_over_e = float(d0 + (y0 - 1 / math.e) * (d1 - d0) / (y0 - y1)) if k > 0 else float(d[0])
    else:
        one_over_e = math.inf
    guess = min(one_over_e, d_max) if math.isfinite(one_over_e) and one_over_e > 0 else d_max
    (xi,), _ = curve_fit(
        lambda x, xi: np.exp(-x / xi), d, y, p0=[guess], bounds=([1e-9 * d_max], [limit])
    )
    rmse = float(np.sqrt(np.mean((np.exp(-d / xi) - y) ** 2)))
    unbounded = bool(xi > UNBOUNDED_FACTOR * d_max)
    return ExpFit(math.inf if unbounded else float(xi), float(xi), rmse, one_over_e, unbounded)
