"""Long signals cut to what a screen can show, keeping their peaks (numpy only:
shared by the matplotlib figures and the Qt views)."""

from __future__ import annotations

import numpy as np

#: A line is drawn from at most this many points (a 1280-pixel figure shows fewer).
LINE_POINTS = 8000


def envelope(x: np.ndarray, n_columns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Min/max envelope of a long signal in ``n_columns`` equal chunks.

    Parameters
    ----------
    x : (n,) float
    n_columns : int

    Returns
    -------
    centre, low, high : (k,) float64
        Chunk centres as fractional sample indices, and each chunk's minimum and
        maximum; ``k = min(n, n_columns)``.
    """
    bounds = _chunk_bounds(len(x), n_columns)
    lo = np.minimum.reduceat(x, bounds[:-1]).astype(np.float64)
    hi = np.maximum.reduceat(x, bounds[:-1]).astype(np.float64)
    return 0.5 * (bounds[:-1] + bounds[1:] - 1), lo, hi


def decimate_line(
    t: np.ndarray, v: np.ndarray, max_points: int = LINE_POINTS
) -> tuple[np.ndarray, np.ndarray]:
    """A long line cut to ``max_points``: each chunk's minimum, then its maximum.

    Peaks survive (unlike striding), and a NaN anywhere in a chunk makes the
    chunk NaN, so a dropout still breaks the line. Lines no longer than
    ``max_points`` come back unchanged.

    Parameters
    ----------
    t, v : (n,) float
        Times (NaN marks a break) and values.

    Returns
    -------
    t, v : (m,) float
        ``m = min(n, max_points)`` rounded down to an even number when cut.
    """
    n = len(v)
    if n <= max_points:
        return t, v
    bounds = _chunk_bounds(n, max_points // 2)
    starts, ends = bounds[:-1], bounds[1:] - 1
    lo = np.minimum.reduceat(v, starts)
    hi = np.maximum.reduceat(v, starts)
    out_t = np.empty(2 * len(starts), np.float64)
    out_v = np.empty(2 * len(starts), np.float64)
    out_t[0::2], out_t[1::2] = t[starts], t[ends]
    # a chunk is narrower than a pixel: the order of its two extremes cannot be seen
    out_v[0::2], out_v[1::2] = lo, hi
    return out_t, out_v


def _chunk_bounds(n: int, k: int) -> np.ndarray:
    """``k' + 1`` boundaries splitting ``range(n)`` into ``k' = min(n, k)`` chunks within one in size."""
    k = max(1, min(n, k))
    return np.linspace(0, n, k + 1).astype(np.int64)
