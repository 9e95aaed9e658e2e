"""Robust straight-line fits (Huber M-estimation by iteratively reweighted least squares).

Both the pulse fit (audio position against seq) and the host-time fits (host
time against a counter) are lines with a few gross outliers: a spurious edge,
a packet delayed by the scheduler. Huber's loss is quadratic near the line, so
the fit keeps least-squares efficiency on Gaussian noise, and linear far from
it, so outliers pull with bounded force.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import SyncError
from ..lazy_scipy import median_abs_deviation

__all__ = ["LineFit", "from_zero", "huber_line", "huber_offset"]

#: Huber's tuning constant: 95 % efficiency on Gaussian noise.
HUBER_K = 1.345
#: Points farther than this many robust sigmas from the final line are rejected.
REJECT_SIGMAS = 6.0


def from_zero(x: np.ndarray, axis: int | None = 0) -> float:
    """``center`` for :func:`scipy.stats.median_abs_deviation`: the deviations of
    residuals or sample-to-sample differences are from 0, not from their median."""
    return 0.0


@dataclass(frozen=True)
class LineFit:
    """``y ≈ intercept + slope * (x - x_ref)``.

    Attributes
    ----------
    slope, intercept : float
        Line parameters; ``intercept`` is the value at ``x_ref``.
    x_ref : float
        Centre of the fitted ``x`` (keeps the parameters well conditioned).
    residuals : (n,) float64
        ``y - line(x)`` for every input point, in ``y`` units.
    inliers : (n,) bool
        Points kept (within :data:`REJECT_SIGMAS` robust sigmas).
    sigma : float
        Robust scale of the inlier residuals (the MAD scaled to a normal sigma,
        at least the RMS of the weighted fit), ``y`` units.
    se_intercept, se_slope : float
        Standard errors of the parameters.
    """

    slope: float
    intercept: float
    x_ref: float
    residuals: np.ndarray
    inliers: np.ndarray
    sigma: float
    se_intercept: float
    se_slope: float

    def __call__(self, x: np.ndarray | float) -> np.ndarray:
        return self.intercept + self.slope * (np.asarray(x, dtype=np.float64) - self.x_ref)

    def inverse(self, y: np.ndarray | float) -> np.ndarray:
        return self.x_ref + (np.asarray(y, dtype=np.float64) - self.intercept) / self.slope

    def se_at(self, x: np.ndarray | float) -> np.ndarray:
        """Standard error of the fitted line at ``x`` (``y`` units)."""
        dx = np.asarray(x, dtype=np.float64) - self.x_ref
        return np.sqrt(self.se_intercept**2 + (dx * self.se_slope) ** 2)

    @property
    def n_used(self) -> int:
        return int(self.inliers.sum())


def _wls(x: np.ndarray, y: np.ndarray, w: np.ndarray) -> tuple[float, float, float, float]:
    sw = w.sum()
    xm = float((w * x).sum() / sw)
    ym = float((w * y).sum() / sw)
    dx = x - xm
    sxx = float((w * dx * dx).sum())
    slope = float((w * dx * (y - ym)).sum() / sxx) if sxx > 0 else 0.0
    return slope, ym, xm, sxx


def huber_line(
    x: np.ndarray, y: np.ndarray, *, min_scale: float = 0.0, max_iter: int = 50
) -> LineFit:
    """Fit ``y = a + b x`` robustly.

    Parameters
    ----------
    x, y : (n,) array_like
        Abscissae and ordinates, any units (``n >= 2``, at least two distinct ``x``).
    min_scale : float
        Floor for the robust scale, ``y`` units, so an exact line (zero residuals)
        does not give zero weights to points with tiny rounding errors.
    max_iter : int
        IRLS iterations at most.

    Returns
    -------
    LineFit
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1:
        raise SyncError(f"line fit: shapes {x.shape} and {y.shape} differ")
    if len(x) < 2 or np.ptp(x) == 0:
        raise SyncError(f"line fit: need two distinct points, have {len(np.unique(x))}")
    x0 = float(np.median(x))
    xc = x - x0
    w = np.ones_like(xc)
    slope, ym, xm, _ = _wls(xc, y, w)
    scale = min_scale
    for _ in range(max_iter):
        r = y - (ym + slope * (xc - xm))
        scale = max(float(median_abs_deviation(r, scale="normal")), min_scale, 1e-300)
        u = np.abs(r) / (HUBER_K * scale)
        w_new = np.where(u <= 1.0, 1.0, 1.0 / np.maximum(u, 1e-300))
        new = _wls(xc, y, w_new)
        done = abs(new[0] - slope) <= 1e-15 * max(abs(slope), 1.0) and abs(
            new[1] - ym
        ) <= 1e-12 * max(abs(ym), 1.0)
        slope, ym, xm, _ = new
        w = w_new
        if done:
            break
    r = y - (ym + slope * (xc - xm))
    inl = np.abs(r) <= REJECT_SIGMAS * scale
    if inl.sum() < 2 or np.ptp(xc[inl]) == 0:
        raise SyncError("line fit: fewer than two points agree on a line")
    # Final ordinary least squares over the inliers: unbiased, with textbook errors.
    slope, ym, xm, sxx = _wls(xc[inl], y[inl], np.ones(int(inl.sum())))
    r = y - (ym + slope * (xc - xm))
    n = int(inl.sum())
    dof = max(n - 2, 1)
    s = float(np.sqrt((r[inl] ** 2).sum() / dof)) if n > 2 else 0.0
    sigma = max(s, min_scale)
    return LineFit(
        slope=slope,
        intercept=ym,
        x_ref=xm + x0,
        residuals=r,
        inliers=inl,
        sigma=sigma,
        se_intercept=sigma / np.sqrt(n),
        se_slope=sigma / np.sqrt(sxx) if sxx > 0 else float("inf"),
    )


