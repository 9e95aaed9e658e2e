"""Two more rows of the replay view: one sensor's tangential speed over the traces'
window, and the whole trial in one strip to seek and zoom in.

The speed is :func:`emacap.kinematics.speed` (the 3-D speed, mm/s, from the
difference over :data:`SPEED_SPAN_S`, as ``emacap info`` takes it), computed for
the visible window only. The overview is a min/max envelope of the whole trial's
audio (or of one sensor coordinate when there is no audio), computed once per
trial at no more than :data:`OVERVIEW_COLUMNS` columns; a region on it is the
traces' window: drag it to pan, drag its edges to zoom, click anywhere to move
the cursor there.
"""

from __future__ import annotations

import numpy as np
import pyqtgraph as pg
from PySide6 import QtCore, QtGui, QtWidgets

from ..kinematics import span_frames, speed
from .decimate import decimate_line, envelope
from .rows import TimeRow
from .widgets import PANEL_BRUSH, fixed_units

__all__ = ["SpeedView", "OverviewStrip", "SPEED_SPAN_S", "OVERVIEW_COLUMNS", "window_speed",
           "audio_overview", "trace_overview"]

#: The speed's difference span (s): 20 ms, long enough that sensor noise does not
#: swamp it at 1250 Hz, short enough for a 100 ms gesture.
SPEED_SPAN_S = 0.02
#: The overview is drawn from at most this many min/max columns.
OVERVIEW_COLUMNS = 2000
#: The zoom's limits: the shortest and longest window the traces show (s).
ZOOM_S = (0.2, 20.0)
SPEED_COLOR = "#8e44ad"


