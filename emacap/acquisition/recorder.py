"""The live recording pipeline: one trial loop for ``capture``, ``record`` and the GUI.

Threads and queues (after sounddevice's ``rec_unlimited.py``)::

    device.read()  ── reader thread ─┐                      ┌─ taps (put_frames/put_audio)
                                     ├─► bounded queue ─► writer thread ─► ring (pre-roll)
    audio callback ─► AudioCapture ──┘   (drops counted)                 └─► sink (a trial)
                      queue ─ audio thread

* The device reader thread reads :class:`~emacap.model.FrameBlock` s and the
  audio thread :class:`~emacap.model.AudioBlock` s (from
  :class:`~emacap.devices.audio.AudioCapture`, whose callback only copies into
  its own bounded queue, or from :class:`SimAudio`). Both put them on one
  bounded queue with ``put_nowait``: when the writer falls behind, a block is
  dropped and counted (``queue_frames``, ``queue_audio_samples``), never waited
  for, so backpressure never reaches the audio callback or the device.
* Taps get every block first, through their non-blocking ``put_frames`` /
  ``put_audio`` (each tap has its own queue and counts its own drops).
* The writer thread keeps the last ``preroll_s`` of frames and audio in a ring
  and, while a trial is open, writes every block to its sink: an
  :class:`~emacap.acquisition.session.ActiveTrial` (the session's HDF5 trial
  file, gaps filled there) or :class:`PosWavSink` (``emacap capture``'s
  ``.pos``/``.wav``). :meth:`Recorder.begin` starts the trial with the ring's
  pre-roll; :meth:`Recorder.end` keeps writing for ``postroll_s`` more of device
  time, then closes it. Drops during a trial go to the sink's ``note_dropped``.
* Memory is bounded whatever the session's length: the queue holds at most
  ``queue_blocks`` blocks, the ring ``preroll_s`` of data, and the sink flushes
  to disk (``ActiveTrial``: every 0.25 s). :attr:`Recorder.peak` counts the
  most either held, which the tests check over a long fast replay.

Faults become trial events (:attr:`TrialStats.events`, kept as trial notes by
:func:`record_trial`): a device reconnect (the gap before it is NaN frames in
the trial file), an audio overflow with its sample position, a post-roll cut
short, and a device whose frame counter lied (seq from arrival order, or a
restart: :func:`emacap.devices.base.counter_step`), which also goes to the
sink's optional ``note_step`` as a ``device_seq`` provenance step. A device
error (or no frames for ``frame_timeout_s``) is an outage: the reader closes
the device and opens it again on the :class:`~emacap.devices.backoff.Backoff`
schedule, the status line says ``DEVICE LOST`` meanwhile, and only after
``reconnect_timeout_s`` without a frame (None: never) does it give up, ending
the trial with :attr:`TrialStats.failure`. Any other exception in the reader
(a backend's bug) ends the trial the same way, never silently.

A trial never holds frames from before it began: the pre-roll ring is cut to
``preroll_s`` of arrival time as well as of frames, so a ring left over from
before an outage is not written. A trial whose frames have a hole (a device
that restarted, went silent or reconnected) keeps it as NaN rows (the sink's
:class:`~emacap.gaps.GapFiller`, ``GAP_BEFORE``), one note, and a
``device_gaps`` provenance step; :attr:`TrialStats.interruption` says why it
must be ``interrupted`` when the longest hole (or outage) exceeds ``max_gap_s``
or the device was still lost at its end.
"""

from __future__ import annotations

import dataclasses
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ..devices.backoff import Backoff
from ..devices.base import DeviceStats, counter_step
from ..errors import DeviceDisconnectedError, DeviceError, DeviceTimeoutError, UsageError
from ..gaps import GapFiller
from ..model import AudioBlock, FrameBlock
from .device_audio import AudioSource

__all__ = [
    "Tap",
    "TrialSink",
    "AudioSource",
    "PosWavSink",
    "TrialStats",
    "LiveStatus",
    "Recorder",
    "record_trial",
    "trial_verdict",
    "auto_seconds",
]


class Tap(Protocol):
    """A consumer of the live stream (viewer, QA monitor, LSL outlet); must never block."""

    def put_frames(self, block: FrameBlock) -> object: ...

    def put_audio(self, block: AudioBlock) -> object: ...

    def close(self) -> None: ...


class TrialSink(Protocol):
    """Where one trial goes; :class:`~emacap.acquisition.session.ActiveTrial` is one.

    A sink may also have ``note_step(name, params)``: a provenance step for the
    trial's description (the recorder's ``device_seq``), given at the trial's end.
    """

    def write_frames(self, block: FrameBlock) -> None: ...

    def write_audio(self, block: AudioBlock) -> None: ...

    def flush_if_due(self) -> None: ...

    def note_dropped(self, where: str, count: int) -> None: ...


