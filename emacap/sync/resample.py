"""Resampling onto the audio time base.

EMA values are moved onto a frame grid aligned with the audio — grid point
``j`` lies at audio sample ``j * audio_rate_hz / grid_rate_hz`` — through a
:class:`~emacap.clock_model.ClockModel`. Audio is resampled with
``scipy.signal.resample_poly`` (48 → 16 kHz for speech models); use
:meth:`ClockModel.with_audio_rate` for the matching map.

Gaps are explicit: a grid point gets a value only from frames of one
contiguous, tracked run (consecutive seqs, finite values). Anything that would
need a frame across a gap (lost frames, a sensor dropout) is NaN.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import numpy.typing as npt

from ..clock_model import ClockModel
from ..errors import UsageError
from ..lazy_scipy import firwin, resample_poly

__all__ = ["METHODS", "frame_grid", "resample_frames", "resample_audio"]

#: ``nearest``: the closest frame within half a frame; ``linear``: between the two
#: neighbouring frames; ``polyphase``: band-limited (anti-aliased) resampling.
METHODS: tuple[str, ...] = ("nearest", "linear", "polyphase")

#: Polyphase: intermediate oversampling before the final linear interpolation.
_OVERSAMPLE = 4


def frame_grid(n_audio: int, audio_rate_hz: float, grid_rate_hz: float) -> np.ndarray:
    """Audio sample positions of an audio-aligned frame grid.

    Parameters
    ----------
    n_audio : int
        Audio length, samples.
    audio_rate_hz, grid_rate_hz : float
        Audio rate and grid rate (e.g. 48000 and 50 → a point every 960 samples), Hz.

    Returns
    -------
    (m,) float64
        ``j * audio_rate_hz / grid_rate_hz`` for every ``j`` inside the audio.
    """
    if grid_rate_hz <= 0 or audio_rate_hz <= 0:
        raise UsageError(
            f"grid rate {grid_rate_hz} Hz / audio rate {audio_rate_hz} Hz: must be > 0"
        )
    step = audio_rate_hz / grid_rate_hz
    return np.arange(int(np.ceil(n_audio / step)), dtype=np.float64) * step


def _runs(seq: np.ndarray, finite: np.ndarray) -> list[tuple[int, int]]:
    """``[a, b)`` index ranges of consecutive seqs whose values are all finite."""
    brk = np.ones(len(seq) + 1, bool)
    brk[1:-1] = (np.diff(seq) != 1) | (finite[1:] != finite[:-1])
    edges = np.flatnonzero(brk)
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True) if finite[a]]


def _nearest(v: np.ndarray, seq: np.ndarray, s: np.ndarray) -> np.ndarray:
    i = np.clip(np.searchsorted(seq, s), 1, len(seq) - 1)
    i = np.where(np.abs(seq[i - 1] - s) <= np.abs(seq[i] - s), i - 1, i)
    out = v[i].astype(np.float64)
    # written so that a NaN seq (audio inside a clock jump) also gives NaN
    out[~(np.abs(seq[i] - s) <= 0.5)] = np.nan
    return out


def _linear(v: np.ndarray, seq: np.ndarray, s: np.ndarray) -> np.ndarray:
    i = np.clip(np.searchsorted(seq, s, side="right") - 1, 0, len(seq) - 2)
    frac = s - seq[i]
    f = frac.reshape((-1,) + (1,) * (v.ndim - 1))
    # NaN in either neighbour propagates: a tracked value is never pulled across a dropout
    out = v[i] + f * (v[i + 1] - v[i])
    out[(frac < 0) | (frac > 1) | (seq[i + 1] - seq[i] != 1)] = np.nan
    # a position exactly on a frame takes that frame, whatever its neighbours hold
    k = np.clip(np.searchsorted(seq, s), 0, len(seq) - 1)
    hit = seq[k] == s
    out[hit] = v[k[hit]]
    return out


def _polyphase(
    v: np.ndarray, seq: np.ndarray, s: np.ndarray, frame_rate_hz: float, grid_rate_hz: float
) -> np.ndarray:
    base = min(grid_rate_hz, frame_rate_hz)
    up_down = Fraction(_OVERSAMPLE * base / frame_rate_hz).limit_denominator(100)
    up, down = up_down.numerator, up_down.denominator
    fs_up = frame_rate_hz * up
    fc = 0.5 * base  # the grid's Nyquist frequency (or the frames', when upsampling)
    half = 10 * int(np.ceil(fs_up / (2 * fc)))
    h = firwin(2 * half + 1, fc, window=("kaiser", 5.0), fs=fs_up)
    # each polyphase branch sums to exactly 1/up (resample_poly scales by up), so a
    # constant stays exactly constant: a sensor at rest must not ripple on the grid
    for k in range(up):
        h[k::up] /= h[k::up].sum() * up
    step = down / up  # frames per intermediate sample
    flat = v.reshape(len(v), -1).astype(np.float64)
    out = np.full((len(s), flat.shape[1]), np.nan)
    finite = np.isfinite(flat)
    # columns sharing a dropout pattern share runs, and are filtered together
    patterns, group = np.unique(finite, axis=1, return_inverse=True)
    for g in range(patterns.shape[1]):
        cols = np.flatnonzero(group.ravel() == g)
        for a, b in _runs(seq, patterns[:, g]):
            inside = np.flatnonzero((s >= seq[a]) & (s <= seq[b - 1]))
            if inside.size == 0:
                continue
            if b - a == 1:
                out[np.ix_(inside, cols)] = flat[a, cols]
                continue
            y = resample_poly(flat[a:b][:, cols], up, down, axis=0, window=h, padtype="line")
            out[np.ix_(inside, cols)] = _interp_rows(y, (s[inside] - seq[a]) / step)
    return out.reshape((len(s),) + v.shape[1:])


def _interp_rows(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Rows of ``y`` (m, k) linearly interpolated at fractional row indices ``x``, clamped."""
    if len(y) == 1:
        return np.repeat(y, len(x), axis=0)
    j = np.clip(np.floor(x).astype(np.int64), 0, len(y) - 2)
    # the run's last frame may lie a fraction of a step past the last row: clamp
    f = np.clip(x - j, 0.0, 1.0)[:, None]
    return y[j] + f * (y[j + 1] - y[j])


