"""Sync pulses: leading-edge detection in the audio and matching edges to frames.

Convention (``docs/sync.md``): the device's sync output rises at the sampling
instant of every frame whose ``seq % P == 0``, stays high for about 1 ms at
≥ 0.5 of full scale, and is recorded on one audio channel. The recorded
polarity may be inverted (an inverting input stage); the *leading* edge — the
transition away from the resting level — marks the frame either way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..clock_model import ClockSegment
from ..errors import SyncError, UsageError
from ..lazy_scipy import median_abs_deviation
from .robust import LineFit, from_zero, huber_line

__all__ = [
    "EdgeSet",
    "PulseMatch",
    "SyncChannelError",
    "detect_edges",
    "match_edges",
    "sync_channel_samples",
]

#: Schmitt-trigger levels, as fractions of the pulse amplitude.
_LOW, _HIGH = 0.35, 0.65
#: A channel whose pulse amplitude is below this (full scale = 1) is silent.
MIN_AMPLITUDE = 0.05
#: ... or whose amplitude is below this many noise sigmas.
MIN_SNR = 10.0
#: A sample at or beyond this magnitude sits on the converter's rail.
RAIL = 0.999


class SyncChannelError(SyncError):
    """The sync channel carries no usable pulses; ``kind`` is ``silent`` or ``clipped``."""

    def __init__(self, message: str, kind: str) -> None:
        super().__init__(message)
        self.kind = kind


@dataclass(frozen=True)
class EdgeSet:
    """Leading edges found on a sync channel.

    Attributes
    ----------
    positions : (k,) float64
        Sub-sample audio positions of the edges' mid-level crossings, samples
        (0 = first sample of the channel).
    widths : (k,) float64
        Pulse durations (leading to trailing edge), samples; NaN if the pulse is
        cut off by the end of the recording.
    polarity : int
        +1 if pulses go up from the resting level, -1 if they go down.
    baseline : float
        Resting level, full-scale units.
    amplitude : float
        Pulse height above (or below) the resting level, full-scale units.
    noise : float
        Robust standard deviation of the resting level, full-scale units.
    glitches : int
        Candidate pulses rejected for their width (spikes, dropouts).
    margin : float
        Samples at either end of the recording in which an edge cannot be
        measured (its resting level or plateau lies outside the audio); edges
        there are left out, and pulses there are not expected.
    """

    positions: np.ndarray
    widths: np.ndarray
    polarity: int
    baseline: float
    amplitude: float
    noise: float
    glitches: int
    margin: float = 0.0

    def __len__(self) -> int:
        return len(self.positions)


def _levels(x: np.ndarray, base: float, top: float, bottom: float) -> tuple[int, float, float]:
    """Polarity, pulse amplitude and noise sigma of a pulse train resting at ``base``
    (whose largest and smallest samples are ``top`` and ``bottom``)."""
    up, down = top - base, base - bottom
    sign = 1 if up >= down else -1
    peak = max(up, down)
    plateau = x[x > base + 0.5 * peak] if sign > 0 else x[x < base - 0.5 * peak]
    amp = float(np.median(np.abs(plateau - base))) if plateau.size else 0.0
    # From sample-to-sample differences, so slow baseline wander does not count as
    # noise; a stride keeps the temporary small on long recordings.
    stride = max(1, len(x) // 4_000_000)
    dx = x[1::stride] - x[:-1:stride]  # both ceil((n - 1) / stride) long
    # a difference of two samples has sqrt(2) times their noise
    noise = float(median_abs_deviation(dx, center=from_zero, scale="normal")) / np.sqrt(2.0)
    return sign, amp, noise


def _crossings(u: np.ndarray, level: float, upward: bool) -> np.ndarray:
    """Indices ``i`` where ``u`` goes above (below) ``level`` between ``i-1`` and ``i``."""
    above = u > level if upward else u < level
    return np.flatnonzero(above[1:] > above[:-1]) + 1  # True after False


def _schmitt_transitions(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rises (first sample above ``_HIGH`` after being below ``_LOW``) and falls (vice versa).

    Works on the sparse threshold crossings only, so a long recording needs no
    per-sample state array.
    """
    ups = _crossings(u, _HIGH, upward=True)
    downs = _crossings(u, _LOW, upward=False)
    at = np.concatenate([ups, downs])
    kind = np.concatenate([np.ones(ups.size, np.int8), -np.ones(downs.size, np.int8)])
    order = np.argsort(at, kind="stable")
    at, kind = at[order], kind[order]
    start = np.int8(1 if u[0] > _HIGH else -1)
    prev = np.concatenate([[start], kind[:-1]])
    change = kind != prev  # a crossing that flips the trigger's state
    return at[change & (kind == 1)], at[change & (kind == -1)]


