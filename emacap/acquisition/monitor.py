"""The live QA monitor: a tap that watches frames and audio while they are recorded.

It raises small typed records (:class:`QaWarning`) the moment something goes
wrong, so that the operator can fix it before the next prompt, and clears them
when it is over:

* **sensor lost** — a sensor not tracked (NaN x, y, z) for longer than
  ``lost_ms``;
* **rms too high** — a tracked sensor whose fit residual stays above
  ``rms_threshold`` for longer than ``rms_high_ms``;
* **reference loose** — the distances between the reference sensors moved
  away from what they were at the start. The judgment is the offline one of
  :func:`emacap.calibration.qa.reference_rigidity`, run on the first
  ``baseline_s`` of frames followed by the latest ``window_s``: equal halves,
  so a distance that changed by ``d`` mm has a standard deviation of ``d / 2``
  over them, and the loose sensor is the one in every flagged pair;
* **audio clipping** — speech samples at or above ``clip_level`` of full scale
  (the sync channel, whose pulses may be at full scale, is not judged).

Times in the records are seconds from the first frame (EMA: ``seq`` since the
first frame over the frame rate) or from audio sample 0 (audio): the frame or
sample where it happened, however the blocks came. The monitor judges what
has come every ``batch_s`` (0.1 s) of wall time, each stream as one block
(:class:`~emacap.acquisition.taps.Tap`'s batching), so a record is made at
most ``batch_s`` after the recorder hands over the frame or sample that
causes it (plus the recorder's own ``batch_s``, 20 ms). Besides the
records, :meth:`QaMonitor.snapshot` gives the current state of every sensor
(rms, dropout %, over the last ``stats_window_s``), the reference distances and
the audio peak, for a status line or a GUI; it is safe to call from any thread.
"""

from __future__ import annotations

import enum
import threading
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..calibration.qa import PairRigidity, QaSettings, reference_rigidity
from ..errors import UsageError
from ..model import AudioBlock, ChannelRole, FrameBlock, SensorLayout
from ..sensors import carries_signal
from .ring import RowRing
from .taps import Tap

__all__ = [
    "MonitorSettings",
    "MonitorSnapshot",
    "QaMonitor",
    "QaWarning",
    "SensorState",
    "WarningKind",
]


@dataclass(frozen=True)
class MonitorSettings:
    """Thresholds of the live monitor.

    Attributes
    ----------
    lost_ms : float
        A sensor untracked for longer than this (ms) is lost.
    rms_threshold : float
        Fit residual (AG501 rms units) above which a sample is badly tracked;
        the offline report's default (:class:`~emacap.calibration.qa.QaSettings`).
    rms_high_ms : float
        Residual above the threshold for longer than this (ms) raises "rms too high".
    reference_tolerance_mm : float
        A reference distance that changed by more than this (mm) is not rigid.
    baseline_s, window_s : float
        Length of the baseline (the first frames with every reference
        tracked) and of the latest stretch compared with it, s.
    check_every_s : float
        How often the reference distances are judged, s of frames.
    clip_level : float
        Speech samples with ``|x| >=`` this (full scale 1.0) are clipped.
    clip_hold_s : float
        Clipping ends after this long (s of audio) without a clipped sample.
    stats_window_s : float
        The span of the snapshot's rms and dropout figures, s.
    """

    lost_ms: float = 200.0
    rms_threshold: float = QaSettings.rms_threshold
    rms_high_ms: float = 200.0
    reference_tolerance_mm: float = 1.0
    baseline_s: float = 1.0
    window_s: float = 1.0
    check_every_s: float = 0.25
    clip_level: float = 0.99
    clip_hold_s: float = 1.0
    stats_window_s: float = 2.0

    def __post_init__(self) -> None:
        for name in ("lost_ms", "rms_high_ms", "reference_tolerance_mm", "baseline_s",
                     "window_s", "check_every_s", "clip_hold_s", "stats_window_s"):
            if not getattr(self, name) > 0:
                raise UsageError(f"{name}={getattr(self, name)!r}: must be > 0")
        if not 0 < self.clip_level <= 1:
            raise UsageError(f"clip_level={self.clip_level!r}: must be in (0, 1]")


