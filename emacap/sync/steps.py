"""Whether pulse edges lie on one line, and where they step off it.

An audio overflow that lost samples, or an EMA clock jump that no flag marked
(a ``.pos`` file carries none), shifts every later pulse by the same amount
against its frame: the edges then lie on two parallel-ish lines. Lost samples
are whole samples, so a step of one sample leaves about half a sample off a
single line through both sides, while real edges scatter by hundredths.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import SyncError
from ..lazy_scipy import median_abs_deviation
from .robust import LineFit, huber_line

__all__ = ["Step", "edge_scatter", "find_step", "on_one_line"]

#: Edges within this many samples of one line lie on it ...
TOL_SAMPLES = 0.25
#: ... or within this many of their robust sigmas, if they scatter more.
TOL_SIGMAS = 6.0


def edge_scatter(residuals: np.ndarray) -> float:
    """Robust sigma of edges, samples, from successive differences of their residuals.

    ``residuals`` in seq order. A step changes one difference only, so it does
    not inflate this; 0 with fewer than three edges.
    """
    d = np.diff(np.asarray(residuals, np.float64))
    if d.size < 2:
        return 0.0
    # a difference of two edges scatters by sqrt(2) sigma
    return float(median_abs_deviation(d, scale="normal")) / np.sqrt(2.0)


def on_one_line(fit: LineFit) -> bool:
    """Every point of ``fit`` (in seq order) within ``max(0.25 sample, 6 sigma)`` of it."""
    res = fit.residuals
    tol = max(TOL_SAMPLES, TOL_SIGMAS * edge_scatter(res))
    return bool(np.all(np.abs(res) <= tol))


@dataclass(frozen=True)
class Step:
    """Edges that lie on two lines, split between two neighbouring pulses.

    Attributes
    ----------
    index : int
        First edge (in seq order) on the second line.
    before, after : int
        Seqs of the last pulse on the first line and the first on the second.
    size : float
        Second line minus first, at seq ``after``, samples.
    """

    index: int
    before: int
    after: int
    size: float


def find_step(seq: np.ndarray, pos: np.ndarray, *, min_side: int = 3) -> Step | None:
    """The one split of the edges into two runs that each lie on a line, if any.

    Parameters
    ----------
    seq : (n,) int64
        Pulse frames, increasing.
    pos : (n,) float64
        Their edges' audio positions, samples.
    min_side : int
        Edges each run needs (a line through two is always exact: no evidence).

    Returns
    -------
    Step or None
        The split with the least squared residual whose two runs each pass
        :func:`on_one_line`; ``None`` if there is none (scattered edges, an
        outlier, too few edges).
    """
    s = np.asarray(seq, np.float64)
    p = np.asarray(pos, np.float64)
    n = len(s)
    best: tuple[float, int] | None = None
    for k in range(min_side, n - min_side + 1):
        sse = 0.0
        for a, b in ((0, k), (k, n)):
            c = np.polyfit(s[a:b] - s[a], p[a:b], 1)
            sse += float(np.sum((p[a:b] - np.polyval(c, s[a:b] - s[a])) ** 2))
        if best is None or sse < best[0]:
            best = (sse, k)
    if best is None:
        return None
    k = best[1]
    try:
        left = huber_line(s[:k], p[:k], min_scale=1e-3)
        right = huber_line(s[k:], p[k:], min_scale=1e-3)
    except SyncError:
        return None
    if not (on_one_line(left) and on_one_line(right)):
        return None
    size = float(right(s[k]) - left(s[k]))
    if abs(size) <= TOL_SAMPLES:
        return None  # two lines that meet: no step (an outlier bent the whole)
    return Step(k, int(seq[k - 1]), int(seq[k]), size)
