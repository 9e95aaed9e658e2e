"""Audio overflows: which to undo, where to cut at the others, and lines across them.

An overflow (PortAudio's input overflow, a stall of the capture thread) may lose
samples from the stored audio, so host time splits its fit there
(:func:`~emacap.sync.hosttime.fit_host_time`). Many overflows lose nothing (a
late callback): :func:`merge_lossless_overflows` undoes those splits, by the
pulses where both sides hold some, else by host time. Where an overflow did
lose samples, :func:`place_overflow_cuts` moves the cut to the frame the pulses
put at the stored-audio position of the break (exact, where host time is not),
and :func:`anchored` carries a pulse line across it onto a stretch without
pulses, shifted by the loss host time measures (:func:`host_loss`).

Positions are stored-audio samples; seq is the EMA frame counter.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from ..clock_model import ClockSegment
from .hosttime import HostTimeFit
from .pulses import PulseMatch
from .quality import DRIFT_LIMIT_PPM, SegmentQuality
from .steps import on_one_line

__all__ = ["Run", "anchored", "host_loss", "merge_lossless_overflows", "place_overflow_cuts"]


@dataclass
class Run:
    """Neighbouring ranges merged across overflows, while deciding which to merge."""

    lo: int
    hi: int
    first: HostTimeFit | None  # host-time fit of the first range (coarse guess)
    last: HostTimeFit | None  # ... and of the last (loss at the next overflow)
    pulses: bool
    losses: list[tuple[int, float, float]] = field(default_factory=list)  # by host time

    def take(self, other: Run, loss: tuple[int, float, float] | None = None) -> None:
        """Absorb the run just after this one."""
        self.hi, self.last = other.hi, other.last
        self.pulses |= other.pulses
        self.losses += other.losses + ([loss] if loss else [])


#: A line through pulses across overflows keeps the rate of the pulses on one side to
#: this, beyond their statistical error ...
_RATE_TOL = 50e-6


def same_rate(merged: PulseMatch, sides: Sequence[PulseMatch], nominal_ratio: float) -> bool:
    """Whether a line through pulses across overflows has the rate of its parts.

    Losses at regular intervals make a staircase that one line fits perfectly,
    at a rate off by their average. The reference is the first side whose own
    pulses give a rate; without one, a sound card's plausible drift (±500 ppm).
    Host time is no reference: a stall's backlog bends it.
    """
    f = merged.fit
    if f is None:
        return False
    ref = next((s.fit for s in sides if s.fit is not None), None)
    if ref is None:
        return abs(f.slope / nominal_ratio - 1.0) <= DRIFT_LIMIT_PPM * 1e-6
    tol = 3.0 * float(np.hypot(ref.se_slope, f.se_slope)) / ref.slope + _RATE_TOL
    return abs(f.slope / ref.slope - 1.0) <= tol


def host_loss(before: HostTimeFit, after: HostTimeFit) -> tuple[int, float, float]:
    """Samples lost at the overflow between two host-time pieces: (seq, loss, standard error).

    Both pieces share the frame line and the audio rate, so their maps differ
    by the samples lost, at any seq; each offset is known to its audio
    jitter over the square root of its stamps.
    """
    cut = after.segment.seq_start
    loss = float(before.segment.position(cut) - after.segment.position(cut))
    se_s = 1e-6 * float(
        np.hypot(
            before.audio_jitter_us / np.sqrt(max(before.n_audio_stamps, 1)),
            after.audio_jitter_us / np.sqrt(max(after.n_audio_stamps, 1)),
        )
    )
    return cut, loss, se_s


def place_overflow_cuts(
    segs: list[ClockSegment],
    quals: list[SegmentQuality],
    hosts: list[tuple[HostTimeFit | None, HostTimeFit | None]],
    fixed: set[int],
) -> None:
    """Move each cut at an audio overflow to the frame a pulse line puts there, in place.

    Host time places the cut only to within its jitter, so frames near it
    would be mapped by the wrong line, off by the samples lost. The overflow's
    stored-sample position is exact: the frames a pulse line (the one before,
    else the one after) puts at or after it belong to the later segment.
    """
    for k in range(1, len(segs)):
        a, b = segs[k - 1], segs[k]
        first = hosts[k][0]
        if b.seq_start in fixed or first is None or first.audio_start is None:
            continue
        line = a if a.method == "pulses" else b if b.method == "pulses" else None
        if line is None:
            continue
        cut = int(np.ceil(float(line.seq_at(first.audio_start))))
        if not a.seq_start < cut < b.seq_end or cut == b.seq_start:
            continue
        segs[k - 1] = replace(a, seq_end=cut)
        segs[k] = replace(b, seq_start=cut, offset=float(b.position(cut)))
        quals[k - 1].seq_end = quals[k].seq_start = cut


def anchored(
    line: ClockSegment,
    lo: int,
    hi: int,
    loss: tuple[int, float, float],
    audio_rate_hz: float,
    *,
    after: bool,
) -> tuple[ClockSegment, SegmentQuality, str] | None:
    """A pulse-free range beside a pulse line, across an overflow: that line, shifted.

    The shift is the loss host time puts at the overflow (``host_loss``):
    a difference of two host-time maps, so the streams' unobservable latency
    asymmetry cancels. Host time cannot tell lost samples from a latency that
    grew in a stall, so the shift itself may be all wrong: it bounds the
    expected error. ``after``: the range follows ``line``'s (else precedes it).
    ``None`` if the shifted line would not advance past its neighbour.
    """
    _cut, lost, se = loss
    offset = float(line.position(lo)) + (-lost if after else lost)
    lo_line = line.offset if after else offset
    hi_line = offset if after else line.offset
    if hi_line <= lo_line:
        return None
    err_us = (abs(lost) / audio_rate_hz + 3.0 * se) * 1e6
    seg = ClockSegment(lo, hi, offset, line.ratio, "pulse+host-time")
    q = SegmentQuality(lo, hi, "pulse+host-time", 0.0, err_us / np.sqrt(3.0), err_us)
    note = (
        f"seq {lo}..{hi}: no pulse; the pulse line {'before' if after else 'after'} it, "
        f"shifted by the {lost:+.1f} ± {se * audio_rate_hz:.1f} samples that host time puts "
        "lost at the overflow between (or a latency that grew there)"
    )
    return seg, q, note


def merge_lossless_overflows(
    ranges: list[tuple[int, int]],
    ema_starts: set[int],
    host_fits: dict[tuple[int, int], HostTimeFit],
    match: Callable[[int, int, HostTimeFit | None], PulseMatch | None],
    plausible: Callable[[PulseMatch], bool],
    audio_rate_hz: float,
    nominal_ratio: float,
) -> list[Run]:
    """Undo the splits at audio overflows that lost no samples.

    Host time must split at an overflow (the stored samples may have lost
    time there), but PortAudio also flags overflows that dropped nothing (a
    late callback). Only ranges split by overflows (not by the EMA stream) merge:

    1. By the pulses: a run of ranges whose first and last hold a matched
       pulse merges when one line through all its pulses leaves none farther
       than ``max(0.25 sample, 6 sigma)`` from it: a loss of one whole sample
       would leave about half a sample, and its rate agrees with the rate of
       the pulses on either side alone (losses at every pulse would fake a
       straight line of another rate).
       Ranges in between may hold no pulse: an overflow never adds samples, so
       no net loss means none at any of them.
    2. By host time, for a pulse-free range next to one with pulses (the
       recording's first or last moments, or where the pulses showed a loss):
       it joins its neighbour when the loss host time puts at the overflow
       between them is within three standard errors (or half a sample) of
       none. That error is kept (``Run.losses``) for the expected error.
    """
    runs: list[Run] = []
    pending: list[Run] = []  # pulse-free ranges after the last run

    def pulses_in(lo: int, hi: int, h: HostTimeFit | None) -> PulseMatch | None:
        m = match(lo, hi, h)
        return m if m is not None and len(m.seq) and plausible(m) else None

    for lo, hi in ranges:
        h = host_fits.get((lo, hi))
        own = pulses_in(lo, hi, h)
        cur = Run(lo, hi, h, h, own is not None)
        if runs and lo not in ema_starts and runs[-1].pulses and own is not None:
            m = pulses_in(runs[-1].lo, hi, runs[-1].first)
            left = pulses_in(runs[-1].lo, runs[-1].hi, runs[-1].first)
            sides = [x for x in (left, own) if x is not None]
            if (
                m is not None
                and m.fit is not None
                and on_one_line(m.fit)
                and same_rate(m, sides, nominal_ratio)
            ):
                for r in [*pending, cur]:
                    runs[-1].take(r)
                pending = []
                continue
        if cur.pulses or not runs or lo in ema_starts:
            runs += pending
            runs.append(cur)
            pending = []
        else:
            pending.append(cur)
    runs += pending

    changed = True
    while changed:
        changed = False
        for k in range(len(runs) - 1):
            a, b = runs[k], runs[k + 1]
            if b.lo in ema_starts or a.pulses == b.pulses or a.last is None or b.first is None:
                continue
            loss = host_loss(a.last, b.first)
            if abs(loss[1]) <= max(3.0 * loss[2] * audio_rate_hz, 0.5):
                a.take(b, loss)
                del runs[k + 1]
                changed = True
                break
    return runs