class WarningKind(str, enum.Enum):
    SENSOR_LOST = "sensor_lost"
    RMS_HIGH = "rms_high"
    REFERENCE_LOOSE = "reference_loose"
    AUDIO_CLIPPING = "audio_clipping"


@dataclass(frozen=True)
class QaWarning:
    """One thing the monitor saw start (``cleared=False``) or end (``cleared=True``).

    ``sensor``/``channel`` name the EMA sensor (0-based channel) or, for
    clipping, ``channel`` is the audio channel; ``time_s`` is when it happened
    (see the module docstring), ``seq`` the frame, if any.
    """

    kind: WarningKind
    message: str
    time_s: float
    sensor: str | None = None
    channel: int | None = None
    seq: int | None = None
    cleared: bool = False

    def to_dict(self) -> dict[str, object]:
        return {"kind": self.kind.value, "message": self.message, "time_s": self.time_s,
                "sensor": self.sensor, "channel": self.channel, "seq": self.seq,
                "cleared": self.cleared}


@dataclass(frozen=True)
class SensorState:
    """One sensor over the last ``stats_window_s``: rms median, % of frames untracked."""

    name: str
    channel: int  #: 0-based
    role: str
    rms_median: float
    dropout_pct: float
    lost: bool
    rms_high: bool


@dataclass(frozen=True)
class MonitorSnapshot:
    """The monitor's view now. ``audio_peak``: largest speech |sample| in the last
    ``stats_window_s`` of audio (full scale 1.0; NaN before any audio)."""

    frames: int
    time_s: float
    sensors: tuple[SensorState, ...]
    rigidity: tuple[PairRigidity, ...]
    loose_sensor: str | None
    audio_samples: int
    audio_peak: float
    clipping: bool
    active: tuple[QaWarning, ...] = field(default_factory=tuple)


