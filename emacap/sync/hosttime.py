"""The fallback: align EMA and audio through the host's monotonic clock.

Each stream's counter (EMA ``seq``; the audio sample count at the end of each
captured block) is regressed against the host's reception time, robustly and
piecewise between breaks, like pyxdf's jitter removal (``_jitter_removal``: a
least-squares line of time stamps against sample index per segment). The audio
pieces between overflows share one rate, fitted on the longest of them. The two
lines are then composed: seq → host time → audio sample.

What this cannot see: a *constant* difference between the two streams'
transport latencies (USB/TCP buffering vs. the audio driver's period) shifts
the whole map. The expected error reported is the statistical one of the two
fits; docs/sync.md discusses the latency term.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from itertools import pairwise

import numpy as np

from ..clock_model import ClockSegment
from ..errors import SyncError
from ..model import AudioBlock, FrameBlock
from .robust import LineFit, huber_line, huber_offset

__all__ = ["HostStamps", "HostTimeFit", "fit_host_time", "dejitter_ns"]

#: Host timestamps are nanoseconds; the fits work in seconds from this origin.
_NS = 1e-9


@dataclass(frozen=True)
class HostStamps:
    """Host reception times of one stream's sample counter.

    Attributes
    ----------
    counter : (n,) float64
        Stream position at each stamp: EMA seq, or audio samples received.
    host_ns : (n,) int64
        ``time.monotonic_ns()`` when that position reached the host.
    breaks : (b,) int64
        Indices where the counter's relation to time broke (audio overflow,
        device reconnect); each starts a new piece.
    """

    counter: np.ndarray
    host_ns: np.ndarray
    breaks: np.ndarray

    def __post_init__(self) -> None:
        c = np.asarray(self.counter, np.float64)
        h = np.asarray(self.host_ns, np.int64)
        if c.shape != h.shape or c.ndim != 1:
            raise SyncError(f"host stamps: counter {c.shape} and host_ns {h.shape} differ")
        object.__setattr__(self, "counter", c)
        object.__setattr__(self, "host_ns", h)
        object.__setattr__(self, "breaks", np.asarray(self.breaks, np.int64))

    @classmethod
    def from_frames(cls, frames: FrameBlock) -> HostStamps | None:
        """Seq against ``host_time_ns``; ``None`` if the frames carry no host times (files)."""
        h = frames.host_time_ns
        if len(h) < 2 or not np.any(h != h[0]):
            return None
        return cls(frames.seq.astype(np.float64), h, np.zeros(0, np.int64))

    @classmethod
    def from_audio_blocks(cls, blocks: Sequence[AudioBlock]) -> HostStamps | None:
        """Samples stored up to each block's end against its ``host_time_ns``.

        The counter is the position in the concatenated samples (what a trial
        stores), not ``first_sample``, so it stays meaningful across overflows.
        A block reaches the host after its last sample was converted, so its
        stamp belongs to its end. Blocks flagged ``overflow`` start a new piece.
        Blocks without a host time (0) count their samples but give no stamp.
        ``None`` if fewer than two blocks have a host time.
        """
        stamped = np.flatnonzero([b.host_time_ns != 0 for b in blocks])
        if stamped.size < 2:
            return None
        ends = np.cumsum([len(b) for b in blocks]).astype(np.float64)[stamped]
        host = np.array([blocks[int(i)].host_time_ns for i in stamped], np.int64)
        # a piece starts at the first stamped block at or after each overflow
        over = [i for i, b in enumerate(blocks) if b.overflow and i > 0]
        brk = np.unique(np.searchsorted(stamped, over))
        return cls(ends, host, brk[(brk > 0) & (brk < stamped.size)])

    def pieces(self) -> list[slice]:
        bounds = [0, *(int(b) for b in self.breaks), len(self.counter)]
        return [slice(a, b) for a, b in pairwise(bounds) if b - a >= 2]


def _fit(
    counter: np.ndarray, host_ns: np.ndarray, t0_ns: int, like: LineFit | None = None
) -> LineFit:
    """Host time (s from ``t0_ns``) against the counter; with ``like``, only its offset."""
    # host time relative to t0 keeps float64 resolution at a few ns
    t = (host_ns - t0_ns).astype(np.float64) * _NS
    if like is not None:
        return huber_offset(counter, t, like, min_scale=1e-7)
    return huber_line(counter, t, min_scale=1e-7)


def dejitter_ns(stamps: HostStamps) -> np.ndarray:
    """Host times of each stamp as the piecewise robust line gives them, int64 ns.

    The counterpart of pyxdf's ``dejitter_timestamps``: reception jitter
    (scheduling, buffering) is replaced by the straight-line fit of each piece.
    """
    out = stamps.host_ns.copy()
    t0 = int(stamps.host_ns[0]) if len(stamps.host_ns) else 0
    for sl in stamps.pieces():
        f = _fit(stamps.counter[sl], stamps.host_ns[sl], t0)
        out[sl] = t0 + np.round(f(stamps.counter[sl]) / _NS).astype(np.int64)
    return out


@dataclass(frozen=True)
class HostTimeFit:
    """A clock segment from host time, with its error estimates.

    Attributes
    ----------
    segment : ClockSegment
        Method ``host-time``.
    frame_jitter_us, audio_jitter_us : float
        RMS scatter of each stream's host stamps about its line, µs.
    expected_rms_us, expected_max_us : float
        Statistical standard error of the map over the segment (RMS, maximum), µs.
    ratio_rel_se : float
        Relative standard error of the segment's ratio (its drift is known to
        ``± ratio_rel_se * 1e6`` ppm).
    n_frame_stamps, n_audio_stamps : int
        Stamps used by the two fits.
    audio_start : float or None
        Stored-sample position where this piece's audio starts, if an overflow
        began it (exact, unlike ``segment.seq_start``, which host time places).
    """

    segment: ClockSegment
    frame_jitter_us: float
    audio_jitter_us: float
    expected_rms_us: float
    expected_max_us: float
    ratio_rel_se: float
    n_frame_stamps: int
    n_audio_stamps: int
    audio_start: float | None = None


def fit_host_time(
    frames: HostStamps,
    audio: HostStamps,
    seq_range: tuple[int, int],
) -> list[HostTimeFit]:
    """Clock segments for ``seq_range`` by way of host time.

    Parameters
    ----------
    frames : HostStamps
        EMA seq against host time, for this segment's frames only.
    audio : HostStamps
        Audio samples received against host time, whole recording.
    seq_range : (int, int)
        ``[seq_start, seq_end)`` of the EMA segment.

    Returns
    -------
    list of HostTimeFit
        One per audio piece the segment overlaps in time (more than one only
        if the audio overflowed during it), tiling ``seq_range``.
    """
    lo, hi = seq_range
    if len(frames.counter) < 2:
        raise SyncError(f"host time: fewer than 2 stamped frames in seq {lo}..{hi}")
    t0 = int(frames.host_ns[0])
    ff = _fit(frames.counter, frames.host_ns, t0)
    if not (np.isfinite(ff.slope) and ff.slope > 0):
        # frames that came in one burst (a reconnect's backlog): their stamps say nothing
        # of when each was made, and the line's inverse would be infinite
        raise SyncError(
            f"host time: the host stamps of seq {lo}..{hi} do not advance with "
            "seq (the frames came in one burst)"
        )
    slices = audio.pieces()
    if not slices:
        raise SyncError("host time: fewer than 2 stamped audio blocks")
    # an overflow loses samples, not the sound card's rate: the longest piece gives the
    # rate of all, so a piece of a few blocks between two overflows gets a sane line
    longest = max(slices, key=lambda sl: sl.stop - sl.start)
    rate = _fit(audio.counter[longest], audio.host_ns[longest], t0)
    pieces = [
        (sl, rate if sl == longest else _fit(audio.counter[sl], audio.host_ns[sl], t0, rate))
        for sl in slices
    ]
    # a piece owns the stored samples after the previous piece's last stamp; the host
    # time of its first sample, by its own line, is where it takes over
    starts_t = [float(af(audio.counter[sl.start - 1])) if sl.start else 0.0 for sl, af in pieces]
    cut_seqs = [lo] + [int(np.ceil(ff.inverse(t))) for t in starts_t[1:]] + [hi]
    out: list[HostTimeFit] = []
    for k, (sl, af) in enumerate(pieces):
        a, b = max(cut_seqs[k], lo), min(cut_seqs[k + 1], hi)
        if b <= a:
            continue
        # seq → host t → audio counter; the composition of two lines is a line
        ratio = float(ff.slope / af.slope)
        offset = float(af.inverse(ff(a)))
        grid = np.linspace(a, b - 1, 65)
        t_grid = ff(grid)
        se_t = np.hypot(ff.se_at(grid), af.se_at(af.inverse(t_grid)))
        rel = float(np.hypot(ff.se_slope / ff.slope, af.se_slope / af.slope))
        out.append(
            HostTimeFit(
                ClockSegment(a, b, offset, ratio, "host-time"),
                frame_jitter_us=ff.sigma * 1e6,
                audio_jitter_us=af.sigma * 1e6,
                expected_rms_us=float(np.sqrt(np.mean(se_t**2))) * 1e6,
                expected_max_us=float(se_t.max()) * 1e6,
                ratio_rel_se=rel,
                n_frame_stamps=ff.n_used,
                n_audio_stamps=af.n_used,
                audio_start=float(audio.counter[sl.start - 1]) if sl.start else None,
            )
        )
    if not out:
        raise SyncError(f"host time: no audio overlaps the frames of seq {lo}..{hi}")
    return out
