"""NaN-aware zero-phase low-pass filtering of sensor trajectories.

EMA trajectories have holes: a sensor that the device cannot track in a frame
has NaN coordinates. :func:`lowpass` first bridges short holes (up to
``max_gap_s``, 50 ms by default) with a cubic smoothing spline through the
neighbouring samples, then runs a zero-phase Butterworth filter (``scipy.signal.sosfiltfilt``)
over every finite stretch on its own. Longer holes stay NaN, so the filter never
invents a trajectory across a real tracking loss, and nothing leaks across them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy.interpolate import make_smoothing_spline
from scipy.signal import butter, sosfiltfilt

from ..errors import UsageError

__all__ = ["FilterSettings", "lowpass", "fill_short_gaps", "finite_runs", "tracked"]


@dataclass(frozen=True)
class FilterSettings:
    """Low-pass settings of a head-correction run; stored in the output's metadata.

    Attributes
    ----------
    articulator_cutoff_hz : float or None
        -3 dB cut-off for articulators (and every non-reference channel), Hz.
        ``None`` leaves them unfiltered.
    reference_cutoff_hz : float or None
        Cut-off for the reference sensors before the rigid fit, Hz. Head motion is
        slow, so a low cut-off removes most of the noise the fit would otherwise
        spread over every articulator.
    order : int
        Butterworth order of the single pass; ``sosfiltfilt`` runs it forward and
        backward, so the effective magnitude response is squared (order doubles).
    max_gap_s : float
        Longest NaN hole bridged by spline interpolation, seconds.
    """

    articulator_cutoff_hz: float | None = 20.0
    reference_cutoff_hz: float | None = 5.0
    order: int = 4
    max_gap_s: float = 0.05

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["method"] = "butterworth sosfiltfilt (zero-phase), cubic smoothing-spline gap fill"
        return d

    @classmethod
    def none(cls) -> FilterSettings:
        """No filtering at all (gaps are not filled either)."""
        return cls(articulator_cutoff_hz=None, reference_cutoff_hz=None, max_gap_s=0.0)


def tracked(positions: np.ndarray) -> np.ndarray:
    """(n, ch) bool: x, y and z all finite, for (n, ch, 3) positions.

    The same as ``np.isfinite(positions).all(axis=2)``, several times faster: a
    sum of the three coordinates is finite exactly when all three are, unless
    huge finite values overflow, and those rows are checked one by one.
    """
    p = np.asarray(positions)
    with np.errstate(over="ignore", invalid="ignore"):
        ok = np.isfinite(p[..., 0] + p[..., 1] + p[..., 2])
    doubt = ~ok
    if doubt.any():
        ok[doubt] = np.isfinite(p[doubt]).all(axis=-1)
    return ok


def finite_runs(mask: np.ndarray) -> np.ndarray:
    """Start/stop index pairs of the runs of ``True`` in a 1-D bool mask.

    Returns
    -------
    (m, 2) int64
        ``[start, stop)`` of each run, in order.
    """
    m = np.concatenate(([False], np.asarray(mask, bool), [False]))
    edges = np.flatnonzero(m[1:] != m[:-1])
    return edges.reshape(-1, 2).astype(np.int64)


def fill_short_gaps(
    x: np.ndarray, max_gap: int, context: int = 25
) -> tuple[np.ndarray, np.ndarray]:
    """Bridge interior NaN holes of at most ``max_gap`` samples by a smoothing spline.

    Each hole is bridged by a cubic smoothing spline (``make_smoothing_spline``,
    smoothness by generalized cross-validation) through up to ``context`` tracked
    samples on either side. An interpolating spline would follow the sensor noise
    at the hole's edges and overshoot inside it; the smoothing spline follows the
    motion.

    Parameters
    ----------
    x : (n, m) float
        Samples along axis 0; a row is one frame (pass the x, y, z of one sensor
        as the columns: they go missing together).
    max_gap : int
        Longest hole to fill, samples. Holes at the start or end are never filled
        (that would be extrapolation).
    context : int
        Tracked samples used on each side of a hole.

    Returns
    -------
    filled : (n, m) float64
        Copy of ``x`` with the short holes filled.
    filled_rows : (n,) bool
        Rows that were filled in.
    """
    out = np.array(x, dtype=np.float64, copy=True)
    n = out.shape[0]
    filled = np.zeros(n, bool)
    ok = np.asarray(np.isfinite(out).all(axis=1))
    if max_gap <= 0 or ok.all() or ok.sum() < 2:
        return out, filled
    holes = finite_runs(~ok)
    short = holes[(holes[:, 0] > 0) & (holes[:, 1] < n) & (holes[:, 1] - holes[:, 0] <= max_gap)]
    t = np.flatnonzero(ok)
    for a, b in short:
        i = int(np.searchsorted(t, a))  # t[i - 1] == a - 1, t[i] == b
        near = t[max(0, i - context) : i + context]
        gap = np.arange(a, b)
        if len(near) >= 5:
            out[gap] = make_smoothing_spline(near, out[near], axis=0)(gap)
        else:
            for col in range(out.shape[1]):
                out[gap, col] = np.interp(gap, near, out[near, col])
        filled[gap] = True
    return out, filled


def _design(rate_hz: float, cutoff_hz: float, order: int) -> np.ndarray:
    if not rate_hz > 0:
        raise UsageError(f"rate_hz: must be positive, got {rate_hz}")
    if not 0 < cutoff_hz < rate_hz / 2:
        raise UsageError(
            f"cutoff: {cutoff_hz} Hz must lie between 0 and the Nyquist frequency {rate_hz / 2} Hz"
        )
    if order < 1:
        raise UsageError(f"order: must be >= 1, got {order}")
    return np.asarray(butter(order, cutoff_hz, btype="low", fs=rate_hz, output="sos"))


def _filter_runs(
    x: np.ndarray, sos: np.ndarray, pad: int, ok: np.ndarray | None = None
) -> np.ndarray:
    """sosfiltfilt over each finite run of rows of ``x`` (n, m), in place.

    ``ok`` (n,) bool: the rows known to be finite (default: checked here).
    """
    if ok is None:
        ok = np.isfinite(x).all(axis=1)
    for a, b in finite_runs(ok):
        if b - a < 2:
            continue  # a lone sample has no spectrum to filter
        x[a:b] = sosfiltfilt(sos, x[a:b], axis=0, padlen=min(pad, b - a - 1))
    return x


def lowpass(
    positions: np.ndarray,
    rate_hz: float,
    cutoff_hz: float,
    *,
    order: int = 4,
    max_gap_s: float = 0.05,
) -> tuple[np.ndarray, np.ndarray]:
    """Zero-phase Butterworth low-pass of sensor positions, NaN-aware.

    Parameters
    ----------
    positions : (n, ch, 3) float
        Sensor positions, mm, any frame; NaN where a sensor was not tracked.
    rate_hz : float
        Frame rate, Hz.
    cutoff_hz : float
        -3 dB cut-off of the single pass, Hz; below ``rate_hz / 2``.
    order : int
        Butterworth order of one pass (the forward-backward run squares the response).
    max_gap_s : float
        Holes up to this long (seconds) are spline-filled before filtering;
        longer ones stay NaN and split the filtering into independent stretches.

    Returns
    -------
    filtered : (n, ch, 3) float32
        Filtered positions, mm, same frame as the input.
    interpolated : (n, ch) bool
        Samples that were NaN in the input and are now filled in.
    """
    pos = np.asarray(positions)
    if pos.ndim != 3 or pos.shape[2] != 3:
        raise UsageError(f"positions: shape {pos.shape}, expected (n, ch, 3)")
    if max_gap_s < 0:
        raise UsageError(f"max_gap_s: must be >= 0, got {max_gap_s}")
    sos = _design(rate_hz, cutoff_hz, order)
    n, ch, _ = pos.shape
    interp = np.zeros((n, ch), bool)
    if n == 0:
        return pos.astype(np.float32), interp
    valid = tracked(pos)
    complete = valid.all(axis=0)
    out = np.empty((n, ch, 3), np.float32)
    # scipy's default edge padding (3·(2·sections+1) samples) is far shorter than a
    # low cut-off's impulse response; three periods of the cut-off keep the ends clean.
    pad = max(3 * (2 * len(sos) + 1), int(3 * rate_hz / cutoff_hz))
    if complete.any():
        # The usual case: no holes. One call over all complete channels at once
        # (without a masked copy in and out when that is every channel).
        whole = bool(complete.all())
        flat = (pos if whole else pos[:, complete]).reshape(n, -1).astype(np.float64)
        filt = _filter_runs(flat, sos, pad, np.ones(n, bool)).reshape(n, -1, 3)
        if whole:
            return filt.astype(np.float32), interp
        out[:, complete] = filt
    max_gap = int(round(max_gap_s * rate_hz))
    for c in np.flatnonzero(~complete):
        filled, rows = fill_short_gaps(pos[:, c], max_gap)
        out[:, c] = _filter_runs(filled, sos, pad)
        interp[:, c] = rows
    return out, interp
