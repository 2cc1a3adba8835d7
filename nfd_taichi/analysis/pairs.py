"""Pixel-pair accumulation by displacement: ``out[δ] = Σ_n Σ_p a[n, p]·s[n, p + δ]`` over
a batch of fields, by the sparse Taichi kernel (``kernels/correlation.py``) or the dense FFT
reference, and the geometry of the ``[2H-1, 2W-1]`` displacement map."""

from __future__ import annotations

import numpy as np

# Upper bound of the displacement-map chunks the Taichi kernel writes in parallel; the result
# is summed over chunks in order, so it is the same for any thread count.
_MAX_CHUNKS = 64


def displacement_pair_counts(shape: tuple[int, int]) -> np.ndarray:
    """Number of pixel pairs ``(p, p + δ)`` inside an ``H × W`` image, ``[2H-1, 2W-1]`` float64."""
    h, w = _check_shape(shape)
    ci = h - np.abs(np.arange(-(h - 1), h))
    cj = w - np.abs(np.arange(-(w - 1), w))
    return np.outer(ci, cj).astype(np.float64)


def displacement_distances(shape: tuple[int, int], resolution: float) -> np.ndarray:
    """Euclidean length in metres of every displacement ``δ``, ``[2H-1, 2W-1]``."""
    h, w = _check_shape(shape)
    if not resolution > 0:
        raise ValueError(f"resolution must be positive, got {resolution}")
    di = np.arange(-(h - 1), h)[:, None]
    dj = np.arange(-(w - 1), w)[None, :]
    return np.hypot(di, dj) * float(resolution)


def _check_shape(shape) -> tuple[int, int]:
    if len(shape) != 2 or any(int(n) != n or n < 1 for n in shape):
        raise ValueError(f"shape must be two positive integers (H, W), got {shape}")
    return int(shape[0]), int(shape[1])


def _check_pair(a: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(a, dtype=np.float64)
    s = np.asarray(s, dtype=np.float64)
    if a.ndim == 2 and s.ndim == 2:
        a, s = a[None], s[None]
    if a.ndim != 3 or a.shape != s.shape:
        raise ValueError(f"a and s must both be [N, H, W] of one shape, got {a.shape}, {s.shape}")
    if not (np.isfinite(a).all() and np.isfinite(s).all()):
        raise ValueError("a and s must be finite (found NaN or inf)")
    return a, s


def cross_correlation_fft(a: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Reference: ``out[δ] = Σ_n Σ_p a[n, p]·s[n, p + δ]`` via zero-padded FFTs, ``[2H-1, 2W-1]``."""
    a, s = _check_pair(a, s)
    h, w = a.shape[-2:]
    size = (2 * h, 2 * w)  # ≥ 2H-1: no wrap-around between ±(H-1)
    spectrum = (np.conj(np.fft.rfft2(a, s=size)) * np.fft.rfft2(s, s=size)).sum(0)
    full = np.fft.irfft2(spectrum, s=size)
    return full[np.ix_(np.arange(-(h - 1), h) % size[0], np.arange(-(w - 1), w) % size[1])]


def _sparse_rows(fields: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """CSR view of the non-zero entries of ``[N, H, W]``: offsets [N+1], (i, j) [E, 2], values [E]."""
    n, i, j = np.nonzero(fields)
    if n.size >= 2**31:
        raise ValueError(f"{n.size} non-zero entries: more than the kernel's int32 offsets hold")
    offsets = np.zeros(fields.shape[0] + 1, dtype=np.int32)
    offsets[1:] = np.cumsum(np.bincount(n, minlength=fields.shape[0]))
    ij = np.ascontiguousarray(np.stack([i, j], 1).astype(np.int32))
    return offsets, ij, np.ascontiguousarray(fields[n, i, j])


def cross_correlation_sparse(a: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Same as :func:`cross_correlation_fft` by the sparse Taichi pair kernel (exact zeros skipped)."""
    from ..kernels.correlation import accumulate_pair_products
    from ..ti_runtime import ensure_taichi

    a, s = _check_pair(a, s)
    ensure_taichi()
    n, h, w = a.shape
    a_off, a_ij, a_val = _sparse_rows(a)
    s_off, s_ij, s_val = _sparse_rows(s)
    # chunks of consecutive transitions with about equal pair work, for load balance
    work = np.cumsum(np.diff(a_off).astype(np.float64) * np.diff(s_off))
    chunks = max(1, min(_MAX_CHUNKS, n))
    if work[-1] > 0:
        cuts = np.searchsorted(work, work[-1] * np.arange(1, chunks) / chunks, side="right")
    else:
        cuts = np.linspace(0, n, chunks + 1)[1:-1].astype(np.int64)
    chunk_start = np.unique(np.concatenate([[0], cuts, [n]])).astype(np.int32)
    out = np.zeros((len(chunk_start) - 1, 2 * h - 1, 2 * w - 1), dtype=np.float64)
    if len(a_val) and len(s_val):
        accumulate_pair_products(chunk_start, a_off, a_ij, a_val, s_off, s_ij, s_val, out)
    return out.sum(0)


def unit_norm_magnitudes(changes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``|x| / ‖x‖₂`` per field of ``[N, H, W]`` and the mask ``[N]`` of fields that are not all zero."""
    changes = np.abs(np.asarray(changes, dtype=np.float64))
    norms = np.sqrt((changes**2).sum(axis=(-2, -1)))
    keep = norms > 0
    out = np.zeros_like(changes)
    out[keep] = changes[keep] / norms[keep, None, None]
    return out, keep
