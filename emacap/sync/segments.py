"""One clock segment per method, and the checks :func:`~emacap.sync.synchronize` applies.

Each builder turns what a range of seq has (a pulse fit, one pulse, a host-time
fit) into a :class:`~emacap.clock_model.ClockSegment` (seq → stored-audio sample)
and its :class:`~emacap.sync.quality.SegmentQuality` (errors in µs).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..clock_model import METHODS, ClockModel, ClockSegment
from .hosttime import HostTimeFit
from .pulses import PulseMatch
from .quality import SegmentQuality

__all__ = [
    "coarse_guess",
    "host_segment",
    "plausible",
    "pooled_rms",
    "pulse_segment",
    "single_pulse_segment",
    "untangle",
]

#: Relative rate uncertainty assumed when nothing measured the drift.
_UNKNOWN_DRIFT = 1e-4
#: ... and of a rate taken from a neighbouring pulse fit (they give it to < 0.1 ppm).
_PULSE_RATE_SE = 1e-6
#: Pulses are believed only if the line through them is a plausible clock ...
_MAX_DRIFT_PPM = 20_000.0
#: ... with edges this close to it (s) ...
_MAX_SIGMA_S = 5e-4
#: ... and at least this fraction of the edges in the span on it.
_MIN_ON_LINE = 0.5


def pulse_segment(
    m: PulseMatch, lo: int, hi: int, audio_rate_hz: float
) -> tuple[ClockSegment, SegmentQuality]:
    f = m.fit
    assert f is not None
    grid = np.linspace(lo, hi - 1, 65)
    se = f.se_at(grid) / audio_rate_hz * 1e6
    res = f.residuals[f.inliers] / audio_rate_hz * 1e6
    seg = ClockSegment(lo, hi, float(f(lo)), float(f.slope), "pulses")
    q = SegmentQuality(
        lo,
        hi,
        "pulses",
        0.0,
        expected_rms_us=float(np.sqrt(np.mean(se**2))),
        expected_max_us=float(se.max()),
        residual_rms_us=float(np.sqrt(np.mean(res**2))),
        residual_max_us=float(np.abs(res).max()),
    )
    return seg, q


def single_pulse_segment(
    pos: float,
    pseq: int,
    lo: int,
    hi: int,
    host: HostTimeFit | None,
    nominal_ratio: float,
    audio_rate_hz: float,
    pulse_rate: float | None = None,
) -> tuple[ClockSegment, SegmentQuality]:
    """One pulse: the offset from it, the rate from the pulse fit before it (across an
    overflow: one sound card, one rate), else from host time, else nominal."""
    if pulse_rate is not None:
        ratio, rel, method = pulse_rate, _PULSE_RATE_SE, "pulses"
    elif host is not None:
        ratio, rel, method = host.segment.ratio, host.ratio_rel_se, "pulse+host-time"
    else:
        # without host time the drift is unknown: assume a sound card's typical 100 ppm
        ratio, rel, method = nominal_ratio, _UNKNOWN_DRIFT, "nominal"
    far = max(abs(pseq - lo), abs(hi - 1 - pseq))
    # the offset is pinned at the pulse; the rate's error grows linearly away from it
    err_max = far * ratio * rel / audio_rate_hz * 1e6
    seg = ClockSegment(lo, hi, pos - (pseq - lo) * ratio, ratio, method)
    return seg, SegmentQuality(lo, hi, method, 0.0, err_max / np.sqrt(3.0), err_max)


def host_segment(
    h: HostTimeFit, latency_uncertainty_s: float | None, span: tuple[int, int]
) -> tuple[ClockSegment, SegmentQuality, str]:
    """A host-time segment over ``span``; its expected error adds the latency term to the
    statistical one.

    A constant difference between the streams' transport latencies is invisible
    to the fits. Unless it was measured (``latency_uncertainty_s``), assume it
    is as large as the larger stream's jitter: both come from the same queues.
    ``span`` may differ from ``h``'s range (a range merged across overflows).
    """
    lo, hi = span
    s = ClockSegment(lo, hi, float(h.segment.position(lo)), h.segment.ratio, "host-time")
    lat_us = (
        max(h.frame_jitter_us, h.audio_jitter_us)
        if latency_uncertainty_s is None
        else latency_uncertainty_s * 1e6
    )
    q = SegmentQuality(
        s.seq_start,
        s.seq_end,
        "host-time",
        0.0,
        float(np.hypot(h.expected_rms_us, lat_us)),
        float(np.hypot(h.expected_max_us, lat_us)),
    )
    note = (
        f"seq {s.seq_start}..{s.seq_end} by host time: statistical error "
        f"{h.expected_rms_us:.1f} µs RMS (jitter {h.frame_jitter_us:.0f} µs EMA, "
        f"{h.audio_jitter_us:.0f} µs audio), plus an unobservable latency asymmetry "
        f"taken as ±{lat_us:.0f} µs"
    )
    return s, q, note


def coarse_guess(
    lo: int,
    hi: int,
    coarse: ClockModel | None,
    host: HostTimeFit | None,
    prev: ClockSegment | None,
    nominal_ratio: float,
) -> ClockSegment:
    """The line that decides which edge is which pulse, for seq ``lo..hi``.

    In order: the caller's ``coarse`` model, the host-time fit, the previous
    segment carried on, or "audio sample 0 is the first frame".
    """
    if coarse is not None:
        return ClockSegment(lo, hi, float(coarse.position(lo)), float(coarse.segments[0].ratio))
    if host is not None:
        return host.segment
    if prev is not None:
        return ClockSegment(
            lo, hi, prev.end_position + (lo - prev.seq_end) * prev.ratio, prev.ratio
        )
    return ClockSegment(lo, hi, 0.0, nominal_ratio, "nominal")


def untangle(
    segs: list[ClockSegment], quals: list[SegmentQuality], audio_rate_hz: float
) -> list[str]:
    """Make segment starts advance in audio, in place, and say where that took a guess.

    Host-time lines can start before the segment they follow (a stall's backlog,
    many overflows close together). The weaker of the two segments (by method)
    then carries the other's line over its range instead, and its expected
    maximum error becomes the jump it would have made. Where carrying a line back
    would undo the pair before, the earlier line is carried forward instead, so
    one pass from the start leaves every start advanced.
    """
    notes: list[str] = []
    for k in range(1, len(segs)):
        if segs[k].offset > segs[k - 1].offset:
            continue
        a, b = segs[k - 1], segs[k]
        back = replace(a, offset=float(b.position(a.seq_start)), ratio=b.ratio)
        # carry b's line back over a weaker a, unless that would move a's start before
        # its own predecessor's (two stronger lines that disagree around a weak one):
        # then a's line goes forward over b, so that every start stays advanced
        if METHODS.index(a.method) > METHODS.index(b.method) and (
            k == 1 or back.offset > segs[k - 2].offset
        ):
            i, fixed = k - 1, back
        else:
            i, fixed = k, replace(b, offset=float(a.position(b.seq_start)), ratio=a.ratio)
        err_us = abs(fixed.offset - segs[i].offset) / audio_rate_hz * 1e6
        segs[i] = fixed
        quals[i].expected_max_us = max(quals[i].expected_max_us, err_us)
        notes.append(
            f"seq {fixed.seq_start}..{fixed.seq_end}: its {fixed.method} line would "
            f"not advance past its neighbour's; the neighbour's line is carried over it "
            f"(it may be {err_us / 1e3:.1f} ms off)"
        )
    return notes


def plausible(m: PulseMatch, nominal_ratio: float, audio_rate_hz: float) -> bool:
    """Whether matched edges look like sync pulses rather than speech or hum."""
    in_span = len(m.seq) + m.n_unmatched + m.n_duplicate
    if m.fit is None:
        return len(m.seq) == 1 and in_span == 1
    return (
        abs(m.fit.slope / nominal_ratio - 1.0) * 1e6 <= _MAX_DRIFT_PPM
        and m.fit.sigma <= _MAX_SIGMA_S * audio_rate_hz
        and m.n_used >= _MIN_ON_LINE * in_span
    )


def pooled_rms(quals: list[SegmentQuality]) -> float | None:
    """RMS residual over all pulses of the pulse segments (``None`` if there are none)."""
    n = sum(q.pulses_used for q in quals)
    if not quals or n == 0:
        return None
    return float(np.sqrt(sum((q.residual_rms_us or 0.0) ** 2 * q.pulses_used for q in quals) / n))