def huber_offset(
    x: np.ndarray, y: np.ndarray, like: LineFit, *, min_scale: float = 0.0, max_iter: int = 50
) -> LineFit:
    """Fit ``y = a + b x`` robustly with the slope ``b`` of ``like``: the intercept only.

    For pieces of one clock that share its rate but not its origin (audio
    stored around an overflow): a short piece alone would give a poor slope.

    Parameters
    ----------
    x, y : (n,) array_like
        Abscissae and ordinates (``n >= 1``).
    like : LineFit
        The fit whose slope (and slope error) is taken.
    min_scale, max_iter
        As for :func:`huber_line`.

    Returns
    -------
    LineFit
        ``slope`` and ``se_slope`` of ``like``; intercept at the median ``x``.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1 or len(x) < 1:
        raise SyncError(f"offset fit: shapes {x.shape} and {y.shape} unusable")
    x0 = float(np.median(x))
    z = y - like.slope * (x - x0)
    loc = float(np.median(z))
    scale = min_scale
    for _ in range(max_iter):
        r = z - loc
        sd = float(median_abs_deviation(r, center=from_zero, scale="normal"))
        scale = max(sd, min_scale, 1e-300)
        u = np.abs(r) / (HUBER_K * scale)
        w = np.where(u <= 1.0, 1.0, 1.0 / np.maximum(u, 1e-300))
        new = float((w * z).sum() / w.sum())
        done = abs(new - loc) <= 1e-12 * max(abs(loc), 1.0)
        loc = new
        if done:
            break
    inl = np.abs(z - loc) <= REJECT_SIGMAS * scale
    loc = float(z[inl].mean())
    r = z - loc
    n = int(inl.sum())
    s = float(np.sqrt((r[inl] ** 2).sum() / (n - 1))) if n > 1 else 0.0
    # one stamp says nothing about its own scatter: take the clock's from `like`
    sigma = max(s if n > 2 else like.sigma, min_scale)
    return LineFit(
        slope=like.slope,
        intercept=loc,
        x_ref=x0,
        residuals=r,
        inliers=inl,
        sigma=sigma,
        se_intercept=sigma / np.sqrt(n),
        se_slope=like.se_slope,
    )