def _gather(u: np.ndarray, start: np.ndarray, length: int) -> np.ndarray:
    """``u[start[i] : start[i] + length]`` for every ``i``, clipped to the array, as (k, length)."""
    ix = np.clip(start[:, None] + np.arange(length)[None, :], 0, len(u) - 1)
    return u[ix]


#: Half-width (taps) of the Lanczos kernel that interpolates between samples.
_LANCZOS_A = 6


def _interpolate(win: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Band-limited (Lanczos) value of each window row at fractional offset ``t[i]``.

    ``win`` is (k, 2a): samples at offsets ``-a+1 … a`` around the crossing interval.
    """
    taps = np.arange(-_LANCZOS_A + 1, _LANCZOS_A + 1)
    x = t[:, None] - taps[None, :]
    return (win * np.sinc(x) * np.sinc(x / _LANCZOS_A)).sum(axis=1)


def _level_window(rate_hz: float) -> int:
    """Samples of resting level (before) and plateau (after) an edge's mid level comes from."""
    return max(int(round(2.5e-4 * rate_hz)), 3)  # 0.25 ms


def edge_margin(rate_hz: float) -> int:
    """Samples an edge needs on either side to be measured (level windows and guard)."""
    return _LANCZOS_A + _level_window(rate_hz)


def _subsample_crossing(u: np.ndarray, rise: np.ndarray, rate_hz: float) -> np.ndarray:
    """Fractional positions where each edge crosses its local mid level.

    The mid level is halfway between the resting level just before the edge and
    the plateau just after it (robust to slow DC drift and AC-coupling droop).
    The crossing is located on the band-limited (Lanczos-windowed sinc)
    interpolant of the samples: a sound card's anti-aliasing filter makes the
    recorded edge band-limited, and sinc interpolation follows it where a
    chord between two samples would be off by several hundredths of a sample.
    """
    n = len(u)
    w = _level_window(rate_hz)
    guard = _LANCZOS_A
    before = np.median(_gather(u, rise - guard - w, w), axis=1)
    after = np.median(_gather(u, rise + guard, w), axis=1)
    thr = (0.5 * (before + after))[:, None]
    # the last sample below the mid level at or before the Schmitt point
    back = 8
    below = (_gather(u, rise - back, back + 1) - thr) < 0
    last_below = back - np.argmax(below[:, ::-1], axis=1)
    i = np.where(below.any(axis=1), rise - back + last_below, rise - 1)
    i = np.clip(i, _LANCZOS_A - 1, n - _LANCZOS_A - 1)
    win = _gather(u, i - _LANCZOS_A + 1, 2 * _LANCZOS_A) - thr
    # bracket on a coarse grid of the interval [i, i + 1], then refine by regula falsi
    grid = np.linspace(0.0, 1.0, 9)
    vals = np.stack([_interpolate(win, np.full(len(i), g)) for g in grid], axis=1)
    up = (vals[:, :-1] < 0) & (vals[:, 1:] >= 0)
    j = np.where(up.any(axis=1), np.argmax(up, axis=1), 0)
    rows = np.arange(len(i))
    ta, tb = grid[j], grid[j + 1]
    fa, fb = vals[rows, j], vals[rows, j + 1]
    for _ in range(6):
        tm = np.where(fb != fa, ta - fa * (tb - ta) / np.where(fb != fa, fb - fa, 1.0), ta)
        fm = _interpolate(win, tm)
        left = fm < 0
        ta, fa = np.where(left, tm, ta), np.where(left, fm, fa)
        tb, fb = np.where(left, tb, tm), np.where(left, fb, fm)
    t = np.where(fb != fa, ta - fa * (tb - ta) / np.where(fb != fa, fb - fa, 1.0), ta)
    return i + t


def detect_edges(
    signal: np.ndarray,
    rate_hz: float,
    *,
    pulse_width_s: float = 0.001,
    pulse_period_s: float | None = 1.0,
) -> EdgeSet:
    """Find the sync pulses' leading edges at sub-sample precision.

    Parameters
    ----------
    signal : (n,) array_like of float
        One audio channel, full scale ±1.
    rate_hz : float
        Audio sample rate, Hz.
    pulse_width_s : float
        Nominal pulse duration, s; pulses shorter than a quarter or longer than
        four times this are rejected as glitches.
    pulse_period_s : float or None
        Nominal pulse spacing, s, used only to judge clipping (how much time
        the pulses may spend on the rail).

    Returns
    -------
    EdgeSet

    Raises
    ------
    SyncError
        The channel is silent (no pulse stands clear of the noise) or clipped
        (it sits on the converter's rail more than the pulses alone could).
    """
    x = np.asarray(signal)
    if not np.issubdtype(x.dtype, np.floating):
        x = x.astype(np.float64)
    if x.ndim != 1:
        raise SyncError(f"sync channel: shape {x.shape}, expected one channel (n,)")
    if x.size < 16:
        raise SyncError(f"sync channel: only {x.size} samples")
    top, bottom = float(x.max()), float(x.min())  # NaN if any is, ±inf if any is
    if not (np.isfinite(top) and np.isfinite(bottom)):
        raise SyncError("sync channel: contains NaN or infinite samples")
    duty = pulse_width_s / pulse_period_s if pulse_period_s else 0.5
    on_rail = 0
    if top >= RAIL or bottom <= -RAIL:
        on_rail = int(np.count_nonzero(x >= RAIL)) + int(np.count_nonzero(x <= -RAIL))
    rail = on_rail / x.size
    if rail > 1.5 * duty + 0.002:
        raise SyncChannelError(
            f"sync channel is clipped: {rail:.1%} of samples on the rail "
            f"(pulses alone account for {duty:.1%}); lower the input gain",
            "clipped",
        )
    # Pulses are high a small fraction of the time, so the median is the resting level.
    # np.median would partition a copy of its own; it partitions this one, which
    # then holds the normalized signal.
    work = np.array(x, copy=True)
    base = float(np.median(work, overwrite_input=True))
    sign, amp, noise = _levels(x, base, top, bottom)
    if amp < MIN_AMPLITUDE or amp < MIN_SNR * noise:
        raise SyncChannelError(
            f"sync channel is silent: pulse amplitude {amp:.3g} of full scale, "
            f"noise {noise:.2g} (need >= {MIN_AMPLITUDE} and {MIN_SNR:g}x the noise)",
            "silent",
        )
    u = np.subtract(x, base, out=work)  # x - base, in x's dtype
    u *= sign / amp
    rises, falls = _schmitt_transitions(u)
    margin = edge_margin(rate_hz)
    # an edge at the very start or end of the recording has no resting level or no
    # plateau inside it: its crossing cannot be located, so it is not reported
    measurable = (rises >= margin) & (rises <= x.size - margin)
    rises = rises[measurable]
    if rises.size == 0:
        return EdgeSet(np.zeros(0), np.zeros(0), sign, base, amp, noise, 0, float(margin))
    nxt = np.searchsorted(falls, rises)
    widths = np.full(rises.size, np.nan)
    ok = nxt < falls.size
    widths[ok] = falls[nxt[ok]] - rises[ok]
    wn = pulse_width_s * rate_hz
    good = np.isnan(widths) | ((widths >= 0.25 * wn) & (widths <= 4.0 * wn))
    pos = _subsample_crossing(u, rises[good], rate_hz)
    return EdgeSet(pos, widths[good], sign, base, amp, noise, int((~good).sum()), float(margin))


@dataclass(frozen=True)
class PulseMatch:
    """Edges paired with pulse frames, and the robust line through them.

    Attributes
    ----------
    edge_index : (m,) int64
        Index into the :class:`EdgeSet` of each matched edge.
    seq : (m,) int64
        Seq of the pulse frame each edge belongs to.
    fit : LineFit or None
        Audio position against seq (``None`` with fewer than two matches).
    n_expected : int
        Pulse frames in the segment's seq range.
    n_outside : int
        Edges that fell outside the segment's seq range (audio recorded before
        or after the EMA stream).
    n_unmatched : int
        Edges inside the range that matched no pulse frame.
    n_duplicate : int
        Extra edges on a pulse frame that already had a closer one.
    """

    edge_index: np.ndarray
    seq: np.ndarray
    fit: LineFit | None
    n_expected: int
    n_outside: int
    n_unmatched: int
    n_duplicate: int

    @property
    def n_used(self) -> int:
        return self.fit.n_used if self.fit is not None else len(self.seq)

    @property
    def n_rejected(self) -> int:
        """Edges that were not used: unmatched, duplicates and fit outliers."""
        out = self.n_unmatched + self.n_duplicate
        if self.fit is not None:
            out += int((~self.fit.inliers).sum())
        return out


def _assign(
    positions: np.ndarray, line: ClockSegment, period: int, tol: float, phase: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest pulse seq (``≡ phase`` mod ``period``) of each edge by ``line``; keep
    those within ``tol`` periods."""
    q = (line.seq_at(positions) - phase) / period
    k = np.round(q)
    ok = np.abs(q - k) <= tol
    return np.flatnonzero(ok), (k[ok] * period + phase).astype(np.int64)


def match_edges(
    edges: EdgeSet,
    coarse: ClockSegment,
    period: int,
    seq_range: tuple[int, int],
    *,
    pulse_seqs: np.ndarray | None = None,
    audio_len: int | None = None,
    window: tuple[float, float] = (-np.inf, np.inf),
    phase: int = 0,
) -> PulseMatch:
    """Pair edges with the pulse frames of one clock segment and fit a line.

    The coarse line (host-time fit, or "audio and EMA started together") must
    place the first pulses within half a pulse period; it only decides which
    pulse is which. Matching then bootstraps: fit the first few pulses, use
    that line to match twice as many, refit, and so on, so drift of any
    plausible size cannot slip a pulse over a long trial.

    Parameters
    ----------
    edges : EdgeSet
        Leading edges of the whole audio recording.
    coarse : ClockSegment
        Approximate seq → audio position line for this segment.
    period : int
        Pulse period ``P`` in frames: pulses are at ``seq % P == phase``.
    seq_range : (int, int)
        ``[seq_start, seq_end)`` of the segment.
    pulse_seqs : (p,) int64, optional
        Seqs that carry a pulse if known (frames flagged SYNC); default: every
        multiple of ``period`` in the range.
    audio_len : int, optional
        Audio length, samples: pulse frames the fitted line puts outside the
        audio, or within ``edges.margin`` of its ends, are not expected
        (``PulseMatch.n_expected``).
    window : (float, float)
        Stored-audio positions ``[start, end)`` this segment's audio spans
        (between two overflows, which are exact where host time is not):
        edges outside belong to another segment, and pulses there are not
        expected. Within ``edges.margin`` of a bound the audio jumps: no edge
        there is believed or expected either.
    phase : int
        ``seq % period`` of the pulse frames: 0, but after a device restart that
        the host numbered on (seq keeps rising, the device's counter started
        again) the frames flagged SYNC say which.

    Returns
    -------
    PulseMatch
    """
    lo, hi = seq_range
    pos_all = edges.positions
    # edges the coarse line puts inside the segment (half a period of slack each side)
    s_coarse = coarse.seq_at(pos_all)
    # the audio breaks at a window's bounds: an edge there is the break's, not a pulse's
    w0, w1 = window[0] + edges.margin, window[1] - edges.margin
    in_window = (pos_all >= w0) & (pos_all < w1)
    inside = np.flatnonzero(
        (s_coarse >= lo - period / 2) & (s_coarse < hi + period / 2) & in_window
    )
    n_out = len(pos_all) - inside.size
    pos = pos_all[inside]
    order = np.argsort(pos)
    pos, inside = pos[order], inside[order]
    line = coarse
    n_take = min(8, pos.size)
    idx = np.zeros(0, np.int64)
    seqs = np.zeros(0, np.int64)
    while True:
        idx, seqs = _assign(pos[:n_take], line, period, 0.35 if line is coarse else 0.25, phase)
        if len(np.unique(seqs)) >= 2:
            f = huber_line(seqs.astype(np.float64), pos[idx], min_scale=1e-3)
            line = ClockSegment(lo, hi, float(f(lo)), float(f.slope), "pulses")
        if n_take >= pos.size:
            break
        n_take = min(2 * n_take, pos.size)
    # final assignment over all edges with the refined line
    # (still the coarse line if fewer than two pulses: keep its wider tolerance)
    idx, seqs = _assign(pos, line, period, 0.35 if line is coarse else 0.25, phase)
    known = np.arange(-(-(lo - phase) // period) * period + phase, hi, period, dtype=np.int64)
    if pulse_seqs is not None:
        known = np.intersect1d(known, np.asarray(pulse_seqs, np.int64))
    in_range = np.isin(seqs, known)
    n_out += int((~in_range & ((seqs < lo) | (seqs >= hi))).sum())
    n_unmatched = pos.size - idx.size + int((~in_range & (seqs >= lo) & (seqs < hi)).sum())
    idx, seqs = idx[in_range], seqs[in_range]
    # one edge per pulse: keep the one closest to the line
    resid = np.abs(pos[idx] - line.position(seqs))
    by = np.lexsort((resid, seqs))
    idx, seqs = idx[by], seqs[by]
    first = np.ones(seqs.size, bool)
    first[1:] = seqs[1:] != seqs[:-1]
    n_dup = int((~first).sum())
    idx, seqs = idx[first], seqs[first]
    fit = (
        huber_line(seqs.astype(np.float64), pos[idx], min_scale=1e-3)
        if len(np.unique(seqs)) >= 2
        else None
    )
    if audio_len is not None:
        p_known = line.position(known) if fit is None else fit(known.astype(np.float64))
        measurable = (p_known >= edges.margin) & (p_known <= audio_len - edges.margin)
        measurable &= (p_known >= w0) & (p_known < w1)
        # a pulse right at the margin may still have been measured: then it counts
        known = known[measurable | np.isin(known, seqs)]
    return PulseMatch(inside[idx], seqs, fit, known.size, n_out, n_unmatched, n_dup)


def sync_channel_samples(audio: np.ndarray, sync_channel: int) -> np.ndarray:
    """Column ``sync_channel`` (0-based) of ``(n, channels)`` audio, checked.

    Raises
    ------
    UsageError
        The index does not name a channel; the message names ``sync_channel``.
    """
    a = np.asarray(audio)
    if a.ndim == 1:
        a = a[:, None]
    n_ch = a.shape[1]
    if not 0 <= sync_channel < n_ch:
        raise UsageError(
            f"sync_channel={sync_channel}: the audio has {n_ch} channel(s), "
            f"so the 0-based index must be 0..{n_ch - 1}"
        )
    return a[:, sync_channel]