def resample_frames(
    values: npt.ArrayLike,
    seq: npt.ArrayLike,
    model: ClockModel,
    positions: npt.ArrayLike,
    method: str = "linear",
    grid_rate_hz: float | None = None,
) -> np.ndarray:
    """EMA values at audio sample positions.

    Parameters
    ----------
    values : (n, ...) array_like of float
        Per-frame values, e.g. positions (n, ch, 3) in mm. NaN = not tracked.
    seq : (n,) array_like of int
        Strictly increasing frame counters of ``values``.
    model : ClockModel
        Seq ↔ audio sample map, at the audio rate ``positions`` refer to.
    positions : (m,) array_like of float
        Audio sample positions wanted (e.g. from :func:`frame_grid`).
    method : str
        One of :data:`METHODS`.
    grid_rate_hz : float, optional
        Rate of the grid, Hz; ``polyphase`` needs it to set its anti-aliasing
        cutoff (default: inferred from the spacing of ``positions``).

    Returns
    -------
    (m, ...) float64
        NaN where the position lies in a gap, outside the frames, or needs an
        untracked frame.
    """
    v = np.asarray(values)
    sq = np.asarray(seq, dtype=np.int64)
    p = np.asarray(positions, dtype=np.float64)
    if method not in METHODS:
        raise UsageError(f"method={method!r}: choose one of {', '.join(METHODS)}")
    if v.ndim < 1 or len(v) != len(sq):
        raise UsageError(f"resample: {len(sq)} seqs but values of shape {v.shape}")
    if len(sq) < 2:
        raise UsageError("resample: need at least 2 frames")
    if np.any(np.diff(sq) <= 0):
        raise UsageError("resample: seq must be strictly increasing")
    s = model.seq_at(p)
    if method == "nearest":
        return _nearest(v, sq, s)
    if method == "linear":
        return _linear(v.astype(np.float64), sq, s)
    if grid_rate_hz is None:
        if len(p) < 2:
            raise UsageError("resample: polyphase needs grid_rate_hz for fewer than 2 positions")
        grid_rate_hz = model.audio_rate_hz / float(np.median(np.diff(p)))
    return _polyphase(v, sq, s, model.frame_rate_hz, grid_rate_hz)


def resample_audio(
    samples: npt.ArrayLike, rate_hz: float = 48000.0, target_hz: float = 16000.0
) -> np.ndarray:
    """Resample audio with ``scipy.signal.resample_poly`` (anti-aliased, sample 0 kept at t = 0).

    Parameters
    ----------
    samples : (n,) or (n, channels) array_like of float
        Full scale ±1.
    rate_hz, target_hz : float
        Input and output rates, Hz; their ratio must be a fraction with a
        denominator of at most 1000 (48000 → 16000 is 1/3).

    Returns
    -------
    (ceil(n * target / rate),) or (…, channels) float32
    """
    x = np.asarray(samples, dtype=np.float32)
    if not np.isfinite(x).all():
        raise UsageError("resample_audio: audio contains NaN or infinite samples")
    ratio = Fraction(target_hz / rate_hz).limit_denominator(1000)
    if abs(float(ratio) - target_hz / rate_hz) > 1e-9 * target_hz / rate_hz:
        raise UsageError(f"resample_audio: {rate_hz:g} → {target_hz:g} Hz is not a simple ratio")
    y = resample_poly(x, ratio.numerator, ratio.denominator, axis=0)
    return y.astype(np.float32, copy=False)
