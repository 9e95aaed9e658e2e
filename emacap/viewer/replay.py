"""The replay window: page through the trials of a file or session, scrub through time.

Keys: Left/Right one frame (with Shift 100 ms), Home/End, Page Up/Page Down the
previous/next trial, Space plays the audio from the cursor when there is an
output device. The window shows each trial's prompt, status, sync and QA
summary, the frame it is drawn in, and why a session is read-only. A session's
trials are all drawn in the frame of its calibration trials, with the palate
traced in its palate trial (:mod:`.session_calibration`).

Under the panel's waveform: the window's spectrogram in dBFS
(:mod:`.spectrogram`), the recording's word and phone labels
(:mod:`.annotations`), one sensor's tangential speed, and the whole trial in a
strip with the traces' window on it, to click and drag (:mod:`.tracks`). Each
is computed for the visible window only, and says in words what it lacks (no
audio, no labels, no tongue tip, one frame).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from PySide6 import QtCore, QtGui, QtWidgets

from ..errors import EmaError
from ..model import Recording, SensorLayout
from .annotations import LabelTrack
from .headframe import ViewFrame
from .qtapp import KeyBindings
from .scene import SensorGroups, speech_channel, status_from_qa
from .session_calibration import view_calibration
from .sources import Source, Trial, for_viewing
from .spectrogram import SpectrogramView
from .tracks import ZOOM_S, OverviewStrip, SpeedView, audio_overview, trace_overview
from .widgets import ArticulationPanel

__all__ = ["ReplayWindow", "default_series", "parse_series", "output_device", "speed_sensor"]

#: Time series drawn when the user names none: the tongue and lip heights.
DEFAULT_SERIES = ("TT:z", "TB:z", "TD:z", "UL:z", "LL:z")
#: The views' range is fitted to every frame of a trial up to this many frames, and
#: to every k-th frame of a longer one (the fit's float64 copies stay bounded).
FIT_FRAMES = 200_000


def default_series(groups: SensorGroups) -> list[tuple[int, int]]:
    """z of the tongue and lip sensors the layout has; else z of the first three drawn."""
    chans = list(groups.tongue) + [c for c in groups.lips if groups.labels[c].upper() in ("UL", "LL")]
    if not chans:
        chans = [c for c in groups.drawn if c not in groups.references][:3]
    return [(c, 2) for c in chans]


def parse_series(text: str, groups: SensorGroups, layout: Any) -> list[tuple[int, int]]:
    """``NAME:AXIS,...`` (``TT:z,LL:x``; a bare name means z) as (channel, axis) pairs.

    Raises UsageError naming ``series`` for an unknown sensor or axis.
    """
    from ..errors import UsageError

    out = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        name, _, axis = part.partition(":")
        axis = (axis or "z").strip().lower()
        if axis not in ("x", "y", "z"):
            raise UsageError(f"series: axis {axis!r} of {part!r} is not x, y or z")
        try:
            out.append((layout.parse_channel(name), "xyz".index(axis)))
        except UsageError as e:
            raise UsageError(f"series: {e}") from None
    return out


def speed_sensor(layout: SensorLayout, groups: SensorGroups, series: list[tuple[int, int]],
                 name: str | None = None) -> tuple[int | None, str | None]:  # fmt: skip
    """The channel whose speed is drawn: ``name`` when given and in the layout, else the
    tongue tip (TT or an alias), else the first series' sensor, else the first drawn;
    and what is missing, in words (None when nothing is)."""
    names = [groups.labels[c] for c in groups.drawn]
    if name is not None and name in names:
        return groups.drawn[names.index(name)], None
    tip = next((i for i, c in enumerate(layout.channels) if c.canonical == "TT"), None)
    if tip is not None:
        return tip, None
    others = [c for c, _ in series] + [c for c in groups.drawn if c not in groups.references]
    if not others:
        return None, "no sensor to take the speed of"
    return others[0], f"no tongue tip (TT) in this layout: the speed of {groups.labels[others[0]]}"


def audio_positions(rec: Recording) -> np.ndarray:
    """(n_frames,) float64: the audio sample position of each frame.

    Through the trial's sync model (``rec.info.sync``) when it has one; otherwise
    frame 0 at audio sample 0 at the nominal rates, as a file without sync implies.
    """
    from ..sync.result import SyncResult

    result = SyncResult.from_recording(rec)
    if result is not None:
        return np.asarray(result.model.position(rec.frames.seq), np.float64)
    assert rec.audio_rate_hz is not None
    return np.arange(rec.frames.n_frames) * (rec.audio_rate_hz / rec.rate_hz)


def output_device() -> str | None:
    """The name of the default audio output device, or None when there is none (or no
    PortAudio)."""
    try:
        import sounddevice as sd

        return str(sd.query_devices(kind="output")["name"])
    except Exception:  # noqa: BLE001 - no PortAudio, no device, a broken host API: no playback
        return None


class ReplayWindow(QtWidgets.QMainWindow):
    """A trial list, the articulation panel and a time slider over one :class:`Source`."""

    def __init__(self, source: Source, *, calibration: Any = None, palate: np.ndarray | None = None,
                 series: str | None = None, speed: str | None = None) -> None:  # fmt: skip
        super().__init__()
        self.source = source
        self.series_text = series
        self.speed_name = speed  #: the sensor whose speed is drawn (None: the tongue tip)
        self.setWindowTitle(f"emacap view: {source.path.name}")
        self.panel = ArticulationPanel()
        self.spectrogram = SpectrogramView()
        self.labels = LabelTrack()
        self.speed = SpeedView()
        self.overview = OverviewStrip()
        self.overview.seek.connect(self.set_time)
        self.overview.zoomed.connect(self.zoom)
        self.speed_choice = QtWidgets.QComboBox()
        self.speed_choice.setToolTip("the sensor whose tangential speed is drawn")
        self.speed_choice.currentTextChanged.connect(self._speed_chosen)
        #: A session's calibration and palate (None for a file): every trial in one frame.
        self.session_calibration = view_calibration(source.path, calibration) if source.session else None
        if self.session_calibration is not None:
            calibration = self.session_calibration.calibration
            if palate is None:
                palate = self.session_calibration.palate
        self.calibration = calibration
        self.panel.mid.set_palate(palate)
        self.trial_list = QtWidgets.QListWidget()
        for t in source.trials:
            self.trial_list.addItem(t.summary())
        self.trial_list.currentRowChanged.connect(self.open_trial)
        self.banner = QtWidgets.QLabel(source.read_only or "")
        self.banner.setStyleSheet("QLabel { background: #ffe08a; padding: 3px; font-weight: bold }")
        self.banner.setVisible(bool(source.read_only))
        self.banner.setWordWrap(True)
        self.details = QtWidgets.QLabel()
        self.details.setWordWrap(True)
        self.details.setAlignment(QtCore.Qt.AlignmentFlag.AlignTop)
        self.prompt = QtWidgets.QLabel()
        self.prompt.setTextFormat(QtCore.Qt.TextFormat.PlainText)  # a prompt is text, never markup
        self.prompt.setWordWrap(True)
        font = self.prompt.font()
        font.setPointSize(14)
        self.prompt.setFont(font)
        self.slider = QtWidgets.QSlider(QtCore.Qt.Orientation.Horizontal)
        self.slider.valueChanged.connect(self._slider_moved)
        self.clock = QtWidgets.QLabel("0.000 s")
        self.play_button = QtWidgets.QPushButton("Play")
        self.audio_device = output_device()
        self.play_button.setEnabled(self.audio_device is not None)
        self.play_button.setToolTip(self.audio_device or "no audio output device: playback off")
        self.play_button.clicked.connect(self.toggle_play)

        side = QtWidgets.QWidget()
        sl = QtWidgets.QVBoxLayout(side)
        sl.addWidget(self.banner)
        sl.addWidget(QtWidgets.QLabel("trials"))
        sl.addWidget(self.trial_list, 2)
        sl.addWidget(self.details, 1)
        side.setMaximumWidth(320)
        centre = QtWidgets.QWidget()
        cl = QtWidgets.QVBoxLayout(centre)
        cl.setContentsMargins(0, 0, 0, 0)
        cl.addWidget(self.prompt)
        cl.addWidget(self.panel, 1)
        rows = QtWidgets.QVBoxLayout()
        rows.setContentsMargins(2, 0, 2, 0)  # the panel's margins: one time, one x
        # their heights at most (px), and at least: a small window keeps the panel's minimum
        for widget, (least, most) in ((self.spectrogram, (44, 96)), (self.labels, (30, 42)),
                                      (self.speed, (40, 80)), (self.overview, (36, 50))):  # fmt: skip
            widget.setMinimumHeight(least)
            widget.setMaximumHeight(most)
            rows.addWidget(widget)
        cl.addLayout(rows)
        bar = QtWidgets.QHBoxLayout()
        bar.addWidget(QtWidgets.QLabel("speed of"))
        bar.addWidget(self.speed_choice)
        bar.addWidget(self.play_button)
        bar.addWidget(self.slider, 1)
        bar.addWidget(self.clock)
        cl.addLayout(bar)
        split = QtWidgets.QSplitter()
        split.addWidget(side)
        split.addWidget(centre)
        split.setStretchFactor(1, 1)
        self.setCentralWidget(split)
        self.resize(1400, 900)

        self.rec: Recording | None = None
        self.frame: ViewFrame | None = None  #: the shown trial's frame and held head poses
        self._held: str | None = None
        self._sensors: tuple[SensorGroups, list[tuple[int, int]]] | None = None
        self.error: EmaError | None = None
        self.times = np.zeros(0)
        self.speech = np.zeros(0, np.float32)
        self.index = 0
        self._stream: Any = None
        self._play_t0 = 0.0
        self._play_from = 0.0
        self._timer = QtCore.QTimer(self)
        self._timer.setInterval(16)  # ~60 fps while playing
        self._timer.timeout.connect(self._tick)
        key, none, shift = QtCore.Qt.Key, QtCore.Qt.KeyboardModifier.NoModifier, QtCore.Qt.KeyboardModifier.ShiftModifier
        self.keys = KeyBindings(self, {
            (key.Key_PageDown, none): lambda: self.step_trial(1),
            (key.Key_PageUp, none): lambda: self.step_trial(-1),
            (key.Key_Right, none): lambda: self.step_frames(1),
            (key.Key_Left, none): lambda: self.step_frames(-1),
            (key.Key_Right, shift): lambda: self.step_seconds(0.1),
            (key.Key_Left, shift): lambda: self.step_seconds(-0.1),
            (key.Key_Home, none): lambda: self.set_index(0),
            (key.Key_End, none): lambda: self.set_index(len(self.times) - 1),
            (key.Key_Space, none): self.toggle_play,
        })  # fmt: skip
        self.keys.attach(self.trial_list, self.slider, self.play_button, self.speed_choice)
        if source.trials:
            self.trial_list.setCurrentRow(0)

    # --- trials -----------------------------------------------------------
    def open_trial(self, row: int) -> None:
        """Load trial ``row`` of the list (0-based) and show its first frame.

        A trial that cannot be read or shown leaves :attr:`error` set and says
        why in the details panel (this runs from Qt's event loop, where an
        exception would only be printed).
        """
        if not 0 <= row < len(self.source.trials):
            return
        self.stop()
        self.error = None
        # the shown trial is let go before the next is read: a session of long trials
        # never holds two
        self.rec, self.frame, self.speech = None, None, np.zeros(0, np.float32)
        try:
            self._open(self.source.trials[row])
        except EmaError as e:
            self.error = e
            self.rec = None
            self.details.setText(f"<b>{self.source.trials[row].name}</b><br>cannot show it: {e}")

    def _open(self, trial: Trial) -> None:
        viewed = for_viewing(trial.load(), self.calibration)
        rec, frame_note, report = viewed.recording, viewed.note, viewed.qa
        trial.frame_note = frame_note
        self.rec, self.frame = rec, viewed.frame
        groups = SensorGroups.of(rec.layout)
        series = (parse_series(self.series_text, groups, rec.layout) if self.series_text
                  else default_series(groups))  # fmt: skip
        if (groups, series) != self._sensors:  # a session's trials share them: not built again
            self.panel.set_sensors(groups, series)
            self._sensors = (groups, series)
        self.panel.set_frame(viewed.frame.name, viewed.frame.anatomical)
        self.times = np.arange(rec.frames.n_frames) / rec.rate_hz
        extent = rec.frames.positions[:: max(1, len(rec.frames) // FIT_FRAMES)]
        self.panel.mid.fit(extent)  # the view's range from at most 2 x FIT_FRAMES frames
        self.panel.coronal.fit(extent)
        if rec.audio is not None and rec.audio_rate_hz:
            audio = rec.audio.reshape(len(rec.audio), -1)
            self.speech = audio[:, speech_channel(audio.shape[1], rec.info.sync_channel)]
            self.audio_at = audio_positions(rec)
        else:
            self.audio_at = np.zeros(0)
        self.panel.audio.plot.setTitle(None if self.speech.size else "no audio in this trial")
        self._show_extras(rec, groups, series)
        self.panel.status.set_rows(status_from_qa(report))
        self.prompt.setText(trial.prompt or rec.info.text or "")
        ch = rec.info.sync_channel
        sync = trial.sync or ("none" if ch is None else f"pulses on audio channel {ch + 1}, not fitted")
        lines = [f"<b>{trial.name}</b>", f"status: {trial.status or 'file'}", f"sync: {sync}",
                 f"QA: {trial.qa or report.status}", frame_note,
                 f"{rec.frames.n_frames} frames at {rec.rate_hz:g} Hz ({rec.duration_s:.2f} s)"]  # fmt: skip
        lines += [f"note: {n}" for n in trial.notes]
        if self.session_calibration is not None:
            lines += list(self.session_calibration.notes)
        self.details.setText("<br>".join(lines))
        self.slider.blockSignals(True)
        self.slider.setRange(0, max(0, rec.frames.n_frames - 1))
        self.slider.blockSignals(False)
        self.set_index(0)

    def _show_extras(self, rec: Recording, groups: SensorGroups, series: list[tuple[int, int]]) -> None:
        """The spectrogram, labels, speed and overview of a trial just opened."""
        self.spectrogram.set_audio(self.speech if self.speech.size else None, rec.audio_rate_hz,
                                   "no audio in this trial: no spectrogram")  # fmt: skip
        self.labels.set_labels(rec.info)
        names = [groups.labels[c] for c in groups.drawn]
        if names != [self.speed_choice.itemText(i) for i in range(self.speed_choice.count())]:
            self.speed_choice.blockSignals(True)
            self.speed_choice.clear()
            self.speed_choice.addItems(names)
            self.speed_choice.blockSignals(False)
        self._set_speed(rec, groups, series)
        n = len(self.times)
        if self.speech.size:
            at = self.audio_at
            per_s = (at[-1] - at[0]) / (self.times[-1] - self.times[0]) if n > 1 else rec.audio_rate_hz
            t, y = audio_overview(self.speech, float(at[0]), float(per_s or 1.0))
            what, lacks = "audio envelope", None
        elif series:
            ch, ax = series[0]
            t, y = trace_overview(self.times, rec.frames.positions[:, ch, ax])
            what = f"{groups.labels[ch]} {'xyz'[ax]}"
            lacks = f"no audio: {what} shown"
        else:
            t = y = np.zeros(0)
            what, lacks = "trial", "no audio and no sensor to show"
        self.overview.set_trace(t, y, n / rec.rate_hz, what)
        self.overview.say(lacks)

    def _set_speed(self, rec: Recording, groups: SensorGroups, series: list[tuple[int, int]]) -> None:
        """Draw the speed of :attr:`speed_name` (else the tongue tip, :func:`speed_sensor`)."""
        channel, why = speed_sensor(rec.layout, groups, series, self.speed_name)
        if rec.frames.n_frames < 2:
            why = "one frame in this trial: no speed (it takes two)"
        name = "" if channel is None else groups.labels[channel]
        self.speed_choice.blockSignals(True)
        self.speed_choice.setCurrentText(name)
        self.speed_choice.blockSignals(False)
        self.speed.set_sensor(channel, name, why)

    def _speed_chosen(self, name: str) -> None:
        """The operator chose whose speed to draw: that sensor's, in this and later trials."""
        if self.rec is None or not name or self._sensors is None:
            return
        self.speed_name = name
        self._set_speed(self.rec, *self._sensors)
        self.set_index(self.index)

    def zoom(self, start_s: float, end_s: float) -> None:
        """Show the window ``start_s`` to ``end_s`` (s): its width (within
        :data:`~.tracks.ZOOM_S`) the traces' window, its end the cursor."""
        self.panel.series.window_s = float(np.clip(end_s - start_s, *ZOOM_S))
        self.set_time(end_s)

    def step_trial(self, delta: int) -> None:
        row = self.trial_list.currentRow() + delta
        if 0 <= row < self.trial_list.count():
            self.trial_list.setCurrentRow(row)

    # --- time -------------------------------------------------------------
    def set_index(self, index: int) -> None:
        """Show frame ``index`` (0-based, clipped to the trial)."""
        if self.rec is None or not len(self.times):
            return
        self.index = int(np.clip(index, 0, len(self.times) - 1))
        rate = self.rec.rate_hz
        lo = max(0, self.index + 1 - int(round(self.panel.series.window_s * rate)))
        pos = self.rec.frames.positions
        self.panel.show_frames(self.times[lo : self.index + 1], pos[lo : self.index + 1], rate)
        held = None if self.frame is None else self.frame.held_note(self.index)
        if held != self._held:  # the note is laid out again only when it changes
            self.panel.set_held(held)
            self._held = held
        now, window_s = float(self.times[self.index]), self.panel.series.window_s
        view = (now - window_s, now)
        if self.speech.size and self.rec.audio_rate_hz:
            arate = self.rec.audio_rate_hz
            # the audio heard at this frame, through the trial's sync model, drawn on the
            # frames' time axis
            at = float(self.audio_at[self.index])
            end = int(np.clip(round(at) + 1, 0, len(self.speech)))
            start = max(0, end - int(round(window_s * arate)))
            end_s = now + (end - at) / arate
            self.panel.audio.show_audio(self.speech[start:end], arate, end_s, window_s)
            self.spectrogram.show_window(start, end, at, now, arate, view)
        else:  # no waveform (never the last trial's), on the traces' time axis
            self.panel.audio.show_audio(self.speech, 1.0, now, window_s)
        self.labels.show_window(view)
        self.speed.show_window(pos, rate, lo, self.index + 1, view, now)
        self.overview.show_window(view, now)
        self.clock.setText(f"{now:.3f} s")
        if self.slider.value() != self.index:
            self.slider.blockSignals(True)
            self.slider.setValue(self.index)
            self.slider.blockSignals(False)

    def set_time(self, t_s: float) -> None:
        """Show the frame nearest ``t_s`` (s from the trial's first frame)."""
        if self.rec is not None:
            self.set_index(int(round(t_s * self.rec.rate_hz)))

    def step_frames(self, delta: int) -> None:
        self.set_index(self.index + delta)

    def step_seconds(self, delta_s: float) -> None:
        if self.rec is not None:
            self.step_frames(int(round(delta_s * self.rec.rate_hz)))

    def _slider_moved(self, value: int) -> None:
        self.set_index(value)

    # --- playback ---------------------------------------------------------
    def toggle_play(self) -> None:
        if self._stream is not None:
            self.stop()
            return
        if self.audio_device is None or self.rec is None or not self.speech.size or not self.rec.audio_rate_hz:
            return
        import sounddevice as sd

        arate = self.rec.audio_rate_hz
        self._play_from = float(self.times[self.index])
        start = int(np.clip(round(self.audio_at[self.index]), 0, len(self.speech)))
        sd.play(np.ascontiguousarray(self.speech[start:]), arate)
        self._stream = sd
        self._play_t0 = time.monotonic()
        self._timer.start()
        self.play_button.setText("Stop")

    def stop(self) -> None:
        if self._stream is not None:
            self._stream.stop()
            self._stream = None
        self._timer.stop()
        self.play_button.setText("Play")

    def _tick(self) -> None:
        t = self._play_from + time.monotonic() - self._play_t0
        self.set_time(t)
        if self.index >= len(self.times) - 1:
            self.stop()

    def closeEvent(self, event: QtGui.QCloseEvent) -> None:  # noqa: N802 - Qt's name
        self.stop()
        super().closeEvent(event)

