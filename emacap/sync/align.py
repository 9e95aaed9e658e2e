"""``synchronize``: fit a clock model from pulses, falling back on host time.

Per clock segment (split where frames are flagged ``CLOCK_JUMP`` or
``GAP_BEFORE``, and where the audio overflowed):

1. a coarse line from host time if both streams carry host stamps, otherwise
   the assumption that audio sample 0 and the first frame coincide (within
   half a pulse period), or the previous segment's line carried on;
2. pulse edges matched to pulse frames and fitted robustly (``pulses``);
3. one pulse only: offset from that pulse, rate from host time
   (``pulse+host-time``) or nominal (``nominal``), flagged ``single-pulse``;
4. no pulses: the host-time line itself (``host-time``), or a
   :class:`~emacap.errors.SyncError` when there are no host stamps either.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import FormatError, SyncError, UsageError
from ..model import AudioBlock, FrameBlock, FrameFlag, Recording
from .clock import (
    METHODS,
    ClockModel,
    ClockSegment,
    device_time_jumps,
    segment_ranges,
    split_points,
)
from .hosttime import HostStamps, HostTimeFit, fit_host_time
from .pulses import EdgeSet, PulseMatch, SyncChannelError, detect_edges, match_edges
from .quality import DRIFT_LIMIT_PPM, SegmentQuality, SyncQuality, qa_flags
from .steps import Step, find_step, on_one_line

__all__ = [
    "MatchedPulses",
    "SyncResult",
    "synchronize",
    "synchronize_recording",
    "sync_channel_samples",
]

#: Frame flags that start a new clock segment by default.
DEFAULT_SPLIT = FrameFlag.CLOCK_JUMP | FrameFlag.GAP_BEFORE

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


@dataclass(frozen=True)
class MatchedPulses:
    """The edges the fit paired with pulse frames, in seq order.

    Attributes
    ----------
    seq : (m,) int64
        Pulse frame of each edge.
    position : (m,) float64
        The edge's sub-sample audio position, samples.
    used : (m,) bool
        In the fit; ``False``: rejected as an outlier.
    """

    seq: np.ndarray
    position: np.ndarray
    used: np.ndarray

    def residual_us(self, model: ClockModel) -> np.ndarray:
        """Edge position minus the model's position of its frame, (m,) float64 µs."""
        return (self.position - model.position(self.seq)) / model.audio_rate_hz * 1e6


@dataclass(frozen=True)
class SyncResult:
    """The fitted model, its quality and the edges it came from.

    Attributes
    ----------
    model : ClockModel
    quality : SyncQuality
    edges : EdgeSet or None
        ``None`` when the sync channel was missing or unusable.
    pulses : MatchedPulses or None
        The edges the pulse segments were fitted to (``None`` when read back
        from metadata, which does not store them).
    """

    model: ClockModel
    quality: SyncQuality
    edges: EdgeSet | None
    pulses: MatchedPulses | None = None

    def to_dict(self) -> dict:
        """``{"model": ..., "quality": ...}``, for ``Recording.metadata["sync"]``."""
        return {"model": self.model.to_dict(), "quality": self.quality.to_dict()}

    @classmethod
    def from_dict(cls, d: dict, source: str = "<sync metadata>") -> SyncResult:
        """Inverse of :meth:`to_dict` (without the edges, which are not stored).

        Raises
        ------
        FormatError
            ``d`` is not a stored sync result; the message names ``source``.
        """
        if not isinstance(d, dict) or "model" not in d or "quality" not in d:
            raise FormatError("sync metadata needs 'model' and 'quality'", source)
        if not isinstance(d["quality"], dict):
            raise FormatError("sync metadata: 'quality' is not a record", source)
        return cls(
            ClockModel.from_dict(d["model"], source),
            SyncQuality.from_dict(d["quality"], source),
            None,
        )


