"""The phases of :func:`~emacap.sync.synchronize`, as one :class:`Synchronizer`.

:meth:`Synchronizer.run` lists them. The phases share what they found as
attributes named for what they hold: candidate ranges of seq, host-time fits
per range, the pulse edges, the stored audio each range spans, and the fitted
segments. Positions are stored-audio samples; seq is the EMA frame counter.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from ..clock_model import ClockModel, ClockSegment
from ..errors import SyncError
from ..model import FrameBlock, FrameFlag
from .clock import device_time_jumps, segment_ranges, split_points
from .hosttime import HostStamps, HostTimeFit, fit_host_time
from .overflow import anchored, host_loss, merge_lossless_overflows, place_overflow_cuts
from .pulses import (
    EdgeSet,
    PulseMatch,
    SyncChannelError,
    detect_edges,
    match_edges,
    sync_channel_samples,
)
from .quality import SegmentQuality, SyncQuality, qa_flags
from .result import MatchedPulses, SyncResult
from .segments import (
    coarse_guess,
    host_segment,
    plausible,
    pooled_rms,
    pulse_segment,
    single_pulse_segment,
    untangle,
)
from .steps import Step, find_step, on_one_line

__all__ = ["Synchronizer"]


#: What a note asks for when which pulse is which rests on audio and EMA starting together.
_GIVE_COARSE = "coarse (an approximate ClockModel)"

#: seq range ``(lo, hi)``, half-open: the key of every per-range record.
_Range = tuple[int, int]
_ANYWHERE = (-np.inf, np.inf)


class Synchronizer:
    """One run of :func:`~emacap.sync.synchronize`, phase by phase (:meth:`run` lists them).

    The phases share what they found as attributes; each range of seq is a
    candidate clock segment until the last phase turns them into the model.
    """

    def __init__(
        self,
        frames: FrameBlock,
        samples: np.ndarray,
        *,
        frame_rate_hz: float,
        audio_rate_hz: float,
        sync_channel: int | None,
        period: int,
        pulse_width_s: float,
        audio_stamps: HostStamps | None,
        split_flags: int,
        coarse: ClockModel | None,
        latency_uncertainty_s: float | None,
    ) -> None:
        self.frames, self.seq, self.samples = frames, frames.seq, samples
        self.frame_rate_hz, self.audio_rate_hz = frame_rate_hz, audio_rate_hz
        self.nominal_ratio = audio_rate_hz / frame_rate_hz
        self.sync_channel, self.period, self.pulse_width_s = sync_channel, period, pulse_width_s
        self.audio_stamps, self.split_flags = audio_stamps, split_flags
        self.coarse, self.latency_uncertainty_s = coarse, latency_uncertainty_s
        self.notes: list[str] = []
        # the candidate segments, in seq order, and where the EMA stream itself splits
        self.ranges: list[_Range] = []
        self.ema_starts: set[int] = set()
        # host time: each range's own fit; of a range merged across overflows, the
        # fits of its first and last parts; the host-time error of losses taken as none (s)
        self.host_fits: dict[_Range, HostTimeFit] = {}
        self.first_part_fits: dict[_Range, HostTimeFit] = {}
        self.last_part_fits: dict[_Range, HostTimeFit] = {}
        self.loss_se_s: dict[_Range, float] = {}
        # pulses: the edges, the frames flagged SYNC, the stored audio each range spans
        self.edges: EdgeSet | None = None
        self.channel_problem: str | None = None
        self.flagged = np.zeros(0, np.int64)
        self.audio_windows: dict[_Range, tuple[float, float]] = {}
        # the fitted segments, with the host-time pieces they began and ended with
        self.segs: list[ClockSegment] = []
        self.quals: list[SegmentQuality] = []
        self.seg_hosts: list[tuple[HostTimeFit | None, HostTimeFit | None]] = []
        self.host_note_of: dict[int, int] = {}  # host-time segment index -> its note's
        self.steps: dict[int, Step] = {}  # seq where the model splits at a step in the pulses
        self.gap_steps: dict[int, Step] = {}  # ... at the one gap between the two pulses
        self.matched: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.n_edges_in_span = 0

    def run(self) -> SyncResult:
        self._split_at_flags()
        self._fit_host_time()
        self._detect_pulses()
        self._merge_lossless_overflows()
        self._bound_audio_windows()
        self._fit_ranges()
        self._anchor_leading_host_segments()
        place_overflow_cuts(
            self.segs, self.quals, self.seg_hosts,
            self.ema_starts | set(self.steps) | set(self.gap_steps),
        )  # fmt: skip
        self.notes += untangle(self.segs, self.quals, self.audio_rate_hz)
        return self._result()

    # --- phases ---------------------------------------------------------
    def _split_at_flags(self) -> None:
        """Ranges between the frames that start a clock segment (flags, device-time jumps)."""
        starts = split_points(self.seq, self.frames.flags, self.split_flags)
        if self.split_flags & FrameFlag.CLOCK_JUMP:
            # judged between received frames: a filled frame's device time is a guess
            host = self.frames.host_time_ns
            got = np.flatnonzero(host != 0) if np.any(host != 0) else np.arange(len(self.seq))
            jumps = device_time_jumps(
                self.seq[got], self.frames.device_time_ns[got], self.frame_rate_hz
            )
            starts = sorted({*starts, *(int(got[j]) for j in jumps)})
        self.ranges = segment_ranges(self.seq, starts)
        self.ema_starts = {lo for lo, _ in self.ranges}

    def _fit_host_time(self) -> None:
        """Host-time fits per range (the coarse alignment and fallback); they split
        ranges at audio overflows."""
        frame_stamps = HostStamps.from_frames(self.frames)
        if frame_stamps is None:
            self.notes.append("frames carry no host timestamps")
            return
        if self.audio_stamps is None:
            self.notes.append("audio carries no host timestamps")
            return
        planned: list[_Range] = []
        for lo, hi in self.ranges:
            # gap-filled frames carry host time 0 (unknown): only stamped frames count
            sel = (self.seq >= lo) & (self.seq < hi) & (frame_stamps.host_ns != 0)
            sub = HostStamps(
                frame_stamps.counter[sel], frame_stamps.host_ns[sel], np.zeros(0, np.int64)
            )
            try:
                fits = fit_host_time(sub, self.audio_stamps, (lo, hi))
            except SyncError as e:
                self.notes.append(f"host time unusable for seq {lo}..{hi}: {e}")
                planned.append((lo, hi))
                continue
            for h in fits:
                key = (h.segment.seq_start, h.segment.seq_end)
                self.host_fits[key] = h
                planned.append(key)
        self.ranges = planned

    def _detect_pulses(self) -> None:
        """Edges on the sync channel, and the frames flagged SYNC."""
        if self.sync_channel is not None:
            sig = sync_channel_samples(self.samples, self.sync_channel)
            try:
                self.edges = detect_edges(
                    sig,
                    self.audio_rate_hz,
                    pulse_width_s=self.pulse_width_s,
                    pulse_period_s=self.period / self.frame_rate_hz,
                )
            except SyncChannelError as e:
                self.channel_problem = f"sync-channel-{e.kind}"
                self.notes.append(f"sync_channel={self.sync_channel}: {e}")
            else:
                if not len(self.edges):
                    self.notes.append(
                        f"sync_channel={self.sync_channel}: no measurable pulse edge in "
                        f"{len(sig) / self.audio_rate_hz:.3g} s of audio"
                    )
        self.flagged = self.seq[(self.frames.flags & FrameFlag.SYNC) != 0]

    def _merge_lossless_overflows(self) -> None:
        """Undo the splits at overflows that lost nothing (:mod:`.overflow`)."""
        if self.edges is None or not len(self.edges) or len(self.ranges) <= len(self.ema_starts):
            return
        n_split = len(self.ranges)
        runs = merge_lossless_overflows(
            self.ranges,
            self.ema_starts,
            self.host_fits,
            lambda lo, hi, h: self._match(
                lo, hi, coarse_guess(lo, hi, self.coarse, h, None, self.nominal_ratio)
            ),
            lambda m: plausible(m, self.nominal_ratio, self.audio_rate_hz),
            self.audio_rate_hz,
            self.nominal_ratio,
        )
        self.ranges = [(r.lo, r.hi) for r in runs]
        self.first_part_fits = {(r.lo, r.hi): r.first for r in runs if r.first is not None}
        self.last_part_fits = {(r.lo, r.hi): r.last for r in runs if r.last is not None}
        by_host = sum(len(r.losses) for r in runs)
        if len(self.ranges) < n_split - by_host:
            self.notes.append(
                f"{n_split - by_host - len(self.ranges)} audio overflow(s) lost no samples by "
                "the pulses: not split there"
            )
        for r in runs:
            for cut, loss, se in r.losses:
                self.notes.append(
                    f"no pulse on one side of the audio overflow at seq {cut}: host time puts "
                    f"its loss at {loss:+.1f} ± {se * self.audio_rate_hz:.1f} samples, taken as "
                    "none"
                )
            if r.losses:
                self.loss_se_s[(r.lo, r.hi)] = float(np.sqrt(sum(se**2 for _c, _l, se in r.losses)))

    def _bound_audio_windows(self) -> None:
        """The stored audio each range spans, from the overflows that bound it (exact;
        host time places the matching seq only to within its jitter)."""
        starts_at = []
        for rg in self.ranges:
            h = self.host_fits.get(rg) or self.first_part_fits.get(rg)
            starts_at.append(None if h is None else h.audio_start)
        for i, rg in enumerate(self.ranges):
            follows = i + 1 < len(self.ranges) and self.ranges[i + 1][0] not in self.ema_starts
            w0, w1 = starts_at[i], starts_at[i + 1] if follows else None
            self.audio_windows[rg] = (-np.inf if w0 is None else w0, np.inf if w1 is None else w1)

    def _fit_ranges(self) -> None:
        """One segment per range, in seq order; a step in the pulses splits a range."""
        queue = deque(self.ranges)
        while queue:
            lo, hi = queue.popleft()
            host = self.host_fits.get((lo, hi))
            guess_host = host if host is not None else self.first_part_fits.get((lo, hi))
            prev = self.segs[-1] if self.segs else None
            guess = coarse_guess(lo, hi, self.coarse, guess_host, prev, self.nominal_ratio)
            m = self._match(lo, hi, guess)
            if m is not None and m.fit is not None and not on_one_line(m.fit):
                cut = self._split_at_step(lo, hi, m)
                if cut is not None:
                    queue.appendleft((cut, hi))
                    hi, host = cut, None
                    m = self._match(lo, hi, guess)
            m = self._believed(lo, hi, m, start_guess=prev is None and guess_host is None)
            seg, q = self._segment(lo, hi, m, host, guess_host)
            self._record(lo, hi, seg, q, m)
            last = host if host is not None else self.last_part_fits.get((lo, hi), guess_host)
            self.seg_hosts.append((guess_host, last))

    def _anchor_leading_host_segments(self) -> None:
        """A pulse-free first stretch: anchor it to the pulse line after it, as
        :meth:`_host_time` does to the line before (only to a fit of pulses: the
        shifts' errors would add up along a chain)."""
        segs, quals = self.segs, self.quals
        for k in sorted(self.host_note_of, reverse=True):
            nxt, last_k = k + 1, self.seg_hosts[k][1]
            after_fit = self.seg_hosts[nxt][0] if nxt < len(segs) else None
            if (
                after_fit is None
                or last_k is None
                or segs[nxt].method != "pulses"
                or segs[nxt].seq_start in self.ema_starts
            ):
                continue
            lo, hi = segs[k].seq_start, segs[k].seq_end
            shifted = anchored(
                segs[nxt], lo, hi, host_loss(last_k, after_fit), self.audio_rate_hz, after=False
            )
            if shifted is None:
                continue
            seg, q, note = shifted
            old_q = quals[k]
            for name in ("pulses_expected", "pulses_missing", "pulses_outside"):
                setattr(q, name, getattr(old_q, name))
            q.drift_ppm = (seg.ratio / self.nominal_ratio - 1.0) * 1e6
            segs[k], quals[k], self.notes[self.host_note_of[k]] = seg, q, note

    def _result(self) -> SyncResult:
        """The model, its quality and flags, and the matched edges."""
        quals, edges, seq = self.quals, self.edges, self.seq
        model = ClockModel(tuple(self.segs), self.frame_rate_hz, self.audio_rate_hz)
        expected = sum(q.pulses_expected for q in quals)
        mismatch = edges is not None and len(edges) > 0 and self.n_edges_in_span != expected
        if self.flagged.size:
            pulse_frames = np.concatenate([self._pulse_seqs(q.seq_start, q.seq_end) for q in quals])
            n_mult = pulse_frames.size
            seen = np.isin(pulse_frames, seq).sum()
            if self.flagged.size != seen or not np.isin(self.flagged, pulse_frames).all():
                mismatch = True
                self.notes.append(
                    f"{self.flagged.size} frames flagged SYNC; {seen} of {n_mult} pulse frames "
                    "received"
                )
        res = [q for q in quals if q.residual_rms_us is not None]
        longest = max(quals, key=lambda q: q.seq_end - q.seq_start)
        quality = SyncQuality(
            method=model.method,
            offset_s=model.offset_s,
            drift_ppm=longest.drift_ppm,
            residual_rms_us=pooled_rms(res),
            residual_max_us=max((q.residual_max_us or 0.0) for q in res) if res else None,
            expected_rms_us=max(q.expected_rms_us for q in quals),
            expected_max_us=max(q.expected_max_us for q in quals),
            pulses_found=len(edges) if edges is not None else 0,
            pulses_expected=expected,
            pulses_used=sum(q.pulses_used for q in quals),
            pulses_rejected=sum(q.pulses_rejected for q in quals),
            pulses_outside=len(edges) - self.n_edges_in_span if edges is not None else 0,
            notes=self.notes,
            segments=quals,
        )
        for cut, st in self.steps.items():
            self.notes.append(
                f"the pulses step by {st.size / self.audio_rate_hz * 1e3:+.3f} ms between seq "
                f"{st.before} and {st.after} (a clock jump, or audio lost there): split at seq "
                f"{cut}; the frames in between may be off by that much"
            )
        for cut, st in self.gap_steps.items():
            self.notes.append(
                f"the pulses step by {st.size / self.audio_rate_hz * 1e3:+.3f} ms between seq "
                f"{st.before} and {st.after}, where frames were lost before seq {cut}: "
                "the clock broke at that gap, split there"
            )
        quality.flags = qa_flags(
            quals,
            pulse_count_mismatch=mismatch,
            channel_problem=self.channel_problem,
            pulse_step=bool(self.steps),
        )
        pulses = (
            MatchedPulses(*(np.concatenate(parts) for parts in zip(*self.matched, strict=True)))
            if self.matched
            else None
        )
        return SyncResult(model, quality, edges, pulses)

    # --- one range --------------------------------------------------------
    def _match(self, lo: int, hi: int, guess: ClockSegment) -> PulseMatch | None:
        """The edges of seq ``lo..hi`` paired with its pulse frames by ``guess``."""
        if self.edges is None or not len(self.edges):
            return None
        return match_edges(
            self.edges,
            guess,
            self.period,
            (lo, hi),
            pulse_seqs=self.flagged if self.flagged.size else None,
            audio_len=len(self.samples),
            window=self.audio_windows.get((lo, hi), _ANYWHERE),
            phase=self._phase(lo, hi),
        )

    def _pulse_seqs(self, lo: int, hi: int) -> np.ndarray:
        """The seqs in ``lo..hi`` that carry a pulse by the convention (and the phase)."""
        phase = self._phase(lo, hi)
        first = -(-(lo - phase) // self.period) * self.period + phase
        return np.arange(first, hi, self.period, dtype=np.int64)

    def _phase(self, lo: int, hi: int) -> int:
        """``seq % period`` of the pulse frames in ``lo..hi``: that of most frames
        flagged SYNC there (a restarted device's counter, numbered on by the host,
        puts its pulses off the multiples of the period), else 0."""
        inside = self.flagged[(self.flagged >= lo) & (self.flagged < hi)]
        if not inside.size:
            return 0
        residues, counts = np.unique(inside % self.period, return_counts=True)
        return int(residues[np.argmax(counts)])

    def _gaps_between(self, before: int, after: int) -> list[int]:
        """Seqs in ``(before, after]`` of frames flagged ``GAP_BEFORE``."""
        flags = self.frames.flags
        if flags is None:
            return []
        at = (self.seq > before) & (self.seq <= after) & ((flags & FrameFlag.GAP_BEFORE) != 0)
        return [int(q) for q in self.seq[at]]

    def _split_at_step(self, lo: int, hi: int, m: PulseMatch) -> int | None:
        """Where the pulses of ``lo..hi`` step off their line, if they do: the seq
        that now starts a range of its own."""
        assert self.edges is not None
        step = find_step(m.seq, self.edges.positions[m.edge_index])
        if step is None:
            return None
        gaps = self._gaps_between(step.before, step.after)
        if len(gaps) == 1:
            # frames were lost between the two pulses, and only there: the clock broke
            # at that gap (a device restarted during an outage), so the cut is exact
            cut = gaps[0]
            self.gap_steps[cut] = step
        else:
            # no flag marked it (a .pos file has none): split where the pulses step;
            # the frames between the two pulses may be on either side
            cut = (step.before + step.after + 1) // 2
            self.steps[cut] = step
        window = self.audio_windows.get((lo, hi), _ANYWHERE)
        self.audio_windows[(lo, cut)] = self.audio_windows[(cut, hi)] = window
        return cut

    def _believed(
        self, lo: int, hi: int, m: PulseMatch | None, *, start_guess: bool
    ) -> PulseMatch | None:
        """``m`` if its edges look like sync pulses, else ``None``, with notes saying why.

        ``start_guess``: no host time and no earlier segment placed the range, so
        (unless ``coarse`` did) which pulse is which rests on audio and EMA
        starting together.
        """
        start_guess = start_guess and self.coarse is None
        if m is not None and len(m.seq) and start_guess:
            # pulses are one period apart: which is which rests on this assumption alone
            self.notes.append(
                f"which pulse is which assumes audio sample 0 is within "
                f"{self.period / self.frame_rate_hz / 2:g} s of frame {lo} (no host time); "
                f"if the audio started earlier or later, give {_GIVE_COARSE}"
            )
        # a range without any edge has nothing to judge (its missing pulses still count)
        edgeless = m is not None and not len(m.seq) + m.n_unmatched + m.n_duplicate
        if (
            m is not None
            and not edgeless
            and not plausible(m, self.nominal_ratio, self.audio_rate_hz)
        ):
            self.notes.append(
                f"seq {lo}..{hi}: the edges on sync_channel={self.sync_channel} do not line up "
                f"with the pulse frames (is sync_channel={self.sync_channel} the sync channel, "
                f"is pulse_period={self.period} right"
                + (f"? or give {_GIVE_COARSE})" if start_guess else "?)")
            )
            return None
        return m

    def _segment(
        self,
        lo: int,
        hi: int,
        m: PulseMatch | None,
        host: HostTimeFit | None,
        guess_host: HostTimeFit | None,
    ) -> tuple[ClockSegment, SegmentQuality]:
        """The segment of ``lo..hi``: by its pulses, one pulse, or host time."""
        if m is not None and m.fit is not None:
            return pulse_segment(m, lo, hi, self.audio_rate_hz)
        if m is not None and len(m.seq) == 1:
            # a merged range's host-time rate holds for all of it (one sound card rate)
            return self._single_pulse(lo, hi, m, host if host is not None else guess_host)
        if guess_host is not None:
            return self._host_time(lo, hi, guess_host)
        why = "; ".join(self.notes) if self.notes else "no sync pulse matched a pulse frame"
        raise SyncError(
            f"cannot align seq {lo}..{hi}: no usable sync pulses and no host time ({why})"
        )

    def _single_pulse(
        self, lo: int, hi: int, m: PulseMatch, rate_host: HostTimeFit | None
    ) -> tuple[ClockSegment, SegmentQuality]:
        assert self.edges is not None
        pos = float(self.edges.positions[m.edge_index[0]])
        beside = self.segs and lo not in self.ema_starts and self.segs[-1].method == "pulses"
        pulse_rate = self.segs[-1].ratio if beside else None
        seg, q = single_pulse_segment(
            pos,
            int(m.seq[0]),
            lo,
            hi,
            rate_host,
            self.nominal_ratio,
            self.audio_rate_hz,
            pulse_rate,
        )
        source = (
            "the pulse fit before it (across an overflow)"
            if pulse_rate is not None
            else "host time"
            if rate_host is not None
            else "the nominal rates (no host time)"
        )
        self.notes.append(f"seq {lo}..{hi}: one pulse; rate from {source}")
        return seg, q

    def _host_time(
        self, lo: int, hi: int, guess_host: HostTimeFit
    ) -> tuple[ClockSegment, SegmentQuality]:
        """No pulse: the pulse line before, shifted across the overflow between, else
        host time (a merged range has no host fit of its own: its first part's holds)."""
        segs = self.segs
        before = self.seg_hosts[-1][1] if segs else None
        shifted = (
            anchored(
                segs[-1], lo, hi, host_loss(before, guess_host), self.audio_rate_hz, after=True
            )
            if before is not None and lo not in self.ema_starts and segs[-1].method == "pulses"
            else None
        )
        if shifted is not None:
            seg, q, note = shifted
        else:
            seg, q, note = host_segment(guess_host, self.latency_uncertainty_s, (lo, hi))
            self.host_note_of[len(segs)] = len(self.notes)
        self.notes.append(note)
        if self.edges is not None and self.channel_problem is None:
            self.channel_problem = "no-pulses"
            self.notes.append(f"seq {lo}..{hi}: no sync pulse matched a pulse frame")
        return seg, q

    def _record(
        self, lo: int, hi: int, seg: ClockSegment, q: SegmentQuality, m: PulseMatch | None
    ) -> None:
        """Append the segment of ``lo..hi``, its drift, error bounds and pulse counts."""
        q.drift_ppm = (seg.ratio / self.nominal_ratio - 1.0) * 1e6
        if (lo, hi) in self.loss_se_s:
            # a loss within three standard errors of none was taken as none
            q.expected_max_us = max(q.expected_max_us, 3e6 * self.loss_se_s[(lo, hi)])
        for cut in (lo, hi):
            if cut in self.steps:
                q.expected_max_us = max(
                    q.expected_max_us, abs(self.steps[cut].size) / self.audio_rate_hz * 1e6
                )
        if m is not None:
            q.pulses_expected = m.n_expected
            q.pulses_used = m.n_used
            q.pulses_rejected = m.n_rejected
            q.pulses_missing = max(m.n_expected - len(m.seq), 0)
            q.pulses_outside = m.n_outside
            self.n_edges_in_span += len(m.seq) + m.n_unmatched + m.n_duplicate
            if self.edges is not None and len(m.seq):
                self.matched.append(
                    (
                        m.seq,
                        self.edges.positions[m.edge_index],
                        m.fit.inliers if m.fit is not None else np.ones(len(m.seq), bool),
                    )
                )
        self.segs.append(seg)
        self.quals.append(q)