class QaMonitor(Tap):
    """A live QA tap (see the module docstring).

    Parameters
    ----------
    layout:
        The recording's sensors; ``UNUSED`` channels are not judged.
    rate_hz:
        Frame rate, Hz.
    ref_channels:
        0-based reference channels; default: the layout's references. Fewer
        than 3: no reference check.
    sync_channel:
        0-based audio channel of the sync pulse (not judged for clipping), or None.
    settings:
        Thresholds, :class:`MonitorSettings`.
    on_warning:
        Called in the monitor's thread with every new record (keep it short).
    batch_s:
        The monitor wakes at most this often (s) and judges what came meanwhile
        as one block per stream; 0: every block as it comes (costs a wakeup and
        a judgment per block, several times the CPU).
    """

    def __init__(self, layout: SensorLayout, rate_hz: float, *,
                 ref_channels: Sequence[int] | None = None, sync_channel: int | None = 1,
                 settings: MonitorSettings | None = None,
                 on_warning: Callable[[QaWarning], None] | None = None,
                 max_blocks: int = 512, max_records: int = 1000, batch_s: float = 0.1) -> None:
        if not rate_hz > 0:
            raise UsageError(f"rate_hz={rate_hz!r}: must be > 0")
        st = settings or MonitorSettings()
        self.settings, self.layout, self.rate_hz = st, layout, float(rate_hz)
        self.sync_channel = sync_channel
        self.on_warning = on_warning
        refs = list(layout.references if ref_channels is None else ref_channels)
        for c in refs:
            if not 0 <= c < layout.n_channels:
                raise UsageError(f"ref_channels: channel {c} out of range 0..{layout.n_channels - 1}")
        self._refs = refs if len(refs) >= 3 else []
        self._ref_layout = (SensorLayout("references", tuple(layout.channels[c] for c in refs))
                            if self._refs else None)
        self._judged = np.array([c.role is not ChannelRole.UNUSED or i in refs
                                 for i, c in enumerate(layout)])
        # silent so far (positions zero or NaN, rms zero or NaN: unplugged, as the
        # layout rule's unused channels, emacap.sensors.silent_channels): not judged
        # until they carry a signal
        self._silent = np.ones(layout.n_channels, bool)
        ch = layout.n_channels
        self._lost_frames = max(1, int(np.floor(st.lost_ms * 1e-3 * rate_hz)))
        self._rms_frames = max(1, int(np.floor(st.rms_high_ms * 1e-3 * rate_hz)))
        self._run_lost = np.zeros(ch, np.int64)
        self._run_rms = np.zeros(ch, np.int64)
        self._lost = np.zeros(ch, bool)
        self._high = np.zeros(ch, bool)
        stats_n = max(1, round(st.stats_window_s * rate_hz))
        self._valid = RowRing(stats_n, (ch,), bool, True)
        self._rms = RowRing(stats_n, (ch,), np.float32, np.nan)
        n_ref = len(self._refs)
        self._baseline = np.zeros((max(1, round(st.baseline_s * rate_hz)), n_ref, 3), np.float32)
        self._baseline_n = 0
        self._recent = RowRing(max(2, round(st.window_s * rate_hz)), (n_ref, 3), np.float32, np.nan)
        self._check_frames = max(1, round(st.check_every_s * rate_hz))
        self._since_check = 0
        self._rigidity: tuple[PairRigidity, ...] = ()
        self._loose: str | None = None
        self._ref_warning: QaWarning | None = None  # the reference record active, if any
        self._seq0: int | None = None
        self._last_seq = 0
        self._frames = 0
        self._audio_samples = 0
        self._audio_mag: RowRing | None = None  # speech |sample| of the last stats_window_s
        self._last_clip: int | None = None  # audio sample of the latest clipped sample
        self._lock = threading.Lock()
        self._records: deque[QaWarning] = deque(maxlen=max_records)
        self._active: dict[tuple[WarningKind, int | None], QaWarning] = {}
        super().__init__("qa-monitor", max_blocks, batch_s=batch_s)

    # --- results, from any thread --------------------------------------
    def warnings(self) -> list[QaWarning]:
        """Every record so far (the latest ``max_records``), oldest first."""
        with self._lock:
            return list(self._records)

    def snapshot(self) -> MonitorSnapshot:
        """The current state (see :class:`MonitorSnapshot`)."""
        with self._lock:
            valid, rms = self._valid.ordered(), self._rms.ordered()
            sensors = []
            for i, c in enumerate(self.layout):
                if not self._judged[i] or (self._frames and self._silent[i] and i not in self._refs):
                    continue
                r = rms[valid[:, i], i]
                sensors.append(SensorState(
                    c.name, i, c.role.value,
                    float(np.median(r)) if len(r) else float("nan"),
                    100.0 * (1.0 - float(valid[:, i].mean())) if len(valid) else 0.0,
                    bool(self._lost[i]), bool(self._high[i])))
            mag = self._audio_mag
            peak = float("nan") if mag is None else float(mag.data[:mag.count].max())
            return MonitorSnapshot(
                frames=self._frames, time_s=self._time(self._last_seq),
                sensors=tuple(sensors), rigidity=self._rigidity, loose_sensor=self._loose,
                audio_samples=self._audio_samples, audio_peak=peak,
                clipping=(WarningKind.AUDIO_CLIPPING, None) in self._active,
                active=tuple(self._active.values()))

    # --- the worker ----------------------------------------------------
    def _time(self, seq: int) -> float:
        return 0.0 if self._seq0 is None else (seq - self._seq0) / self.rate_hz

    def _emit(self, w: QaWarning) -> None:
        key = (w.kind, None if w.kind is WarningKind.AUDIO_CLIPPING else w.channel)
        with self._lock:
            if w.cleared:
                self._active.pop(key, None)
            else:
                self._active[key] = w
            self._records.append(w)
        if self.on_warning is not None:
            self._call(self.on_warning, w)  # its failure must not skip the state update

    def on_frames(self, block: FrameBlock) -> None:
        n = len(block)
        if n == 0:
            return
        if self._seq0 is None:
            self._seq0 = int(block.seq[0])
        valid = block.valid()
        if self._silent.any():
            self._silent &= ~carries_signal(block.positions, block.rms).any(axis=0)
        judged = self._judged & ~self._silent
        judged[self._refs] = True  # a reference that is silent is lost, not unplugged
        high = valid & (block.rms > self.settings.rms_threshold)
        records = self._runs(~valid & judged, high & judged, block.seq)
        with self._lock:
            self._valid.extend(valid)
            self._rms.extend(block.rms)
            self._frames += n
            self._last_seq = int(block.seq[-1])
        if self._refs:
            records += self._references(block, valid)
        # in frame order, however many frames the block holds (sorted is stable)
        for _, w in sorted(records, key=lambda r: r[0]):
            self._emit(w)

    def _runs(self, untracked: np.ndarray, high: np.ndarray,
              seq: np.ndarray) -> list[tuple[int, QaWarning]]:
        """Advance the per-sensor runs of untracked and high-rms frames (of judged
        sensors) by a block.

        A record for every sensor whose state changed, in frame order, with the
        index of its frame in the block.
        """
        if not (untracked.any() or high.any() or self._run_lost.any() or self._run_rms.any()):
            return []  # the usual block: every sensor tracked well, before and now
        st = self.settings
        self._run_lost, lost = self._advance(untracked, self._run_lost, self._lost_frames)
        self._run_rms, high_now = self._advance(high, self._run_rms, self._rms_frames)
        changes = []
        for kind, states, before, onset, cleared in (
            (WarningKind.SENSOR_LOST, lost, self._lost,
             f"lost: not tracked for more than {st.lost_ms:g} ms", "tracked again"),
            (WarningKind.RMS_HIGH, high_now, self._high,
             f"rms above {st.rms_threshold:g} for more than {st.rms_high_ms:g} ms",
             f"rms back below {st.rms_threshold:g}"),
        ):
            flips = states != np.vstack([before[None], states[:-1]])
            changes += [(int(k), c, kind, bool(states[k, c]), onset, cleared)
                        for k, c in np.argwhere(flips)]
        records = []
        for k, c, kind, on, onset, cleared in sorted(changes, key=lambda e: e[:2]):
            name = self.layout.channels[c].name
            records.append((k, QaWarning(kind, f"{name} {onset if on else cleared}",
                                         self._time(int(seq[k])), name, int(c), int(seq[k]),
                                         not on)))  # fmt: skip
        self._lost, self._high = lost[-1], high_now[-1]
        return records

    def _advance(self, bad: np.ndarray, run: np.ndarray, limit: int) -> tuple[np.ndarray, np.ndarray]:
        """Runs of ``bad`` (n, ch) frames continuing ``run`` (ch,): the runs after
        the block, and (n, ch) whether each frame's run is longer than ``limit``."""
        idx = np.arange(len(bad))[:, None]
        last_ok = np.maximum.accumulate(np.where(bad, -1, idx), axis=0)
        runs = np.where(last_ok >= 0, idx - last_ok, run + idx + 1)
        return runs[-1], runs > limit

    def _references(self, block: FrameBlock, valid: np.ndarray) -> list[tuple[int, QaWarning]]:
        """Take the block's reference positions; the records of the judgments due in it,
        with the index of the frame each was judged after."""
        both = np.flatnonzero(valid[:, self._refs].all(axis=1))
        pos = block.positions[both][:, self._refs]
        if self._baseline_n < len(self._baseline):
            take = pos[: len(self._baseline) - self._baseline_n]
            self._baseline[self._baseline_n:self._baseline_n + len(take)] = take
            self._baseline_n += len(take)
            pos = pos[len(take):]
        records = []
        for k in self._check_points(pos, both[len(both) - len(pos):]):
            w = self._judge_references(int(block.seq[k]))
            if w is not None:
                records.append((k, w))
        return records

    def _check_points(self, pos: np.ndarray, index: np.ndarray) -> Iterator[int]:
        """Take the reference positions ``pos`` (of the block's frames ``index``) into the
        latest window, yielding the index of each frame after which the window is to
        be judged: every ``check_every_s`` of frames once it is full, whatever the
        blocks' sizes."""
        ring = self._recent
        while len(pos):
            due = max(1, len(ring.data) - ring.count, self._check_frames - self._since_check)
            ring.extend(pos[:due])
            self._since_check += len(pos[:due])
            last = int(index[min(due, len(pos)) - 1])
            pos, index = pos[due:], index[due:]
            if ring.count >= len(ring.data) and self._since_check >= self._check_frames:
                self._since_check = 0
                yield last

    def _judge_references(self, seq: int) -> QaWarning | None:
        """The rigidity of the baseline and the latest window, judged after frame
        ``seq``: a record if it became loose or rigid again."""
        stacked = np.concatenate([self._baseline, self._recent.ordered()])
        data = np.zeros((len(stacked), len(self._refs), 7), np.float32)
        data[:, :, :3] = stacked
        assert self._ref_layout is not None
        st = QaSettings(rigidity_max_std_mm=self.settings.reference_tolerance_mm / 2)
        pairs, loose, _ = reference_rigidity(FrameBlock.from_pos_array(data), self._ref_layout,
                                             list(range(len(self._refs))), self.rate_hz, st)
        flagged = [p for p in pairs if p.flagged]
        active = self._ref_warning
        with self._lock:
            self._rigidity = tuple(pairs)
            self._loose = loose
        if flagged and active is None:
            if loose is not None:
                steps = ", ".join(f"{p.b if p.a == loose else p.a} {p.step_mm:+.1f} mm"
                                  for p in flagged if p.step_mm is not None)
                msg = f"reference {loose} loose: its distances changed ({steps})"
            else:
                msg = "references not rigid: " + ", ".join(f"{p.a}-{p.b}" for p in flagged)
            chan = None if loose is None else self._refs[self._ref_layout.index(loose)]
            self._ref_warning = QaWarning(WarningKind.REFERENCE_LOOSE, msg, self._time(seq),
                                          loose, chan, seq)
            return self._ref_warning
        if not flagged and active is not None:
            self._ref_warning = None
            return QaWarning(WarningKind.REFERENCE_LOOSE, "references rigid again",
                             self._time(seq), active.sensor, active.channel, seq, cleared=True)
        return None

    def on_audio(self, block: AudioBlock) -> None:
        n = len(block)
        if n == 0:
            return
        speech = [c for c in range(block.n_channels) if c != self.sync_channel]
        if not speech:
            return
        mag = np.abs(block.samples[:, speech]).max(axis=1)
        end = block.first_sample + n
        hold = round(self.settings.clip_hold_s * block.rate_hz)
        with self._lock:
            if self._audio_mag is None:
                window = max(1, round(self.settings.stats_window_s * block.rate_hz))
                self._audio_mag = RowRing(window, (), np.float32, 0.0)
            self._audio_samples = max(self._audio_samples, end)
            self._audio_mag.extend(mag)
        clipping = (WarningKind.AUDIO_CLIPPING, None) in self._active
        hits = np.flatnonzero(mag >= self.settings.clip_level)
        if len(hits):
            # a clipped sample more than the hold after the one before starts anew, in
            # one block as across blocks: the records do not depend on the blocks' sizes
            before = self._last_clip if clipping and self._last_clip is not None else -hold - 1
            at = block.first_sample + hits
            for k in np.flatnonzero(np.diff(at, prepend=before) > hold).tolist():
                if k or clipping:
                    self._clip_over(int(at[k - 1]) if k else before, hold, block.rate_hz)
                ch = speech[int(np.argmax(np.abs(block.samples[hits[k], speech])))]
                self._emit(QaWarning(
                    WarningKind.AUDIO_CLIPPING,
                    f"audio channel {ch} clipping (|sample| >= {self.settings.clip_level:g})",
                    int(at[k]) / block.rate_hz, channel=ch))
            self._last_clip, clipping = int(at[-1]), True
        if clipping and self._last_clip is not None and end - self._last_clip > hold:
            self._clip_over(self._last_clip, hold, block.rate_hz)

    def _clip_over(self, last_clip: int, hold: int, rate_hz: float) -> None:
        self._emit(QaWarning(WarningKind.AUDIO_CLIPPING, "audio clipping over",
                             (last_clip + hold) / rate_hz, cleared=True))
