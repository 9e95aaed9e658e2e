"""The live view: a tap that keeps the newest data, and the window that draws it.

:class:`ViewerTap` is an :class:`~emacap.acquisition.taps.Tap`: the recorder
(or :class:`DeviceFeed` for ``emacap view --device URL``) puts blocks into it
without ever blocking; its worker keeps only the last ``window_s`` seconds in
fixed rings (frames at the device rate, the speech audio as a min/max envelope
of ``audio_decimate`` samples per column), so however long the session runs,
what the GUI copies per redraw stays the same size. :class:`LiveWindow` pulls
a :meth:`ViewerTap.view` at up to 60 fps on the GUI thread, draws it and
measures the latency from the newest frame's reception (``host_time_ns``,
``time.monotonic_ns()``) to the end of the draw.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from PySide6 import QtCore, QtWidgets

from ..acquisition.monitor import QaMonitor
from ..acquisition.ring import RowRing
from ..acquisition.taps import Tap
from ..errors import EmaError
from ..model import AudioBlock, FrameBlock, SensorLayout
from .scene import CLIP_DBFS, SensorGroups, level_dbfs, speech_channel, status_from_snapshot
from .widgets import ArticulationPanel

__all__ = ["LiveData", "ViewerTap", "LiveWindow", "DeviceFeed", "viewer_tap"]

#: A sync pulse is a rise of the sync channel through this level (full scale 1.0).
PULSE_LEVEL = 0.5
#: The live window lists the monitor's last this many warnings (started and cleared).
HISTORY = 6
#: The status table, the warning banners and the counters line are redrawn this often (s):
#: 5 Hz reads as live, and a table's relayout at every 60 fps frame cost the paint.
TEXT_PERIOD_S = 0.2


@dataclass(frozen=True)
class LiveData:
    """What the view draws now: copies, safe to use on another thread.

    ``times`` s since the first frame the tap saw ((k,), from seq), ``positions``
    (k, n_ch, 3) mm; ``audio_lo``/``audio_hi`` the speech envelope (columns of
    ``audio_decimate`` samples) ending at ``audio_end_s``; ``missing`` frames
    the seq skipped, ``dropped`` frames the tap's queue refused;
    ``newest_host_ns`` the reception time of the newest frame;
    ``pulse_age_s`` how long since the last sync pulse (None: none yet);
    ``held`` says why the newest frame's head pose is the last good one
    (:func:`~emacap.viewer.headframe.hold_pose`; None: it is its own);
    ``audio_at_s`` where the envelope's end lies on the frames' time axis (``times``):
    the newest frame's time plus how much later (host clock, ``time.monotonic_ns``)
    the newest audio block arrived than the newest frame, so that one time is one
    place in the traces and the waveform although device and sound card have
    clocks of their own.
    """

    frames: int
    times: np.ndarray
    positions: np.ndarray
    audio_lo: np.ndarray
    audio_hi: np.ndarray
    audio_column_s: float
    audio_end_s: float
    peak_dbfs: float
    clipping: bool
    missing: int
    dropped: int
    newest_host_ns: int
    pulse_age_s: float | None
    held: str | None = None
    audio_at_s: float = 0.0


class ViewerTap(Tap):
    """The newest ``window_s`` seconds of frames and speech audio, for drawing.

    Parameters
    ----------
    n_channels, rate_hz:
        The device's channel count and nominal frame rate (Hz).
    audio_rate_hz:
        The audio's sample rate (Hz).
    speech_channel, sync_channel:
        0-based audio channels of the speech and of the sync pulse (None: none).
    window_s:
        Seconds kept (the time series and waveform span).
    audio_decimate:
        Samples per envelope column (16 at 48 kHz: 3000 columns a second).
    ref_channels:
        0-based reference channels (3 or more): the frames are kept head-corrected,
        onto the references' median pose over the first ``pose_s`` seconds in
        which they are all tracked (nothing is shown before), in the anatomical
        head frame of that pose (:mod:`.headframe`) when ``layout`` names them UI,
        LMA and RMA. A frame whose references do not fit keeps the last good head
        pose (:attr:`LiveData.held`). Without references: the device frame.
    layout:
        The device's sensors (names for the anatomical frame and the messages).
    """

    def __init__(self, n_channels: int, rate_hz: float, *, audio_rate_hz: float = 48000.0,
                 speech_channel: int = 0, sync_channel: int | None = None, window_s: float = 5.0,
                 audio_decimate: int = 16, max_blocks: int = 512,
                 ref_channels: Sequence[int] = (), pose_s: float = 1.0,
                 layout: SensorLayout | None = None) -> None:  # fmt: skip
        if not rate_hz > 0 or not audio_rate_hz > 0:
            raise EmaError(f"rate_hz={rate_hz!r}, audio_rate_hz={audio_rate_hz!r}: must be > 0")
        self.rate_hz = float(rate_hz)
        self.audio_rate_hz = float(audio_rate_hz)
        self.speech_channel = speech_channel
        self.sync_channel = sync_channel
        self.decimate = max(1, int(audio_decimate))
        n = max(2, int(round(window_s * rate_hz)))
        cols = max(2, int(round(window_s * audio_rate_hz / self.decimate)))
        self._lock = threading.Lock()
        self._seq = RowRing(n, (), np.int64, -1)
        self._pos = RowRing(n, (n_channels, 3), np.float32, np.nan)
        self._lo = RowRing(cols, (), np.float32, 0.0)
        self._hi = RowRing(cols, (), np.float32, 0.0)
        self._pending = np.zeros(0, np.float32)  # speech samples short of a whole column
        self._seq0: int | None = None
        self._last_seq: int | None = None
        self._frames = 0
        self._missing = 0
        self._newest_ns = 0
        self._audio_samples = 0
        self._audio_host_ns = 0  # arrival of the newest audio block
        self._sync_high = False
        self._last_pulse: int | None = None  # audio sample of the latest pulse's rise
        self.refs = list(ref_channels) if len(ref_channels) >= 3 else []
        self._pose_frames = max(25, int(round(pose_s * rate_hz)))
        self._pose: Any = None
        self._held: list[FrameBlock] = []  # frames before the pose is known
        self._calibration: Any = None
        self._calibration_refs: list[int] = []
        self.layout = layout
        self._view: Any = None  # the OcclusalFrame the frames are drawn in (None: the head frame)
        self._last_motion: Any = None  # the last good device -> view motion (hold_pose)
        self._held_note: str | None = None
        super().__init__("viewer", max_blocks)

    def use_calibration(self, calibration: Any, layout: SensorLayout) -> None:
        """Head-correct the frames to come by a session calibration
        (:class:`~emacap.calibration.session.SessionCalibration`: its reference pose
        and occlusal frame, the frame a session's palate is drawn in) instead of the
        first second's pose, its references found by name in the device's
        ``layout``. The frames held in the old frame are blanked (NaN).

        Raises ``CalibrationError`` if the device lacks one of its references."""
        refs = calibration.channels_in(layout, "the live view")
        with self._lock:
            self._calibration = calibration
            self._calibration_refs = refs
            # its own output frame, the one its palate is traced in
            self._view = calibration.occlusal
            self._last_motion = None  # a motion into the old frame
            self._pos.data[:] = np.nan

    @property
    def frame_name(self) -> str:
        """The frame the positions are in, as the views' titles name it."""
        from .headframe import frame_name

        return frame_name(self._view, self._calibration is not None or self._pose is not None)

    @property
    def frame_anatomical(self) -> bool:
        """Whether the frame's axes are anterior, left and up (an occlusal or anatomical one)."""
        return self._view is not None

    @property
    def frame_note(self) -> str:
        """Which frame the positions are in and what made it, for the window."""
        if self._calibration is not None:
            return f"{self.frame_name} (the session's calibration)"
        if not self.refs:
            return "device frame (no reference sensors)"
        if self._pose is None:
            return "waiting for the reference sensors to define the head frame"
        return f"{self.frame_name} (the references' pose over the first second)"

    def _head(self, block: FrameBlock) -> FrameBlock | None:
        """``block`` head-corrected, every frame with a head pose (its own or the last
        good one); None while the pose is still being collected."""
        from ..calibration.pose import reference_pose
        from .headframe import anatomical_frame

        cal = self._calibration
        if cal is not None:
            return self._corrected(block, self._calibration_refs, cal.reference_pose)
        if self._pose is None:
            self._held.append(block)
            held = FrameBlock.concat(self._held)
            if len(held) < self._pose_frames:
                return None
            try:
                self._pose = reference_pose(held, self.refs, self.rate_hz, start_s=0.0,
                                            duration_s=len(held) / self.rate_hz)  # fmt: skip
            except EmaError:  # references not tracked well enough yet: try the next second
                self._held = []
                return None
            self._held = []
            block = held
            if self.layout is not None:
                names = [self.layout.names[c] for c in self.refs]
                self._view = anatomical_frame(names, self._pose.positions)
        return self._corrected(block, self.refs, self._pose)

    def _corrected(self, block: FrameBlock, refs: list[int], pose: Any) -> FrameBlock:
        from ..calibration.headcorr import head_correct
        from .headframe import held_text, hold_pose

        view = None if self._view is None else self._view.transform
        out = head_correct(block, refs, pose, output_transform=view, rotate_angles=False)
        target = pose.positions if view is None else view.apply(pose.positions)
        out, held, self._last_motion = hold_pose(block, out, refs, target, self._last_motion)
        note = None
        if len(held) and held[-1]:
            lost = [c for c in refs if not np.isfinite(block.positions[-1, c]).all()]
            note = held_text([self.layout.names[c] if self.layout else f"Ch{c + 1}" for c in lost])
        self._held_note = note
        return out

    def on_frames(self, block: FrameBlock) -> None:
        if self.refs or self._calibration is not None:
            corrected = self._head(block)
            if corrected is None:
                return
            block = corrected
        if not len(block):
            return
        seq = block.seq
        with self._lock:
            if self._seq0 is None:
                self._seq0 = int(seq[0])
            prev = self._last_seq if self._last_seq is not None else int(seq[0]) - 1
            steps = np.diff(np.concatenate([[prev], seq]))
            self._missing += int(np.sum(np.maximum(steps - 1, 0)))
            self._last_seq = int(seq[-1])
            self._seq.extend(seq)
            self._pos.extend(block.positions)
            self._frames += len(block)
            self._newest_ns = int(block.host_time_ns[-1])

    def on_audio(self, block: AudioBlock) -> None:
        # a block a source did not stamp is stamped on its way through the tap
        host_ns = block.host_time_ns or time.monotonic_ns()
        s = block.samples.reshape(len(block.samples), -1)
        speech = s[:, min(self.speech_channel, s.shape[1] - 1)]
        with self._lock:
            x = np.concatenate([self._pending, speech]) if self._pending.size else speech
            whole = len(x) // self.decimate * self.decimate
            cols = x[:whole].reshape(-1, self.decimate)
            self._lo.extend(cols.min(axis=1))
            self._hi.extend(cols.max(axis=1))
            self._pending = np.array(x[whole:], np.float32)
            if self.sync_channel is not None and self.sync_channel < s.shape[1]:
                high = s[:, self.sync_channel] > PULSE_LEVEL
                rises = np.flatnonzero(high & ~np.concatenate([[self._sync_high], high[:-1]]))
                if rises.size:
                    self._last_pulse = self._audio_samples + int(rises[-1])
                self._sync_high = bool(high[-1])
            self._audio_samples += len(s)
            self._audio_host_ns = host_ns

    def view(self) -> LiveData:
        """A copy of what the tap holds now (any thread)."""
        with self._lock:
            seq = self._seq.ordered().copy()
            pos = self._pos.ordered().copy()
            lo, hi = self._lo.ordered().copy(), self._hi.ordered().copy()
            seq0 = self._seq0 or 0
            frames, missing, newest = self._frames, self._missing, self._newest_ns
            samples, pulse, held = self._audio_samples, self._last_pulse, self._held_note
            audio_ns = self._audio_host_ns
        end_s = samples / self.audio_rate_hz
        times = (seq - seq0) / self.rate_hz
        at_s = end_s
        if len(times) and newest and audio_ns:
            at_s = float(times[-1]) + (audio_ns - newest) / 1e9
        recent = max(1, int(0.05 * self.audio_rate_hz / self.decimate))
        peak = level_dbfs(np.concatenate([lo[-recent:], hi[-recent:]]))
        whole = level_dbfs(np.concatenate([lo, hi])) if lo.size else float("-inf")
        return LiveData(
            frames, times, pos, lo, hi, self.decimate / self.audio_rate_hz,
            end_s, peak, whole >= CLIP_DBFS, missing, self.dropped.frames, newest,
            None if pulse is None else (samples - pulse) / self.audio_rate_hz, held, at_s,
        )  # fmt: skip


def viewer_tap(layout: SensorLayout, rate_hz: float, *, audio_rate_hz: float = 48000.0,
               audio_channels: int = 1, sync_channel: int | None = None) -> ViewerTap:  # fmt: skip
    """The :class:`ViewerTap` of a device's frames (``layout``, ``rate_hz`` Hz) and its
    audio: the speech channel drawn, the sync channel (0-based, or None) watched, the
    layout's references for the head frame."""
    return ViewerTap(layout.n_channels, rate_hz, audio_rate_hz=audio_rate_hz,
                     speech_channel=speech_channel(audio_channels, sync_channel),
                     sync_channel=sync_channel, ref_channels=layout.references,
                     layout=layout)  # fmt: skip


class LiveWindow(QtWidgets.QMainWindow):
    """The articulation panel over a :class:`ViewerTap`, redrawn up to ``fps`` times a second.

    ``monitor`` (a :class:`~emacap.acquisition.monitor.QaMonitor` fed the same
    blocks) fills the status table five times a second (:data:`TEXT_PERIOD_S`) and its
    active warnings show in red. ``latencies_ms`` holds the device→screen latency of the last 1000
    redraws, ``redraw_ms`` their draw time.
    """

    def __init__(self, tap: ViewerTap, layout: SensorLayout, *, monitor: QaMonitor | None = None,
                 fps: float = 60.0, title: str = "live") -> None:  # fmt: skip
        super().__init__()
        self.tap = tap
        self.sensor_layout = layout
        self.monitor = monitor
        self.setWindowTitle(f"emacap view: {title}")
        self.panel = ArticulationPanel()
        groups = SensorGroups.of(layout)
        from .replay import default_series

        self.panel.set_sensors(groups, default_series(groups))
        self.stats = QtWidgets.QLabel("waiting for frames")
        self.stats.setSizePolicy(QtWidgets.QSizePolicy.Policy.Ignored, QtWidgets.QSizePolicy.Policy.Preferred)
        self.warnings = QtWidgets.QLabel("")
        self.warnings.setStyleSheet("QLabel { color: white; background: #c0392b; font-weight: bold; padding: 3px }")
        self.warnings.hide()
        #: The monitor's last warnings, newest first, with their times: what came and went.
        self.history = QtWidgets.QLabel("")
        self.history.setTextFormat(QtCore.Qt.TextFormat.PlainText)
        self.history.setStyleSheet("QLabel { color: #7a1f16; font-size: 8pt }")
        self.history.setSizePolicy(QtWidgets.QSizePolicy.Policy.Ignored, QtWidgets.QSizePolicy.Policy.Preferred)
        central = QtWidgets.QWidget()
        lay = QtWidgets.QVBoxLayout(central)
        lay.addWidget(self.warnings)
        lay.addWidget(self.panel, 1)
        lay.addWidget(self.history)
        lay.addWidget(self.stats)
        self.setCentralWidget(central)
        self.resize(1400, 900)
        self.latencies_ms: deque[float] = deque(maxlen=1000)
        self.redraw_ms: deque[float] = deque(maxlen=1000)
        self._draws: deque[float] = deque(maxlen=120)
        self._fitted = False
        self._frame_shown = ""
        self._last_status = 0.0
        self._timer = QtCore.QTimer(self)
        self._timer.setInterval(max(1, int(1000 / fps)))
        self._timer.timeout.connect(self.refresh)
        self._timer.start()

    def refresh(self) -> LiveData | None:
        """Pull the tap's newest data and draw it; returns what was drawn (None: nothing yet)."""
        t0 = time.perf_counter()
        v = self.tap.view()
        if not v.frames:
            return None
        # half a second of tracked frames (a new calibration blanks those held before)
        if not self._fitted and np.isfinite(v.positions[:, :, 0]).any(axis=1).sum() > self.tap.rate_hz * 0.5:
            self.panel.mid.fit(v.positions)
            self.panel.coronal.fit(v.positions)
            self._fitted = True
        if self.tap.frame_name != self._frame_shown:
            self._frame_shown = self.tap.frame_name
            self.panel.set_frame(self._frame_shown, self.tap.frame_anatomical)
        self.panel.set_held(v.held)
        self.panel.show_frames(v.times, v.positions, self.tap.rate_hz)
        self.panel.audio.show_envelope(v.audio_lo, v.audio_hi, v.audio_column_s, v.audio_at_s,
                                       self.panel.series.window_s, v.peak_dbfs, v.clipping,
                                       float(v.times[-1]))  # fmt: skip
        now = time.monotonic()
        self._draws.append(now)
        if now - self._last_status >= TEXT_PERIOD_S:
            self._last_status = now
            self._show_text(v)
        self.panel.repaint()
        done_ns = time.monotonic_ns()
        self.redraw_ms.append((time.perf_counter() - t0) * 1e3)
        self.latencies_ms.append((done_ns - v.newest_host_ns) / 1e6)
        return v

    def _show_text(self, v: LiveData) -> None:
        """The status table, the banners and the counters line: text an operator reads,
        not motion, so at :data:`TEXT_PERIOD_S` rather than every frame."""
        if self.monitor is not None:
            snap = self.monitor.snapshot()
            self.panel.status.set_rows(status_from_snapshot(snap))
            active = [w.message for w in snap.active]
            self.warnings.setText("  |  ".join(active))
            self.warnings.setVisible(bool(active))
            recent = self.monitor.warnings()[-HISTORY:][::-1]
            self.history.setText("  ·  ".join(f"{w.time_s:.1f} s {'cleared: ' if w.cleared else ''}{w.message}"
                                               for w in recent))  # fmt: skip
        fps = (len(self._draws) - 1) / (self._draws[-1] - self._draws[0]) if len(self._draws) > 1 else 0.0
        sync = ("no sync pulse yet" if v.pulse_age_s is None else
                f"sync pulse {v.pulse_age_s:.1f} s ago" + (" (LOST)" if v.pulse_age_s > 2.0 else ""))  # fmt: skip
        self.stats.setText(f"{v.frames} frames  {fps:.0f} fps  missing {v.missing} frames  "
                           f"viewer dropped {v.dropped} frames  {sync}  |  {self.tap.frame_note}")  # fmt: skip

    def show_calibration(self, view: Any) -> None:
        """Draw in a session's calibration frame, with its palate
        (a :class:`~emacap.viewer.session_calibration.ViewCalibration`)."""
        if view.calibration is not None:
            self.tap.use_calibration(view.calibration, self.sensor_layout)
            self._fitted = False  # the new frame has its own extent
        self.panel.mid.set_palate(view.palate)

    def closeEvent(self, event: Any) -> None:  # noqa: N802 - Qt's name
        self._timer.stop()
        super().closeEvent(event)


class DeviceFeed:
    """Reads a device (and the audio it brings) on background threads into taps.

    ``device`` is open (:func:`emacap.devices.registry.open_device`); ``audio``
    anything with ``start()``, ``read(timeout)`` and ``stop()`` (see
    :func:`emacap.acquisition.device_audio.device_audio`) or None. ``error`` holds
    what stopped a reader, if anything did.
    """

    def __init__(self, device: Any, audio: Any, taps: Sequence[Tap]) -> None:
        self.device, self.audio, self.taps = device, audio, list(taps)
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._pump, name="view-frames", daemon=True,
                                          args=(device.read, "put_frames", lambda: device.ended))]
        if audio is not None:
            self._threads.append(threading.Thread(target=self._pump, name="view-audio", daemon=True,
                                                  args=(audio.read, "put_audio", lambda: False)))

    def start(self) -> DeviceFeed:
        if self.audio is not None:
            self.audio.start()
        for t in self._threads:
            t.start()
        return self

    def _pump(self, read: Callable[[float], Any], put: str, until: Callable[[], bool]) -> None:
        try:
            while not self._stop.is_set() and not until():
                block = read(0.1)
                if block is not None:
                    for tap in self.taps:
                        getattr(tap, put)(block)
        except EmaError as e:
            self.error = e

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2.0)
        if self.audio is not None:
            self.audio.stop()