class PosWavSink:
    """A trial as an AG501 ``.pos`` (and ``.wav``): ``emacap capture``'s files.

    Frames are gap filled (:class:`~emacap.gaps.GapFiller`: a NaN sample at every
    missing seq), so sample ``i`` is device frame ``first_seq + i``; ``filled``
    counts those stand-ins. ``pos`` and ``wav`` are open
    :class:`~emacap.formats.pos.PosWriter` / :class:`~emacap.formats.wav.WavWriter`.
    """

    def __init__(self, pos: Any, wav: Any = None) -> None:
        self.pos = pos
        self.wav = wav
        self._filler = GapFiller()
        self.samples = 0
        self.filled = 0
        self.audio_samples = 0
        self.audio_overflows = 0
        self.dropped: dict[str, int] = {}
        #: provenance steps (name, params) the recorder noted: ``device_seq``
        self.steps: list[tuple[str, dict[str, Any]]] = []

    def write_frames(self, block: FrameBlock) -> None:
        filled = self._filler(block)
        self.pos.write(filled.to_pos_array())
        self.samples += len(filled)
        self.filled += len(filled) - len(block)

    def write_audio(self, block: AudioBlock) -> None:
        if self.wav is not None:
            self.wav.write(block)
            self.audio_samples += len(block)
            self.audio_overflows += int(bool(block.overflow))

    def flush_if_due(self) -> None:
        self.pos.flush()

    def note_dropped(self, where: str, count: int) -> None:
        self.dropped[where] = self.dropped.get(where, 0) + int(count)

    def note_step(self, name: str, params: dict[str, Any]) -> None:
        self.steps.append((name, dict(params)))


@dataclass
class TrialStats:
    """What one trial received; ``frames`` are delivered frames (gaps not counted)."""

    frames: int = 0
    audio_samples: int = 0
    first_seq: int | None = None
    last_seq: int | None = None
    dropped: dict[str, int] = field(default_factory=dict)
    #: faults during the trial, as notes: reconnects, audio overflows, post-roll cut
    events: list[str] = field(default_factory=list)
    ended: bool = False  #: the source ran out (a finite replay)
    failure: Exception | None = field(default=None, repr=False)
    #: frames the trial covers, holes included (a seq that goes back continues it)
    span: int = 0
    #: the holes in the trial's frames: (seq after the hole, frames missing)
    gaps: list[tuple[int, int]] = field(default_factory=list)
    #: the longest outage (no frames, device lost) during the trial, wall time, s
    outage_s: float = 0.0
    #: why the trial must be ``interrupted`` (a hole or outage over ``max_gap_s``,
    #: the device lost at its end); None: it need not be
    interruption: str | None = None


@dataclass
class LiveStatus:
    """The operator's status line: frames, audio level, drops, sync, faults."""

    frames: int = 0  #: frames read since start
    audio_dbfs: float | None = None  #: speech channel rms of the last block, dB full scale
    dropped: int = 0  #: frames and audio blocks dropped so far (queue and audio callback)
    sync: str = "no audio"  #: "pulses", "no pulses" or "no audio"
    reconnects: int = 0
    recording: bool = False
    seconds: float = 0.0  #: device time of the open trial, s
    #: while the device is lost: why ("" while it streams)
    outage: str = ""
    outage_s: float = 0.0  #: how long it has been lost, s
    #: the device error the recorder gave up on ("" while none)
    failure: str = ""

    def line(self, warnings: Sequence[str] = ()) -> str:
        level = "-inf" if self.audio_dbfs is None else f"{self.audio_dbfs:5.1f}"
        state = f"REC {self.seconds:5.1f} s" if self.recording else "idle"
        parts = [state, f"frames {self.frames}", f"audio {level} dBFS",
                 f"dropped {self.dropped}", f"sync {self.sync}"]  # fmt: skip
        if self.failure:
            parts.insert(1, f"DEVICE FAILED: {self.failure}")
        elif self.outage:
            parts.insert(1, f"DEVICE LOST {self.outage_s:.1f} s: {self.outage}; reconnecting")
        if self.reconnects:
            parts.append(f"reconnects {self.reconnects}")
        parts.extend(warnings)
        return " | ".join(parts)


_END = object()  # the device ran out or failed: the reader's last item
#: No frame for this long (s) at a trial's end or beginning is the device being away,
#: not the batching of frames (``batch_s``) or the writer's latency.
_SILENCE_S = 0.1


@dataclass(frozen=True)
class _Outage:
    """The reader's marker, in order with the frames: the device was lost (``back`` False)
    or is back (``back`` True), with no frames from ``since`` to ``at`` (monotonic s)."""

    id: int
    why: str
    back: bool = False
    since: float = 0.0
    at: float = 0.0
_BATCH = 256  # queued blocks the writer takes at once


def _coalesce(items: list[Any]) -> list[Any]:
    """The frame blocks of a batch as one block per run (a reconnect starts a new run).

    Audio blocks pass as they are (their stamps are stored per block), ahead of
    the frames they came among: the two streams are stored apart, so only the
    order within each, and the end marker's place after them, matter. An item is
    ``(kind, block, reconnects, arrival)``: a run's arrival is its last block's, and
    a run has its first block's after it.
    """
    out: list[Any] = []
    run: list[FrameBlock] = []
    reconnects = 0
    arrival = first = 0.0

    def close_run() -> None:
        if run:
            out.append(("f", FrameBlock.concat(run) if len(run) > 1 else run[0], reconnects,
                        arrival, first))
            run.clear()

    for item in items:
        if isinstance(item, tuple) and item[0] == "f":
            if item[2]:
                close_run()
            if not run:
                reconnects, first = item[2], item[3]
            run.append(item[1])
            arrival = item[3]
        elif isinstance(item, tuple):
            out.append(item)
        else:
            close_run()
            out.append(item)
    close_run()
    return out