def sync_channel_samples(audio: np.ndarray, sync_channel: int) -> np.ndarray:
    """Column ``sync_channel`` (0-based) of ``(n, channels)`` audio, checked.

    Raises
    ------
    UsageError
        The index does not name a channel; the message names ``--sync-channel``.
    """
    a = np.asarray(audio)
    if a.ndim == 1:
        a = a[:, None]
    n_ch = a.shape[1]
    if not 0 <= sync_channel < n_ch:
        raise UsageError(
            f"--sync-channel {sync_channel}: the audio has {n_ch} channel(s), "
            f"so the 0-based index must be 0..{n_ch - 1}"
        )
    return a[:, sync_channel]


def _concat_blocks(blocks: Sequence[AudioBlock]) -> np.ndarray:
    if not blocks:
        raise UsageError("synchronize: no audio blocks")
    return np.concatenate([b.samples for b in blocks], axis=0)


def _pulse_segment(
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


def _single_pulse_segment(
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


def _host_segment(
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


def synchronize(
    frames: FrameBlock,
    audio: np.ndarray | Sequence[AudioBlock],
    *,
    frame_rate_hz: float,
    audio_rate_hz: float = 48000.0,
    sync_channel: int | None = 1,
    pulse_period: int | None = None,
    pulse_width_s: float = 0.001,
    audio_stamps: HostStamps | None = None,
    split_flags: int = DEFAULT_SPLIT,
    coarse: ClockModel | None = None,
    latency_uncertainty_s: float | None = None,
) -> SyncResult:
    """Fit the map from EMA ``seq`` to audio sample position.

    Parameters
    ----------
    frames : FrameBlock
        The trial's frames; ``seq`` strictly increasing. ``host_time_ns`` (all
        zero for files) enables the host-time coarse alignment and fallback;
        ``flags`` mark pulse frames (SYNC) and segment splits.
    audio : (n, channels) float array, or sequence of AudioBlock
        The trial's audio, full scale ±1. Blocks also provide host stamps
        (unless ``audio_stamps`` is given). Position 0 is the first sample.
    frame_rate_hz, audio_rate_hz : float
        Nominal rates, Hz.
    sync_channel : int or None
        0-based audio channel carrying the pulses (default 1, the second);
        ``None``: no sync channel, host time only.
    pulse_period : int, optional
        Frames per pulse ``P``; default ``round(frame_rate_hz)`` (one per second).
    pulse_width_s : float
        Nominal pulse width, s.
    audio_stamps : HostStamps, optional
        Host reception times of the audio (samples received vs ``monotonic_ns``).
    split_flags : int
        Frame flags that start a new clock segment. With ``CLOCK_JUMP`` in it,
        frames whose ``device_time_ns`` jumps against their seq also do.
    coarse : ClockModel, optional
        A known approximate alignment, used instead of host time / start-together
        to decide which edge belongs to which pulse.
    latency_uncertainty_s : float, optional
        Bound on the constant difference of the two streams' transport
        latencies, s, if measured (e.g. by a loopback); it enters the expected
        error of host-time segments. Default: the larger stream's jitter.

    Returns
    -------
    SyncResult

    Raises
    ------
    UsageError
        Bad ``sync_channel`` or ``pulse_period``.
    SyncError
        Neither pulses nor host time give a map.
    """
    if len(frames) < 2:
        raise SyncError(f"synchronize: need at least 2 frames, have {len(frames)}")
    if isinstance(audio, np.ndarray):
        samples = audio if audio.ndim == 2 else audio[:, None]
    else:
        blocks = list(audio)
        samples = _concat_blocks(blocks)
        if audio_stamps is None:
            audio_stamps = HostStamps.from_audio_blocks(blocks)
    period = int(pulse_period) if pulse_period is not None else int(round(frame_rate_hz))
    if period < 1:
        raise UsageError(f"--pulse-period {pulse_period}: must be a positive number of frames")
    nominal_ratio = audio_rate_hz / frame_rate_hz
    seq = frames.seq
    starts = split_points(seq, frames.flags, int(split_flags))
    if split_flags & FrameFlag.CLOCK_JUMP:
        jumps = device_time_jumps(seq, frames.device_time_ns, frame_rate_hz)
        starts = sorted({*starts, *jumps})
    ranges = segment_ranges(seq, starts)
    ema_starts = {lo for lo, _ in ranges}
    notes: list[str] = []

    # host time: coarse alignment and fallback, per segment (may split at overflows)
    frame_stamps = HostStamps.from_frames(frames)
    host_fits: dict[tuple[int, int], HostTimeFit] = {}
    if frame_stamps is not None and audio_stamps is not None:
        planned: list[tuple[int, int]] = []
        for lo, hi in ranges:
            sel = (seq >= lo) & (seq < hi)
            sub = HostStamps(
                frame_stamps.counter[sel], frame_stamps.host_ns[sel], np.zeros(0, np.int64)
            )
            try:
                fits = fit_host_time(sub, audio_stamps, (lo, hi))
            except SyncError as e:
                notes.append(f"host time unusable for seq {lo}..{hi}: {e}")
                planned.append((lo, hi))
                continue
            for h in fits:
                key = (h.segment.seq_start, h.segment.seq_end)
                host_fits[key] = h
                planned.append(key)
        ranges = planned
    elif frame_stamps is None:
        notes.append("frames carry no host timestamps")
    else:
        notes.append("audio carries no host timestamps")

    # pulses
    edges: EdgeSet | None = None
    channel_problem: str | None = None
    if sync_channel is not None:
        sig = sync_channel_samples(samples, sync_channel)
        try:
            edges = detect_edges(
                sig,
                audio_rate_hz,
                pulse_width_s=pulse_width_s,
                pulse_period_s=period / frame_rate_hz,
            )
        except SyncChannelError as e:
            channel_problem = f"sync-channel-{e.kind}"
            notes.append(f"channel {sync_channel}: {e}")
        else:
            if not len(edges):
                notes.append(
                    f"channel {sync_channel}: no measurable pulse edge in "
                    f"{len(sig) / audio_rate_hz:.3g} s of audio"
                )
    flagged = seq[(frames.flags & FrameFlag.SYNC) != 0]
    pulse_seqs = flagged if flagged.size else None

    windows: dict[tuple[int, int], tuple[float, float]] = {}

    def match(lo: int, hi: int, guess: ClockSegment) -> PulseMatch | None:
        if edges is None or not len(edges):
            return None
        return match_edges(
            edges,
            guess,
            period,
            (lo, hi),
            pulse_seqs=pulse_seqs,
            audio_len=len(samples),
            window=windows.get((lo, hi), (-np.inf, np.inf)),
        )

    # host-time lines for the coarse guess only, of ranges merged across an overflow,
    # and the host-time error of the losses taken as none there (s)
    guess_fits: dict[tuple[int, int], HostTimeFit] = {}
    last_fits: dict[tuple[int, int], HostTimeFit] = {}  # of a merged range's last part
    loss_se: dict[tuple[int, int], float] = {}
    if edges is not None and len(edges) and len(ranges) > len(ema_starts):
        n_split = len(ranges)
        runs = _merge_lossless_overflows(
            ranges,
            ema_starts,
            host_fits,
            lambda lo, hi, h: match(lo, hi, _coarse_guess(lo, hi, coarse, h, None, nominal_ratio)),
            lambda m: _plausible(m, nominal_ratio, audio_rate_hz),
            audio_rate_hz,
            nominal_ratio,
        )
        ranges = [(r.lo, r.hi) for r in runs]
        guess_fits = {(r.lo, r.hi): r.first for r in runs if r.first is not None}
        last_fits = {(r.lo, r.hi): r.last for r in runs if r.last is not None}
        by_host = sum(len(r.losses) for r in runs)
        if len(ranges) < n_split - by_host:
            notes.append(
                f"{n_split - by_host - len(ranges)} audio overflow(s) lost no samples by the "
                "pulses: not split there"
            )
        for r in runs:
            for cut, loss, se in r.losses:
                notes.append(
                    f"no pulse on one side of the audio overflow at seq {cut}: host time puts "
                    f"its loss at {loss:+.1f} ± {se * audio_rate_hz:.1f} samples, taken as none"
                )
            if r.losses:
                loss_se[(r.lo, r.hi)] = float(np.sqrt(sum(se**2 for _c, _l, se in r.losses)))

    # the stored audio each range spans, from the overflows that bound it (exact; host
    # time places the matching seq only to within its jitter)
    starts_at = [_audio_start(host_fits.get(rg) or guess_fits.get(rg)) for rg in ranges]
    for i, rg in enumerate(ranges):
        follows = i + 1 < len(ranges) and ranges[i + 1][0] not in ema_starts
        w0, w1 = starts_at[i], starts_at[i + 1] if follows else None
        windows[rg] = (-np.inf if w0 is None else w0, np.inf if w1 is None else w1)

    segs: list[ClockSegment] = []
    quals: list[SegmentQuality] = []
    n_in_span = 0
    matched: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    prev: ClockSegment | None = None
    steps: dict[int, Step] = {}  # seq where the model splits at a step in the pulses
    host_note: dict[int, int] = {}  # segment index -> index of its host-time note
    seg_hosts: list[tuple[HostTimeFit | None, HostTimeFit | None]] = []  # first, last piece
    queue = deque(ranges)
    while queue:
        lo, hi = queue.popleft()
        host = host_fits.get((lo, hi))
        guess_host = host if host is not None else guess_fits.get((lo, hi))
        guess = _coarse_guess(lo, hi, coarse, guess_host, prev, nominal_ratio)
        m = match(lo, hi, guess)
        if m is not None and m.fit is not None and not on_one_line(m.fit):
            assert edges is not None
            step = find_step(m.seq, edges.positions[m.edge_index])
            if step is not None:
                # no flag marked it (a .pos file has none): split where the pulses step;
                # the frames between the two pulses may be on either side
                cut = (step.before + step.after + 1) // 2
                steps[cut] = step
                queue.appendleft((cut, hi))
                windows[(lo, cut)] = windows[(cut, hi)] = windows.get((lo, hi), (-np.inf, np.inf))
                hi, host = cut, None
                m = match(lo, hi, guess)
        start_guess = coarse is None and guess_host is None and prev is None
        if m is not None and len(m.seq) and start_guess:
            # pulses are one period apart: which is which rests on this assumption alone
            notes.append(
                f"which pulse is which assumes audio sample 0 is within "
                f"{period / frame_rate_hz / 2:g} s of frame {lo} (no host time); "
                "if the audio started earlier or later, give --start-offset"
            )
        # a range without any edge has nothing to judge (its missing pulses still count)
        edgeless = m is not None and not len(m.seq) + m.n_unmatched + m.n_duplicate
        if m is not None and not edgeless and not _plausible(m, nominal_ratio, audio_rate_hz):
            notes.append(
                f"seq {lo}..{hi}: the edges on channel {sync_channel} do not line up with the "
                "pulse frames (is --sync-channel the sync channel, is --pulse-period right"
                + ("? or give --start-offset)" if start_guess else "?)")
            )
            m = None
        if m is not None and m.fit is not None:
            seg, q = _pulse_segment(m, lo, hi, audio_rate_hz)
        elif m is not None and len(m.seq) == 1:
            assert edges is not None
            pos = float(edges.positions[m.edge_index[0]])
            # a merged range's host-time rate holds for all of it (one sound card rate)
            rate_host = host if host is not None else guess_host
            beside = segs and lo not in ema_starts and segs[-1].method == "pulses"
            pulse_rate = segs[-1].ratio if beside else None
            seg, q = _single_pulse_segment(
                pos, int(m.seq[0]), lo, hi, rate_host, nominal_ratio, audio_rate_hz, pulse_rate
            )
            source = (
                "the pulse fit before it (across an overflow)"
                if pulse_rate is not None
                else "host time"
                if rate_host is not None
                else "the nominal rates (no host time)"
            )
            notes.append(f"seq {lo}..{hi}: one pulse; rate from {source}")
        elif guess_host is not None:
            # a merged range has no host fit of its own: its first part's line holds
            before = seg_hosts[-1][1] if segs else None
            anchored = (
                _anchored(
                    segs[-1], lo, hi, _host_loss(before, guess_host), audio_rate_hz, after=True
                )
                if before is not None and lo not in ema_starts and segs[-1].method == "pulses"
                else None
            )
            if anchored is not None:
                seg, q, note = anchored
            else:
                seg, q, note = _host_segment(guess_host, latency_uncertainty_s, (lo, hi))
                host_note[len(segs)] = len(notes)
            notes.append(note)
            if edges is not None and channel_problem is None:
                channel_problem = "no-pulses"
                notes.append(f"seq {lo}..{hi}: no sync pulse matched a pulse frame")
        else:
            why = "; ".join(notes) if notes else "no sync pulse matched a pulse frame"
            raise SyncError(
                f"cannot align seq {lo}..{hi}: no usable sync pulses and no host time ({why})"
            )
        q.drift_ppm = (seg.ratio / nominal_ratio - 1.0) * 1e6
        if (lo, hi) in loss_se:
            # a loss within three standard errors of none was taken as none
            q.expected_max_us = max(q.expected_max_us, 3e6 * loss_se[(lo, hi)])
        for cut in (lo, hi):
            if cut in steps:
                q.expected_max_us = max(
                    q.expected_max_us, abs(steps[cut].size) / audio_rate_hz * 1e6
                )
        if m is not None:
            q.pulses_expected = m.n_expected
            q.pulses_used = m.n_used
            q.pulses_rejected = m.n_rejected
            q.pulses_missing = max(m.n_expected - len(m.seq), 0)
            q.pulses_outside = m.n_outside
            n_in_span += len(m.seq) + m.n_unmatched + m.n_duplicate
            if edges is not None and len(m.seq):
                matched.append(
                    (
                        m.seq,
                        edges.positions[m.edge_index],
                        m.fit.inliers if m.fit is not None else np.ones(len(m.seq), bool),
                    )
                )
        segs.append(seg)
        quals.append(q)
        seg_hosts.append(
            (guess_host, host if host is not None else last_fits.get((lo, hi), guess_host))
        )
        prev = seg

    # a pulse-free first stretch: anchor it to the pulse line after it, as above (only to
    # a fit of pulses: the shifts' errors would add up along a chain)
    for k in sorted(host_note, reverse=True):
        nxt, last_k = k + 1, seg_hosts[k][1]
        after_fit = seg_hosts[nxt][0] if nxt < len(segs) else None
        if (
            after_fit is None
            or last_k is None
            or segs[nxt].method != "pulses"
            or segs[nxt].seq_start in ema_starts
        ):
            continue
        lo, hi = segs[k].seq_start, segs[k].seq_end
        anchored = _anchored(
            segs[nxt], lo, hi, _host_loss(last_k, after_fit), audio_rate_hz, after=False
        )
        if anchored is None:
            continue
        seg, q, note = anchored
        old_q = quals[k]
        for name in ("pulses_expected", "pulses_missing", "pulses_outside"):
            setattr(q, name, getattr(old_q, name))
        q.drift_ppm = (seg.ratio / nominal_ratio - 1.0) * 1e6
        segs[k], quals[k], notes[host_note[k]] = seg, q, note

    _place_overflow_cuts(segs, quals, seg_hosts, ema_starts | set(steps))
    notes += _untangle(segs, quals, audio_rate_hz)
    model = ClockModel(tuple(segs), frame_rate_hz, audio_rate_hz)
    expected = sum(q.pulses_expected for q in quals)
    mismatch = edges is not None and len(edges) > 0 and n_in_span != expected
    if pulse_seqs is not None:
        lo_all, hi_all = int(seq[0]), int(seq[-1]) + 1
        n_mult = len(range(-(-lo_all // period) * period, hi_all, period))
        seen = np.isin(np.arange(-(-lo_all // period) * period, hi_all, period), seq).sum()
        if flagged.size != seen or np.any(flagged % period):
            mismatch = True
            notes.append(
                f"{flagged.size} frames flagged SYNC; {seen} of {n_mult} pulse frames received"
            )
    res = [q for q in quals if q.residual_rms_us is not None]
    longest = max(quals, key=lambda q: q.seq_end - q.seq_start)
    quality = SyncQuality(
        method=model.method,
        offset_s=model.offset_s,
        drift_ppm=longest.drift_ppm,
        residual_rms_us=_pooled_rms(res),
        residual_max_us=max((q.residual_max_us or 0.0) for q in res) if res else None,
        expected_rms_us=max(q.expected_rms_us for q in quals),
        expected_max_us=max(q.expected_max_us for q in quals),
        pulses_found=len(edges) if edges is not None else 0,
        pulses_expected=expected,
        pulses_used=sum(q.pulses_used for q in quals),
        pulses_rejected=sum(q.pulses_rejected for q in quals),
        pulses_outside=len(edges) - n_in_span if edges is not None else 0,
        notes=notes,
        segments=quals,
    )
    for cut, st in steps.items():
        notes.append(
            f"the pulses step by {st.size / audio_rate_hz * 1e3:+.3f} ms between seq "
            f"{st.before} and {st.after} (a clock jump, or audio lost there): split at seq "
            f"{cut}; the frames in between may be off by that much"
        )
    quality.flags = qa_flags(
        quals,
        pulse_count_mismatch=mismatch,
        channel_problem=channel_problem,
        pulse_step=bool(steps),
    )
    pulses = (
        MatchedPulses(*(np.concatenate(parts) for parts in zip(*matched, strict=True)))
        if matched
        else None
    )
    return SyncResult(model, quality, edges, pulses)


def _coarse_guess(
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


@dataclass
class _Run:
    """Neighbouring ranges merged across overflows, while deciding which to merge."""

    lo: int
    hi: int
    first: HostTimeFit | None  # host-time fit of the first range (coarse guess)
    last: HostTimeFit | None  # ... and of the last (loss at the next overflow)
    pulses: bool
    losses: list[tuple[int, float, float]] = field(default_factory=list)  # by host time

    def take(self, other: _Run, loss: tuple[int, float, float] | None = None) -> None:
        """Absorb the run just after this one."""
        self.hi, self.last = other.hi, other.last
        self.pulses |= other.pulses
        self.losses += other.losses + ([loss] if loss else [])


#: A line through pulses across overflows keeps the rate of the pulses on one side to
#: this, beyond their statistical error ...
_RATE_TOL = 50e-6


def _same_rate(merged: PulseMatch, sides: Sequence[PulseMatch], nominal_ratio: float) -> bool:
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


def _host_loss(before: HostTimeFit, after: HostTimeFit) -> tuple[int, float, float]:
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


def _untangle(
    segs: list[ClockSegment], quals: list[SegmentQuality], audio_rate_hz: float
) -> list[str]:
    """Make segment starts advance in audio, in place, and say where that took a guess.

    Host-time lines can start before the segment they follow (a stall's backlog,
    many overflows close together). The weaker of the two segments (by method)
    then carries the other's line over its range instead, and its expected
    maximum error becomes the jump it would have made.
    """
    notes = []
    for k in range(1, len(segs)):
        a, b = segs[k - 1], segs[k]
        if b.offset > a.offset:
            continue
        if METHODS.index(a.method) > METHODS.index(b.method):
            # a is weaker: b's line, carried back over a's range
            fixed = replace(a, offset=float(b.position(a.seq_start)), ratio=b.ratio)
            jump, i = abs(fixed.offset - a.offset), k - 1
            segs[i] = fixed
        else:
            fixed = replace(b, offset=float(a.position(b.seq_start)), ratio=a.ratio)
            jump, i = abs(fixed.offset - b.offset), k
            segs[i] = fixed
        err_us = jump / audio_rate_hz * 1e6
        quals[i].expected_max_us = max(quals[i].expected_max_us, err_us)
        notes.append(
            f"seq {segs[i].seq_start}..{segs[i].seq_end}: its {segs[i].method} line would "
            f"not advance past its neighbour's; the neighbour's line is carried over it "
            f"(it may be {err_us / 1e3:.1f} ms off)"
        )
    return notes


def _audio_start(h: HostTimeFit | None) -> float | None:
    """Stored-audio position where a host-time piece begins at an overflow, if it does."""
    return None if h is None else h.audio_start


def _place_overflow_cuts(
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


def _anchored(
    line: ClockSegment,
    lo: int,
    hi: int,
    loss: tuple[int, float, float],
    audio_rate_hz: float,
    *,
    after: bool,
) -> tuple[ClockSegment, SegmentQuality, str] | None:
    """A pulse-free range beside a pulse line, across an overflow: that line, shifted.

    The shift is the loss host time puts at the overflow (``_host_loss``):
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


def _merge_lossless_overflows(
    ranges: list[tuple[int, int]],
    ema_starts: set[int],
    host_fits: dict[tuple[int, int], HostTimeFit],
    match: Callable[[int, int, HostTimeFit | None], PulseMatch | None],
    plausible: Callable[[PulseMatch], bool],
    audio_rate_hz: float,
    nominal_ratio: float,
) -> list[_Run]:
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
       none. That error is kept (``_Run.losses``) for the expected error.
    """
    runs: list[_Run] = []
    pending: list[_Run] = []  # pulse-free ranges after the last run

    def pulses_in(lo: int, hi: int, h: HostTimeFit | None) -> PulseMatch | None:
        m = match(lo, hi, h)
        return m if m is not None and len(m.seq) and plausible(m) else None

    for lo, hi in ranges:
        h = host_fits.get((lo, hi))
        own = pulses_in(lo, hi, h)
        cur = _Run(lo, hi, h, h, own is not None)
        if runs and lo not in ema_starts and runs[-1].pulses and own is not None:
            m = pulses_in(runs[-1].lo, hi, runs[-1].first)
            left = pulses_in(runs[-1].lo, runs[-1].hi, runs[-1].first)
            sides = [x for x in (left, own) if x is not None]
            if (
                m is not None
                and m.fit is not None
                and on_one_line(m.fit)
                and _same_rate(m, sides, nominal_ratio)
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
            loss = _host_loss(a.last, b.first)
            if abs(loss[1]) <= max(3.0 * loss[2] * audio_rate_hz, 0.5):
                a.take(b, loss)
                del runs[k + 1]
                changed = True
                break
    return runs


def _plausible(m: PulseMatch, nominal_ratio: float, audio_rate_hz: float) -> bool:
    """Whether matched edges look like sync pulses rather than speech or hum."""
    in_span = len(m.seq) + m.n_unmatched + m.n_duplicate
    if m.fit is None:
        return len(m.seq) == 1 and in_span == 1
    return (
        abs(m.fit.slope / nominal_ratio - 1.0) * 1e6 <= _MAX_DRIFT_PPM
        and m.fit.sigma <= _MAX_SIGMA_S * audio_rate_hz
        and m.n_used >= _MIN_ON_LINE * in_span
    )


def _pooled_rms(quals: list[SegmentQuality]) -> float | None:
    """RMS residual over all pulses of the pulse segments (``None`` if there are none)."""
    n = sum(q.pulses_used for q in quals)
    if not quals or n == 0:
        return None
    return float(np.sqrt(sum((q.residual_rms_us or 0.0) ** 2 * q.pulses_used for q in quals) / n))


def synchronize_recording(
    rec: Recording, *, sync_channel: int | None = 1, pulse_period: int | None = None
) -> SyncResult:
    """:func:`synchronize` a :class:`~emacap.model.Recording` with attached audio."""
    if rec.audio is None or rec.audio_rate_hz is None:
        raise SyncError(f"{rec.source or 'recording'}: no audio attached")
    return synchronize(
        rec.frames,
        rec.audio,
        frame_rate_hz=rec.rate_hz,
        audio_rate_hz=rec.audio_rate_hz,
        sync_channel=sync_channel,
        pulse_period=pulse_period,
    )