def window_speed(positions: np.ndarray, channel: int, rate_hz: float, lo: int, hi: int,
                 ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Speed (mm/s) of ``channel`` over frames ``lo`` to ``hi`` (exclusive) of
    ``positions`` ((n, n_ch, 3) mm) and its times (s of frame 0), each the centre of
    its difference span (frames outside the trial are not used: the ends are short)."""
    span = span_frames(rate_hz, SPEED_SPAN_S)
    a = max(0, lo - span // 2)
    b = min(len(positions), hi + span - span // 2)
    v = speed(positions[a:b, channel], rate_hz, span)
    return (a + np.arange(len(v)) + span / 2) / rate_hz, v


class SpeedView(TimeRow):
    """The tangential speed of one sensor (mm/s) over the traces' window."""

    def __init__(self) -> None:
        super().__init__()
        # no time axis nor time grid of its own: the waveform's above is this one's, and
        # ticks made anew at every step would cost a step more than the speed itself
        self.plot.hideAxis("bottom")
        fixed_units(self.plot, "left", "", "mm/s")  # the caption names it: a low row
        small = QtGui.QFont()
        small.setPointSize(8)
        self.plot.getAxis("left").label.setFont(small)
        self.plot.showGrid(x=False, y=True, alpha=0.2)
        self.curve = pg.PlotDataItem(pen=pg.mkPen(SPEED_COLOR, width=1), connect="finite", antialias=False)
        self.plot.addItem(self.curve)
        self.label = pg.TextItem("", color=SPEED_COLOR, anchor=(1, 0), fill=pg.mkBrush(PANEL_BRUSH))
        self.label.setParentItem(self.plot.getViewBox())
        self.now_line = pg.InfiniteLine(angle=90, pen=pg.mkPen("#888888", style=QtCore.Qt.PenStyle.DashLine))
        self.plot.addItem(self.now_line)
        self.channel: int | None = None
        self._top = 0.0
        self.plot.getViewBox().sigResized.connect(self._place_label)

    def set_sensor(self, channel: int | None, name: str, why: str | None = None) -> None:
        """Whose speed to draw (0-based channel, None for none); ``why`` says in words
        what is missing (a layout without TT, a trial of one frame)."""
        self.channel = channel
        self._top = 0.0
        self.curve.setData([], [])
        self.label.setText(f"{name} tangential speed" if channel is not None else "")
        self._place_label()
        self.say(why)

    def _place_label(self) -> None:
        self.label.setPos(self.plot.getViewBox().width() - 4, 2)

    def show_window(self, positions: np.ndarray, rate_hz: float, lo: int, hi: int,
                    view: tuple[float, float], now_s: float) -> None:  # fmt: skip
        """The speed over frames ``lo`` to ``hi`` (exclusive), the plot showing ``view``."""
        if self.channel is not None and len(positions) > 1:
            t, v = window_speed(positions, self.channel, rate_hz, lo, hi)
            self.curve.setData(t, v)
            peak = float(np.nanmax(v)) if len(v) and np.isfinite(v).any() else 0.0
            if peak > self._top:  # the scale only grows within a trial: no re-ticking per step
                self._top = 50.0 * np.ceil(1.1 * peak / 50.0)
                self.plot.setYRange(0, self._top, padding=0)
        self.now_line.setPos(now_s)
        self.plot.setXRange(*view, padding=0)


class OverviewStrip(TimeRow):
    """The whole trial in one strip, with the traces' window as a region on it.

    Signals: ``seek(t_s)`` when clicked at ``t_s``; ``zoomed(start_s, end_s)``
    while the region is dragged (its end is the cursor, its width the window).
    """

    seek = QtCore.Signal(float)
    zoomed = QtCore.Signal(float, float)

    def __init__(self) -> None:
        super().__init__()
        self.plot.getAxis("left").setTicks([[]])
        fixed_units(self.plot, "bottom", "trial", "s")
        self.trace = pg.PlotCurveItem(pen=pg.mkPen("#555555", width=1))
        # the strip's range is the trial's: the trace is drawn once into a pixmap, not at
        # every step that moves the region and the cursor over it
        self.trace.setCacheMode(QtWidgets.QGraphicsItem.CacheMode.DeviceCoordinateCache)
        self.plot.addItem(self.trace)
        self.region = pg.LinearRegionItem(brush=pg.mkBrush(80, 130, 220, 60))
        self.region.setZValue(10)
        self.plot.addItem(self.region)
        self.now_line = pg.InfiniteLine(angle=90, pen=pg.mkPen("#c0392b", width=1))
        self.plot.addItem(self.now_line)
        self.duration_s = 0.0
        self.what = ""  #: what the strip draws (``audio envelope``, ``TT z``)
        self._quiet = False  # the window moves the region: no zoomed signal back
        self.region.sigRegionChanged.connect(self._region_moved)
        self.plot.scene().sigMouseClicked.connect(self._clicked)

    def set_trace(self, t: np.ndarray, y: np.ndarray, duration_s: float, what: str) -> None:
        """The whole trial (``duration_s``) as a line at ``t`` (s), named ``what``."""
        self.duration_s = duration_s
        self.what = what
        if len(t):
            self.trace.setData(t, y, connect="finite")
        else:
            self.trace.setData([], [])
        self.plot.setXRange(0, max(duration_s, 1e-3), padding=0.01)
        self.region.setBounds((0, max(duration_s, 1e-3)))
        self.say(None if len(t) else f"{what}: nothing to draw")

    def show_window(self, view: tuple[float, float], now_s: float) -> None:
        """Place the region on the traces' window and the cursor at ``now_s``."""
        self._quiet = True
        self.region.setRegion((max(0.0, view[0]), view[1]))
        self._quiet = False
        self.now_line.setPos(now_s)

    def _region_moved(self) -> None:
        if not self._quiet:
            a, b = self.region.getRegion()
            self.zoomed.emit(float(a), float(b))

    def _clicked(self, event: object) -> None:
        pos = event.scenePos()  # type: ignore[attr-defined]
        vb = self.plot.getViewBox()
        if vb.sceneBoundingRect().contains(pos):
            self.seek.emit(float(vb.mapSceneToView(pos).x()))


def audio_overview(speech: np.ndarray, at_first: float, samples_per_s: float
                   ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The whole speech channel as a line through :data:`OVERVIEW_COLUMNS` min/max
    columns (each column's low, then its high), at s of the traces' axis (sample
    ``at_first`` is frame 0, ``samples_per_s`` the audio samples per s of frames)."""
    if not len(speech):
        return np.zeros(0), np.zeros(0)
    centre, lo, hi = envelope(speech, OVERVIEW_COLUMNS)
    return np.repeat((centre - at_first) / samples_per_s, 2), np.column_stack([lo, hi]).ravel()


def trace_overview(times: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A sensor coordinate over the whole trial cut to min/max pairs (NaN where lost)."""
    return decimate_line(times, np.asarray(values, np.float64), 2 * OVERVIEW_COLUMNS)