class _Trial:
    """The writer thread's state of the open trial."""

    def __init__(self, sink: TrialSink, frames: int | None) -> None:
        self.sink = sink
        self.limit = frames
        self.stats = TrialStats()
        self.noted: dict[str, int] = {}  # drop counts already given to the sink
        self.noted_total = -1
        self.started = False  # the pre-roll is written
        self.begun_at = time.monotonic()
        self.seen_seq: int | None = None  # the last seq read during the trial, written or not
        self.seen_pos = -1  # its place in the trial, holes included
        self.stop_at_pos: int | None = None  # last place to write, once end() is asked
        self.lost: dict[int, str] = {}  # outages not over, by id: why
        self.audio_left: int | None = None  # post-roll samples still to write
        self.deadline: float | None = None
        self.counters = (0, 0)  # the device's counter faults and restarts at begin()
        self.implausible = 0  # the device's implausible samples made NaN, at begin()
        #: the seq the writer saw last before begin(), if the device was silent then
        #: (no frame for ``_SILENCE_S``): a hole after it is the trial's outage
        self.silent_after: int | None = None
        self.done = threading.Event()


class Recorder:
    """The live pipeline over an open device and an optional audio source.

    Parameters
    ----------
    device:
        An open :class:`~emacap.devices.base.Device`.
    audio:
        An audio source (started here, stopped by :meth:`close`), or None.
    taps:
        Consumers of every block (``put_frames``, ``put_audio``, ``close``).
    preroll_s, postroll_s:
        Device time, s, kept before :meth:`begin` and written after :meth:`end`.
    queue_blocks:
        The queue between the readers and the writer, in blocks (frames and
        audio together); a full queue drops the new block and counts it.
    frame_timeout_s:
        No frames for this long is an outage, as a device error is: the device
        is closed and opened again with backoff.
    reconnect_timeout_s:
        Give up (a :class:`~emacap.errors.DeviceDisconnectedError`, the
        recorder's :attr:`failure`) once the device has sent no frame for this
        long, s; None (default): keep reconnecting until :meth:`close`. 0, or a
        device URL with ``reconnect=0``: never reopen, the first error is final.
    max_gap_s:
        A trial whose longest hole in its frames, or longest outage, exceeds
        this (device time, s) is to be ``interrupted``
        (:attr:`TrialStats.interruption`); shorter ones are kept as NaN rows
        with a note.
    poll_s:
        How long a thread waits for data before it checks for stop requests, s.
    batch_s:
        The reader reads a slow device (one that returns less than this much
        per read) at most every ``batch_s``, and the writer writes at most every
        ``batch_s``, frames of one batch as one block: a 250 Hz device otherwise
        gives a frame per read, and the cost is per block, not per frame. Taps
        see a block at most ``batch_s`` late.
    """

    def __init__(
        self,
        device: Any,
        audio: AudioSource | None = None,
        *,
        taps: Sequence[Tap] = (),
        preroll_s: float = 0.3,
        postroll_s: float = 0.3,
        queue_blocks: int = 1024,
        frame_timeout_s: float = 5.0,
        poll_s: float = 0.05,
        batch_s: float = 0.02,
        reconnect_timeout_s: float | None = None,
        max_gap_s: float = 0.5,
    ) -> None:
        for name, v in (("preroll_s", preroll_s), ("postroll_s", postroll_s), ("batch_s", batch_s),
                        ("max_gap_s", max_gap_s)):  # fmt: skip
            if not (math.isfinite(v) and v >= 0):
                raise UsageError(f"{name}={v}: must be a duration >= 0")
        if reconnect_timeout_s is not None and not reconnect_timeout_s >= 0:
            raise UsageError(f"reconnect_timeout_s={reconnect_timeout_s}: must be a duration >= 0")
        if queue_blocks < 1:
            raise UsageError(f"queue_blocks={queue_blocks}: must be at least 1")
        if not frame_timeout_s > 0:
            raise UsageError(f"frame_timeout_s={frame_timeout_s}: must be positive")
        self.device = device
        self.audio = audio
        self.taps = list(taps)
        self.rate_hz = float(device.info.rate_hz or 0.0)
        if not self.rate_hz > 0:
            raise DeviceError(f"{device.url}: the device does not say its frame rate")
        self.audio_rate_hz = float(audio.rate_hz) if audio is not None else 0.0
        self.preroll_frames = round(preroll_s * self.rate_hz)
        self.preroll_samples = round(preroll_s * self.audio_rate_hz)
        self.postroll_frames = round(postroll_s * self.rate_hz)
        self.postroll_samples = round(postroll_s * self.audio_rate_hz)
        self.frame_timeout_s = float(frame_timeout_s)
        self.reconnect_timeout_s = reconnect_timeout_s
        self.max_gap_s = float(max_gap_s)
        self.preroll_s = float(preroll_s)
        self.poll_s = float(poll_s)
        self.batch_s = float(batch_s)
        self._batch_frames = batch_s * self.rate_hz
        self._q: queue.Queue[Any] = queue.Queue(maxsize=queue_blocks)
        self._ring_f: deque[FrameBlock] = deque()
        self._ring_a: deque[AudioBlock] = deque()
        self._ring_t: tuple[deque[float], deque[float]] = (deque(), deque())  # arrival times
        self._ring_n = [0, 0]  # frames, audio samples in the ring
        self._dropped = {"queue_frames": 0, "queue_audio_samples": 0}
        #: the most the pipeline held at once: queue blocks, ring frames, ring samples
        self.peak = {"queue_blocks": 0, "ring_frames": 0, "ring_samples": 0}
        self._trial: _Trial | None = None
        self._last: _Trial | None = None  # the latest trial, ended or not
        self._lock = threading.Lock()  # guards _trial between the caller and the writer
        self._stop = threading.Event()
        self._reading = threading.Event()  # cleared: a ``frames`` trial has all it needs
        self._reading.set()
        self._read_span: int | None = None
        self._read_first: tuple[int, int] | None = None  # (last seq, its place) read
        self._threads: list[threading.Thread] = []
        self.failure: Exception | None = None
        self.ended = False
        self._status = LiveStatus()
        self._last_pulse: int | None = None  # audio sample of the last sync pulse seen
        self._reconnects = int(getattr(device.stats, "reconnects", 0))
        self.reopens = 0  #: times the reader closed and opened the device again
        option = getattr(device, "_option", None)  # a device URL's reconnect=0 is honoured
        self._may_reopen = bool(option("reconnect", True, bool)) if callable(option) else True
        self._lost: _Outage | None = None  # the outage now, if the device is lost
        self._lost_at = 0.0
        self._outages = 0
        self._seen_seq: int | None = None  # the last seq the writer saw
        self._seen_at = 0.0  # when the reader got it (monotonic s; 0: none yet)

    # --- life cycle ----------------------------------------------------
    def start(self) -> Recorder:
        """Start the audio source and the reader, audio and writer threads."""
        if self._threads:
            return self
        if self.audio is not None:
            self.audio.start()
        targets = [self._read_device, self._write]
        if self.audio is not None:
            targets.append(self._read_audio)
        for t in targets:
            th = threading.Thread(target=t, name=f"emacap-{t.__name__.strip('_')}", daemon=True)
            th.start()
            self._threads.append(th)
        return self

    def close(self) -> None:
        """Stop an open trial at once (no post-roll), the threads, the audio and the taps."""
        with self._lock:
            trial = self._trial
        if trial is not None:
            self.end(postroll=False)
        self._stop.set()
        for th in self._threads:
            th.join(timeout=5.0)
        self._threads.clear()
        if self.audio is not None:
            self.audio.stop()
        for tap in self.taps:
            tap.close()

    def __enter__(self) -> Recorder:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- trials ----------------------------------------------------------
    def begin(self, sink: TrialSink, *, frames: int | None = None) -> None:
        """Open a trial on ``sink``, starting with the ring's pre-roll.

        ``frames``: end the trial by itself once it spans that many device frames
        (seq ``first .. first + frames - 1``, gaps included; no post-roll); the
        reader then stops reading the device until the next trial, so a capture
        reads no more than it stores (call :meth:`begin` before :meth:`start`
        for that to hold from the first frame).
        """
        if frames is not None and frames < 1:
            raise UsageError(f"frames={frames}: must be at least 1")
        with self._lock:
            if self._trial is not None:
                raise UsageError("begin: a trial is already open; end it first")
            self._trial = self._last = _Trial(sink, frames)
            lost = self._lost
            if lost is not None:
                self._trial.lost[lost.id] = lost.why
                self._trial.stats.events.append(f"the device was lost when the trial began: "
                                                f"{lost.why}")
            st = getattr(self.device, "stats", None)
            if isinstance(st, DeviceStats):
                self._trial.counters = (st.counter_faults, st.counter_restarts)
            self._trial.implausible = int(getattr(st, "implausible", 0))
            self._trial.noted = self._drop_counts()  # drops before the trial are not its own
            if self._threads and self._seen_at and self._silence(self._trial) > 0:
                self._trial.silent_after = self._seen_seq
            self._read_span, self._read_first = frames, None
            self._reading.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait up to ``timeout`` s for the open trial to end by itself; True if it did."""
        with self._lock:
            trial = self._trial
        return True if trial is None else trial.done.wait(timeout)

    def end(self, *, postroll: bool = True, timeout: float | None = None) -> TrialStats:
        """Close the trial after ``postroll_s`` more of device time; what it received.

        A trial that ended by itself (``frames`` reached, the device failed or
        ended) is not changed; its stats are returned.

        ``timeout`` (default: the post-roll + 2 s) bounds the wall time the
        post-roll may take; a post-roll cut short is a trial event.
        """
        with self._lock:
            trial = self._last
            if trial is None:
                raise UsageError("end: no trial was begun")
            last = trial.seen_pos
            if trial.done.is_set():
                pass
            elif not postroll or self.postroll_frames == 0 or trial.seen_seq is None \
                    or not self._threads or trial.lost:
                trial.stop_at_pos = last + round(self._silence(trial) * self.rate_hz)
                trial.audio_left = 0
                self._finish(trial)
            else:
                # the trial ends where the device has got to by now: what it sent none of
                # since its last frame is the trial's too (missing, if it was away)
                silent = round(self._silence(trial) * self.rate_hz)
                trial.stop_at_pos = last + silent + self.postroll_frames
                trial.audio_left = self.postroll_samples if self.audio is not None else 0
                wait = self.postroll_frames / self.rate_hz + 2.0 if timeout is None else timeout
                trial.deadline = time.monotonic() + wait
        if not trial.done.wait(None if trial.deadline is None else
                               max(0.0, trial.deadline - time.monotonic()) + 5.0):
            with self._lock:  # the writer is stuck in a sink: give up on the post-roll
                trial.stats.events.append("post-roll cut short: the writer did not finish")
                self._finish(trial)
        return trial.stats

    def _silence(self, trial: _Trial) -> float:
        """How long (s) within ``trial`` since the last frame the writer has seen arrived, if
        over ``_SILENCE_S``: the device sent nothing since (or the writer is that late)."""
        if not self._threads:
            return 0.0
        now = time.monotonic()
        heard = self._seen_at or trial.begun_at
        return now - max(heard, trial.begun_at) if now - heard > _SILENCE_S else 0.0

    def status(self) -> LiveStatus:
        """A snapshot for the status line."""
        s = self._status
        with self._lock:
            t = self._trial
            s.recording = t is not None and not t.done.is_set()
            s.seconds = t.stats.span / self.rate_hz if t is not None else 0.0
        s.dropped = sum(self._drop_counts().values())
        s.reconnects = int(getattr(self.device.stats, "reconnects", 0)) + self.reopens
        lost = self._lost
        s.outage = "" if lost is None else lost.why
        s.outage_s = 0.0 if lost is None else time.monotonic() - self._lost_at
        s.failure = "" if self.failure is None else str(self.failure)
        return LiveStatus(**vars(s))

    # --- threads -----------------------------------------------------------
    def _put(self, item: Any) -> bool:
        try:
            self._q.put_nowait(item)
        except queue.Full:
            return False
        n = self._q.qsize()
        if n > self.peak["queue_blocks"]:
            self.peak["queue_blocks"] = n
        return True

    def _read_device(self) -> None:
        """The reader thread: read, and after a device error or silence, reconnect."""
        last = [time.monotonic()]  # when the last frame came
        while not self._stop.is_set():
            try:
                self._read_frames(last)
                break  # stopped, or a finite source ran out
            except DeviceError as e:  # a lost link, a silent device, a file that changed
                why: Exception = e
            except Exception as e:  # a backend's bug: ends the trial, never silently
                self.failure = DeviceError(f"{self.device.url}: the reader failed: "
                                           f"{type(e).__name__}: {e}")
                break
            if not self._reconnect(why, last[0]):
                break
        self._put_surely(_END)  # the end marker must not be dropped

    def _put_surely(self, item: Any) -> None:
        while not self._stop.is_set() and not self._put(item):
            time.sleep(self.poll_s)

    def _reconnect(self, why: Exception, last_frame: float) -> bool:
        """Close and reopen the device on the backoff schedule; False if given up or stopped."""
        dev = self.device
        if self.reconnect_timeout_s == 0 or not self._may_reopen:
            self.failure = why  # no reopening (capture, a URL's reconnect=0): the error is final
            return False
        self._outages += 1
        lost = _Outage(self._outages, str(why))
        self._lost_at = last_frame
        self._lost = lost
        self._put_surely(lost)
        if self.reconnect_timeout_s is None:
            give_up = math.inf
        else:
            give_up = max(0.0, self.reconnect_timeout_s - (time.monotonic() - last_frame))
        backoff = Backoff(dev.url, give_up)
        backoff.lost()
        info = (dev.info.n_channels, dev.info.rate_hz)
        while not self._stop.is_set():
            try:
                if backoff.attempt(self._reopen):
                    break
            except DeviceDisconnectedError:  # given up
                self.failure = DeviceDisconnectedError(
                    f"{dev.url}: device lost ({why}) and not back after "
                    f"{time.monotonic() - last_frame:.1f} s without frames")
                return False
            except Exception as e:  # the device's reopen cannot work (a bad option)
                self.failure = DeviceError(f"{dev.url}: device lost ({why}); reopening it "
                                           f"failed: {type(e).__name__}: {e}")
                return False
            self._stop.wait(max(0.01, min(self.poll_s, backoff.wait_s())))
        else:
            return False
        if (dev.info.n_channels, dev.info.rate_hz) != info:
            self.failure = DeviceError(
                f"{dev.url}: came back with {dev.info.n_channels} channels at "
                f"{dev.info.rate_hz:g} Hz, not {info[0]} at {info[1]:g} Hz")
            return False
        self.reopens += 1
        self._lost = None
        self._put_surely(_Outage(lost.id, lost.why, back=True, since=last_frame,
                                 at=time.monotonic()))
        return True

    def _reopen(self) -> None:
        try:
            self.device.close()
        except Exception:  # noqa: BLE001 - a dead link may fail to close; it is reopened anyway
            pass
        self.device.open()

    def _read_frames(self, last: list[float]) -> None:
        dev = self.device
        while not self._stop.is_set():
            if dev.ended:
                self.ended = True
                return
            if not self._reading.wait(self.poll_s):
                last[0] = time.monotonic()
                continue
            t_read = time.monotonic()
            block = dev.read(timeout=self.poll_s)
            if block is None:
                if time.monotonic() - last[0] > self.frame_timeout_s:
                    raise DeviceTimeoutError(
                        f"{dev.url}: no frames for {self.frame_timeout_s:g} s")
                continue
            last[0] = time.monotonic()
            self._status.frames += len(block)
            reconnects = int(getattr(dev.stats, "reconnects", 0)) + self.reopens
            item: Any = ("f", block, reconnects - self._reconnects, last[0])
            self._reconnects = reconnects
            for tap in self.taps:
                tap.put_frames(block)
            if not self._put(item):
                self._dropped["queue_frames"] += len(block)
            self._count_read(block)
            if len(block) < self._batch_frames:  # a slow device: let frames gather
                self._stop.wait(self.batch_s - (time.monotonic() - t_read))

    def _count_read(self, block: FrameBlock) -> None:
        if self._read_span is None:
            return
        first = self._read_first is None
        prev = (int(block.seq[0]) - 1, -1) if first else self._read_first
        assert prev is not None
        places = _places(block.seq, *prev)
        self._read_first = (int(block.seq[-1]), int(places[-1]))
        if int(places[-1]) >= self._read_span - 1:
            self._read_span = None
            self._reading.clear()

    def _read_audio(self) -> None:
        assert self.audio is not None
        while not self._stop.is_set():
            try:
                block = self.audio.read(timeout=self.poll_s)
            except DeviceError as e:
                self.failure = e
                return
            if block is None:
                continue
            self._level(block)
            for tap in self.taps:
                tap.put_audio(block)
            if not self._put(("a", block, 0, time.monotonic())):
                self._dropped["queue_audio_samples"] += len(block)

    def _level(self, block: AudioBlock) -> None:
        x = block.samples
        rms = float(np.sqrt(np.mean(np.square(x[:, 0], dtype=np.float64)))) if len(x) else 0.0
        self._status.audio_dbfs = max(-120.0, 20 * math.log10(rms)) if rms > 0 else None
        if x.shape[1] < 2:
            return
        if len(x) and float(np.max(np.abs(x[:, 1]))) > 0.25:
            self._last_pulse = block.end_sample
        # the AG501 pulses about once a second: a pulse in the last 2 s means sync is there
        seen = self._last_pulse is not None and block.end_sample - self._last_pulse < 2 * block.rate_hz
        self._status.sync = "pulses" if seen else "no pulses"

    def _write(self) -> None:
        while True:
            t0 = time.monotonic()
            try:
                items = [self._q.get(timeout=self.poll_s)]
            except queue.Empty:
                items = [None]
            if items[0] is not None and self._q.qsize() < _BATCH:
                self._stop.wait(self.batch_s - (time.monotonic() - t0))  # let blocks gather
            while items[-1] is not None and len(items) < _BATCH:
                try:
                    items.append(self._q.get_nowait())
                except queue.Empty:
                    break
            with self._lock:
                for item in _coalesce(items):
                    trial = self._trial
                    if trial is not None and trial.done.is_set():
                        trial = None
                    try:
                        self._handle(item, trial)
                    except Exception as e:  # a sink's write failed (a full disk): the trial ends
                        if trial is not None:
                            trial.stats.failure = e
                            self._finish(trial)
            if items[-1] is None and self._stop.is_set():
                return

    def _handle(self, item: Any, trial: _Trial | None) -> None:
        if item is _END:
            if trial is not None:
                trial.stats.ended = self.ended
                trial.stats.failure = self.failure
                self._finish(trial)
            return
        if isinstance(item, _Outage):
            if trial is not None:
                self._outage(trial, item)
            return
        if trial is not None and not trial.started:
            trial.started = True
            self._preroll(trial)
        if item is not None:
            kind, block, reconnects, arrival, *first = item
            self._ring(kind, block, arrival)
            if trial is not None:
                if kind == "a":
                    self._audio(trial, block)
                else:
                    if trial.silent_after is not None:
                        self._silent_start(trial, block, first[0] if first else arrival)
                    if self._frames(trial, block) and reconnects:
                        trial.stats.events.append(
                            f"device reconnected before frame {int(block.seq[0])} "
                            f"({reconnects} reconnect(s)); the frames lost are NaN")
        if trial is None:
            return
        self._note_drops(trial)
        if self._trial_complete(trial):
            self._finish(trial)
        elif trial.deadline is not None and time.monotonic() > trial.deadline:
            trial.stats.events.append("post-roll cut short: the device sent too little")
            self._finish(trial)
        elif item is None:
            trial.sink.flush_if_due()

    def _outage(self, trial: _Trial, o: _Outage) -> None:
        """An outage marker during the trial: a note when the device is lost and back."""
        st = trial.stats
        after = "" if trial.seen_seq is None else f" after frame {trial.seen_seq}"
        if not o.back:
            if o.id not in trial.lost:
                trial.lost[o.id] = o.why
                st.events.append(f"device lost{after}: {o.why}")
            return
        if trial.lost.pop(o.id, None) is None and trial.seen_seq is None:
            return  # lost and back before the trial took a frame: not its outage
        within = o.at - max(o.since, trial.begun_at)  # the part of it inside the trial
        st.outage_s = max(st.outage_s, within)
        st.events.append(f"device back{after} after {o.at - o.since:.2f} s without frames "
                         f"({within:.2f} s of them in the trial; reconnected)"
                         + ("; the frames it lost are NaN" if trial.seen_seq is not None else
                            ": the trial has no frames from before"))

    def _ring(self, kind: str, block: Any, arrival: float) -> None:
        i, ring, keep = (0, self._ring_f, self.preroll_frames) if kind == "f" else (
            1, self._ring_a, self.preroll_samples)
        if kind == "f" and len(block):
            self._seen_seq, self._seen_at = int(block.seq[-1]), arrival
        times = self._ring_t[i]
        ring.append(block)
        times.append(arrival)
        self._ring_n[i] += len(block)
        while ring and self._ring_n[i] - len(ring[0]) >= keep:
            self._ring_n[i] -= len(ring.popleft())
            times.popleft()
        key = "ring_frames" if i == 0 else "ring_samples"
        if self._ring_n[i] > self.peak[key]:
            self.peak[key] = self._ring_n[i]

    def _preroll(self, trial: _Trial) -> None:
        """The trial's first write: the ring's last ``preroll_s`` of frames and audio.

        Only blocks whose last frame the reader got within ``preroll_s`` before
        :meth:`begin`: what the ring held from before an outage is not the
        trial's.
        """
        oldest = trial.begun_at - self.preroll_s
        rings: tuple[deque[Any], deque[Any]] = (self._ring_f, self._ring_a)
        for i, ring in enumerate(rings):
            times = self._ring_t[i]
            while times and times[0] < oldest:
                times.popleft()
                self._ring_n[i] -= len(ring.popleft())
        if self._ring_f:
            f = FrameBlock.concat(list(self._ring_f))
            self._frames(trial, f[max(0, len(f) - self.preroll_frames):])
        skip = self._ring_n[1] - self.preroll_samples
        for blk in self._ring_a:
            if skip < len(blk):
                self._audio(trial, _audio_slice(blk, max(0, skip), len(blk)))
            skip -= len(blk)

    def _silent_start(self, trial: _Trial, block: FrameBlock, arrival: float) -> None:
        """The first frames of a trial begun while the device sent nothing: if the pre-roll
        gave none and the counter has a hole since, the wait for them is an outage."""
        after, trial.silent_after = trial.silent_after, None
        st = trial.stats
        missed = int(block.seq[0]) - after - 1 if after is not None else 0
        waited = arrival - trial.begun_at
        if st.first_seq is not None or missed <= 0 or waited <= _SILENCE_S:
            return
        st.outage_s = max(st.outage_s, waited)
        st.events.append(f"no frames from the device for the first {waited:.2f} s of the trial "
                         f"(it was away when the trial began; {missed} frame(s) of its counter "
                         "never came)")

    def _frames(self, trial: _Trial, block: FrameBlock) -> bool:
        """Write the part of ``block`` the trial takes; whether there was any.

        The trial's length counts places, holes included, and a seq that goes
        back (a ``follow://`` folder's next file, kept as the device gave it)
        continues it: so ``frames=N`` and the post-roll end where they should.
        """
        st = trial.stats
        if not len(block):
            return False
        if st.first_seq is None:
            st.first_seq = int(block.seq[0])
        prev_seq = int(block.seq[0]) - 1 if trial.seen_seq is None else trial.seen_seq
        places = _places(block.seq, prev_seq, trial.seen_pos)
        trial.seen_seq, trial.seen_pos = int(block.seq[-1]), int(places[-1])
        cut = trial.stop_at_pos
        if trial.limit is not None:
            cut = trial.limit - 1 if cut is None else min(cut, trial.limit - 1)
        n = len(block) if cut is None else int(np.searchsorted(places, cut, side="right"))
        if n == 0:
            return False
        block = block[:n]
        steps = np.diff(block.seq, prepend=prev_seq)
        for k in np.flatnonzero(steps > 1).tolist():
            if st.last_seq is not None or k > 0:  # a hole inside the trial, not before it
                st.gaps.append((int(block.seq[k]), int(steps[k]) - 1))
        trial.sink.write_frames(block)
        st.frames += len(block)
        st.last_seq = int(block.seq[-1])
        st.span = int(places[n - 1]) + 1
        return True

    def _audio(self, trial: _Trial, block: AudioBlock) -> None:
        if trial.audio_left is not None:
            if trial.audio_left <= 0:
                return
            if len(block) > trial.audio_left:
                block = _audio_slice(block, 0, trial.audio_left)
            trial.audio_left -= len(block)
        if block.overflow:
            trial.stats.events.append(
                f"audio overflow at sample {block.first_sample} "
                f"({block.first_sample / block.rate_hz:.3f} s): samples before it were lost")
        trial.sink.write_audio(block)
        trial.stats.audio_samples += len(block)

    def _drop_counts(self) -> dict[str, int]:
        """Everything dropped so far, by where: the queue, and the audio callback's queue."""
        counts = dict(self._dropped)
        stats = getattr(self.audio, "stats", None)
        if stats is not None and hasattr(stats, "samples_dropped"):
            counts["audio_callback_samples"] = int(stats.samples_dropped)
        return counts

    def _note_drops(self, trial: _Trial) -> None:
        total = sum(self._dropped.values()) + int(
            getattr(getattr(self.audio, "stats", None), "samples_dropped", 0))
        if total == trial.noted_total:
            return
        trial.noted_total = total
        for where, n in self._drop_counts().items():
            new = n - trial.noted.get(where, 0)
            if new:
                trial.sink.note_dropped(where, new)
                trial.stats.dropped[where] = trial.stats.dropped.get(where, 0) + new
                trial.noted[where] = n

    def _trial_complete(self, trial: _Trial) -> bool:
        # by the place seen, not written: a gap may jump past the end of the trial
        seen = trial.seen_pos
        if trial.limit is not None and seen >= trial.limit - 1:
            return True
        if trial.stop_at_pos is None:
            return False
        frames_done = seen >= trial.stop_at_pos
        return frames_done and (trial.audio_left is None or trial.audio_left <= 0)

    def _finish(self, trial: _Trial) -> None:
        """Close ``trial`` (called with the lock held)."""
        if trial.done.is_set():
            return
        if self._trial is trial:
            self._trial = None
        self._note_counter(trial)
        self._note_tail(trial)
        self._note_gaps(trial)
        bad = int(getattr(getattr(self.device, "stats", None), "implausible", 0)) - trial.implausible
        if bad > 0:
            trial.stats.events.append(f"{bad} sensor sample(s) with values no articulograph "
                                      "produces, stored as NaN (not tracked)")
        trial.done.set()

    def _note_tail(self, trial: _Trial) -> None:
        """Frames missing at the trial's end (the device away when it was ended, or gone
        before its post-roll came): an outage of the trial, with a note."""
        st = trial.stats
        cut = trial.stop_at_pos
        if trial.limit is not None and cut is not None:
            cut = min(cut, trial.limit - 1)
        if cut is None or st.failure is not None or st.ended:
            return
        missing = cut + 1 - st.span
        if missing < 2:  # a lone frame lost at the end is a dropped frame, not an outage
            return
        st.outage_s = max(st.outage_s, missing / self.rate_hz)
        st.events.append(f"no frames from the device for the last {missing / self.rate_hz:.2f} s "
                         f"of the trial ({missing} frame(s) after frame {st.last_seq} never "
                         "came before it ended)")

    def _note_gaps(self, trial: _Trial) -> None:
        """The trial's holes and outages: one note, a ``device_gaps`` step, the verdict."""
        st = trial.stats
        longest = max(st.gaps, key=lambda g: g[1], default=None)
        longest_s = 0.0 if longest is None else longest[1] / self.rate_hz
        if st.gaps:
            assert longest is not None
            lost = sum(n for _, n in st.gaps)
            st.events.append(
                f"{len(st.gaps)} hole(s) in the device's frames, {lost} frame(s) "
                f"({lost / self.rate_hz:.3f} s) in all, the longest {longest[1]} "
                f"({longest_s:.3f} s) before frame {longest[0]}: stored as NaN rows, "
                "flagged GAP_BEFORE")
            note_step = getattr(trial.sink, "note_step", None)
            if callable(note_step):
                note_step("device_gaps", {
                    "holes": len(st.gaps), "frames_lost": lost, "longest_frames": longest[1],
                    "longest_before_seq": longest[0], "outage_s": round(st.outage_s, 3),
                    "max_gap_s": self.max_gap_s, "first_holes": [list(g) for g in st.gaps[:100]],
                })  # fmt: skip
        if trial.lost:
            why = next(iter(trial.lost.values()))
            st.interruption = f"the device was lost and not back when the trial ended ({why})"
        elif max(longest_s, st.outage_s) > self.max_gap_s:
            what = (f"a hole of {longest_s:.3f} s before frame {longest[0]}"
                    if longest is not None and longest_s >= st.outage_s
                    else f"an outage of {st.outage_s:.2f} s")
            st.interruption = f"{what} in the device's frames, longer than max_gap_s={self.max_gap_s:g}"

    def _note_counter(self, trial: _Trial) -> None:
        """A trial event and a ``device_seq`` step if the device's seq was not its own."""
        st = getattr(self.device, "stats", None)
        step = counter_step(st, *trial.counters) if isinstance(st, DeviceStats) else None
        if step is None:
            return
        trial.stats.events.append(
            f"{step['note']} ({step['counter_faults']} counter fault(s), "
            f"{step['counter_restarts']} restart(s) during the trial)")
        note_step = getattr(trial.sink, "note_step", None)
        if callable(note_step):
            note_step("device_seq", step)


def _places(seq: np.ndarray, prev_seq: int, prev_place: int) -> np.ndarray:
    """Each frame's place in a trial, holes included: a seq that goes back counts as next.

    ``prev_seq``/``prev_place``: the frame before ``seq[0]`` (place -1 for none).
    """
    steps = np.diff(seq, prepend=prev_seq)
    return prev_place + np.cumsum(np.maximum(steps, 1))


def _audio_slice(block: AudioBlock, start: int, stop: int) -> AudioBlock:
    """Samples ``start:stop`` of ``block``, its stamps moved to the first of them."""
    return dataclasses.replace(
        block, first_sample=block.first_sample + start, samples=block.samples[start:stop],
        adc_time=block.adc_time + start / block.rate_hz, overflow=block.overflow and start == 0,
    )  # fmt: skip


def auto_seconds(text: str, *, per_char_s: float = 0.08, minimum_s: float = 1.5) -> float:
    """How long ``--auto`` records a prompt: its reading time from its length, s.

    About 12 characters per second (read speech, with pauses), plus the pre- and
    post-roll the recorder adds; at least ``minimum_s``.
    """
    return max(minimum_s, len(text.strip()) * per_char_s)


def record_trial(
    session: Any,
    recorder: Recorder,
    planned: Any,
    *,
    seconds: float | None = None,
    stop: threading.Event | None = None,
    retake_of: int | None = None,
) -> Any:
    """Record one trial of ``session`` through ``recorder``; its :class:`TrialRecord`.

    Records for ``seconds`` (None: until ``stop`` is set) of wall time, then the
    post-roll, then stops the trial: ``ok``, or ``interrupted`` when the device
    failed or ended, or a hole or outage in its frames exceeded the recorder's
    ``max_gap_s`` (:func:`trial_verdict`). The trial's events (reconnects,
    outages, holes, audio overflows) become its notes; drops are in its counts.
    """
    trial = session.start_trial(planned, retake_of=retake_of)
    recorder.begin(trial)
    t_end = None if seconds is None else time.monotonic() + seconds
    while True:
        if recorder.wait(0.05):
            break
        if stop is not None and stop.is_set():
            break
        if t_end is not None and time.monotonic() >= t_end:
            break
    stats = recorder.end()
    trial.record.notes.extend(stats.events)
    if session.active is not trial:  # a write failed: the trial is recorded interrupted
        return trial.record
    status, note = trial_verdict(stats)
    return trial.stop(status, note=note)


def trial_verdict(stats: TrialStats, status: str = "ok",
                  note: str | None = None) -> tuple[str, str | None]:
    """The status and note a stopped trial gets: ``interrupted`` with why if the device
    failed, ended, or had a hole or outage over ``max_gap_s``; else ``status``, ``note``."""
    if stats.failure is not None:
        return "interrupted", f"device error: {stats.failure}"
    if stats.ended:
        return "interrupted", "the device ended"
    if stats.interruption is not None:
        return "interrupted", stats.interruption
    return status, note
