"""pyqtgraph views of articulator positions, audio and sensor status (data in, pixels out).

Every view takes numbers through one ``show``/``set_*`` call and does no I/O,
so replay (:mod:`emacap.viewer.replay`) and the live view feed the same
widgets. Positions are mm in the head or occlusal frame (x anterior, y left,
z up); times are s.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pyqtgraph as pg
from PySide6 import QtCore, QtGui, QtWidgets

from .decimate import envelope
from .scene import (
    CLIP_DBFS,
    SensorGroups,
    StatusRow,
    contour,
    level_dbfs,
    palate_warning,
    place_labels,
)

__all__ = [
    "MidsagittalView",
    "CoronalView",
    "TimeSeriesView",
    "AudioView",
    "StatusTable",
    "ArticulationPanel",
]

SENSOR_COLOR = "#1f4e9c"
REFERENCE_COLOR = "#7f7f7f"
TONGUE_COLOR = "#c0392b"
LIP_COLOR = "#d35400"
JAW_COLOR = "#2e8b57"
PALATE_COLOR = "#555555"
WARNING_COLOR = "#c0392b"
#: Behind the legend and the notes on a view: what is under them stays faintly visible.
PANEL_BRUSH = (255, 255, 255, 225)
LEVEL_COLORS = {"ok": "#c8f0c8", "warn": "#ffe08a", "fail": "#ff9c9c"}
#: Labels move with their dots until one has moved this far (px); then they are placed anew.
LABEL_SLACK_PX = 2.0
#: The traces' and the waveform's left axes (px): equal, so that one time is one x on both.
TIME_AXIS_PX = 56
#: The level meter's column right of the waveform (px); the traces keep the same margin.
METER_COLUMN_PX = 84
#: Traces and waveforms are drawn without antialiasing and 1 px wide: antialiased, and
#: 1.5 px wide (Qt's slow wide-line path), a live frame cost 92 -> 52 -> 33 ms of CPU
#: (bench_viewer's live frames, docs/viewer.md).
TRACE_ANTIALIAS = False
TRACE_WIDTH_PX = 1
#: Audio waveforms are drawn from at most this many min/max columns.
AUDIO_COLUMNS = 1500


def fixed_units(plot: pg.PlotItem | pg.PlotWidget, side: str, text: str, units: str) -> None:
    """Label axis ``side`` "``text`` (``units``)", in those units at any range: pyqtgraph
    would otherwise rescale to SI prefixes ("time (ks)" after 20 minutes, "kmm")."""
    plot.setLabel(side, text, units=units)
    plot.getAxis(side).enableAutoSIPrefix(False)


def last_seen(positions: np.ndarray) -> np.ndarray:
    """(n_ch, 3) mm: for each sensor untracked in the last of ``positions`` ((k, n_ch, 3))
    but tracked earlier in it, its last tracked position; NaN for the others."""
    seen = np.isfinite(positions[..., 0])
    out = np.full(positions.shape[1:], np.nan, np.float64)
    gone = ~seen[-1] & seen.any(axis=0)
    if gone.any():
        k = len(positions) - 1 - np.argmax(seen[::-1][:, gone], axis=0)
        out[gone] = positions[k, np.flatnonzero(gone)]
    return out


def _nan_joined(lines: Sequence[np.ndarray]) -> np.ndarray:
    """(k, 2) polylines joined by NaN rows, drawn as one item with ``connect="finite"``."""
    parts = [np.vstack([ln, [[np.nan, np.nan]]]) for ln in lines if len(ln)]
    return np.vstack(parts) if parts else np.zeros((0, 2))


class _PlaneView(pg.PlotWidget):
    """Sensors of one frame as labelled dots in one plane, with short trails."""

    def __init__(self, axes: tuple[int, int], title: str, xlabel: str, ylabel: str) -> None:
        super().__init__()
        self.axes = axes
        self.title = title
        self.setTitle(title)
        fixed_units(self, "bottom", xlabel, "mm")
        fixed_units(self, "left", ylabel, "mm")
        self.setAspectLocked(True)
        self.showGrid(x=True, y=True, alpha=0.2)
        self.trails = pg.PlotDataItem(pen=pg.mkPen("#9db4d9", width=1), connect="finite")
        self.dots = pg.ScatterPlotItem(size=11, pxMode=True)
        #: Where a sensor was last seen, while it is lost: a red cross (its label stays with it).
        self.lost = pg.ScatterPlotItem(size=13, pxMode=True, symbol="x", pen=None,
                                       brush=pg.mkBrush(WARNING_COLOR))  # fmt: skip
        self.addItem(self.trails)
        self.addItem(self.dots)
        self.addItem(self.lost)
        self.labels: list[pg.TextItem] = []
        self.channels: tuple[int, ...] = ()
        self.references: frozenset[int] = frozenset()
        self.groups: SensorGroups | None = None
        self._label_at = np.zeros((0, 2))  # the labelled points, data mm (NaN: hidden)
        #: What the picture lacks or holds back, in words, at the view's top left.
        fill = pg.mkBrush(PANEL_BRUSH)
        self.notice = pg.TextItem("", color=WARNING_COLOR, fill=fill, anchor=(0, 0))
        self.notice.setParentItem(self.getViewBox())  # in the box's pixels, not the data's
        self.notice.setPos(4, 4)
        self.notice.hide()
        self._notes: dict[str, str] = {}
        self._label_px: np.ndarray | None = None  # where the labels were placed for, scene px
        self._label_offset = np.zeros((0, 2))  # their corners from their dots then, px
        # sigTransformChanged comes with the new transform, in the paint's preparation
        # (sigRangeChanged comes before it): the labels are placed for what is drawn
        self.getViewBox().sigTransformChanged.connect(self._forget_labels)
        self.getViewBox().sigResized.connect(self._forget_labels)

    def set_groups(self, groups: SensorGroups, channels: Sequence[int]) -> None:
        """Which channels to draw (0-based) and their labels."""
        self.groups = groups
        self.channels = tuple(channels)
        self.references = frozenset(groups.references)
        for item in self.labels:
            self.removeItem(item)
        self.labels = []
        for c in self.channels:
            ref = c in self.references
            label = pg.TextItem(groups.labels[c], color=REFERENCE_COLOR if ref else SENSOR_COLOR,
                                anchor=(0, 0))  # fmt: skip
            self.addItem(label)
            self.labels.append(label)
        self._label_px = None

    def set_note(self, key: str, text: str | None) -> None:
        """Show (or with None clear) the note ``key`` on the view; the notes stand one a line."""
        if text:
            self._notes[key] = text
        else:
            self._notes.pop(key, None)
        joined = "\n".join(self._notes.values())
        if joined != self.notice.toPlainText():  # a redraw at 60 fps mostly changes nothing here
            self.notice.setText(joined)
        self.notice.setVisible(bool(self._notes))

    def set_frame(self, name: str, anatomical: bool) -> None:
        """Name the frame the positions are in (the title's second part); axes of an
        anatomical frame are called anterior, left and up, any other's only x, y, z. The
        title takes the name up to its parenthesis (``anatomical head frame``): a long
        title would widen the view's minimum and crop a small window's picture."""
        self.setTitle(f"{self.title} \u2014 {name.split(' (')[0]}")
        self.setToolTip(name)
        for side, axis in zip(("bottom", "left"), self.axes, strict=True):
            word = (", anterior", ", left", ", up")[axis] if anatomical else ""
            fixed_units(self, side, f"{'xyz'[axis]}{word}", "mm")

    def fit(self, positions: np.ndarray) -> None:
        """Fix the view to the range ``positions`` ((n, n_ch, 3) mm) covers, with a margin."""
        if not self.channels:
            return
        pts = positions[:, list(self.channels)][..., list(self.axes)].reshape(-1, 2)
        pts = pts[np.isfinite(pts).all(axis=1)]
        if not len(pts):
            return
        lo, hi = np.percentile(pts, [0.5, 99.5], axis=0)
        pad = np.maximum(5.0, 0.1 * (hi - lo))
        self.disableAutoRange()
        # one call: with the aspect locked, a y range set after the x range would win
        # and cut x to the widget's shape; together both are kept in view
        self.setRange(xRange=(lo[0] - pad[0], hi[0] + pad[0]),
                      yRange=(lo[1] - pad[1], hi[1] + pad[1]), padding=0)  # fmt: skip

    def show_frame(self, frame: np.ndarray, trail: np.ndarray, lost: np.ndarray | None = None) -> None:
        """Draw ``frame`` ((n_ch, 3) mm) and the ``trail`` ((k, n_ch, 3)) that led to it;
        ``lost`` ((n_ch, 3) mm, NaN but for the sensors lost now): where each lost sensor
        was last seen, marked with a cross."""
        a, b = self.axes
        xy = frame[list(self.channels)][:, [a, b]] if self.channels else np.zeros((0, 2))
        ok = list(map(bool, np.asarray(np.isfinite(xy).all(axis=1))))
        brushes = [pg.mkBrush(REFERENCE_COLOR if c in self.references else SENSOR_COLOR)
                   for c in self.channels]  # fmt: skip
        symbols = ["s" if c in self.references else "o" for c in self.channels]
        self.dots.setData(
            x=xy[ok, 0], y=xy[ok, 1],
            brush=[br for br, k in zip(brushes, ok, strict=True) if k],
            symbol=[s for s, k in zip(symbols, ok, strict=True) if k],
            data=[c for c, k in zip(self.channels, ok, strict=True) if k],
        )  # fmt: skip
        gone = np.full_like(xy, np.nan)
        if lost is not None and self.channels:
            gone = lost[list(self.channels)][:, [a, b]]
            gone[np.asarray(ok)] = np.nan
        seen = np.asarray(np.isfinite(gone).all(axis=1), bool)
        self.lost.setData(x=gone[seen, 0], y=gone[seen, 1])
        names = [self.groups.labels[c] for c, k in zip(self.channels, list(seen), strict=True)
                 if k] if self.groups else []  # fmt: skip
        self.set_note("lost", f"lost: {', '.join(names)} (\u00d7 where last seen)" if names else None)
        self._label_at = np.where(np.asarray(ok)[:, None], xy, gone).reshape(-1, 2)
        self._place_labels()
        lines = [trail[:, c][:, [a, b]] for c in self.channels if c not in self.references]
        joined = _nan_joined(lines)
        self.trails.setData(joined[:, 0], joined[:, 1]) if len(joined) else self.trails.setData([], [])


    def _place_labels(self) -> None:
        """Put the labels next to their dots, none on another (:func:`.scene.place_labels`);
        again whenever the range or size changes, since the places are in pixels. While
        every dot has moved less than :data:`LABEL_SLACK_PX` since, the labels move with
        their dots (the placing costs about 2 ms for 16 labels; a redraw has 16)."""
        if len(self._label_at) != len(self.labels) or not self.labels:
            return
        vb = self.getViewBox()
        view_to_scene = vb.childGroup.sceneTransform()
        at = _mapped(view_to_scene, self._label_at)
        shown = np.isfinite(at).all(axis=1)
        last = self._label_px
        if (last is not None and len(last) == len(at) and (np.isfinite(last).all(axis=1) == shown).all()
                and not (np.abs(at - last)[shown] > LABEL_SLACK_PX).any()):  # fmt: skip
            corners = at + self._label_offset
        else:
            sizes = np.array([[lab.textItem.boundingRect().width(), lab.textItem.boundingRect().height()]
                              for lab in self.labels])  # fmt: skip
            box = vb.sceneBoundingRect()
            corners = place_labels(at, sizes, bounds=(box.left(), box.top(), box.right(), box.bottom()))
            self._label_px, self._label_offset = at, corners - at
        where = _mapped(view_to_scene.inverted()[0], corners)
        for label, p, k in zip(self.labels, where, list(map(bool, shown)), strict=True):
            label.setVisible(k)
            if k:
                label.setPos(float(p[0]), float(p[1]))

    def _forget_labels(self) -> None:
        """The range or size changed: place the labels anew."""
        self._label_px = None
        self._place_labels()


def _mapped(transform: QtGui.QTransform, xy: np.ndarray) -> np.ndarray:
    """(n, 2) points through an affine Qt ``transform`` (NaN stays NaN)."""
    t = transform
    x, y = xy[:, 0], xy[:, 1]
    return np.column_stack([t.m11() * x + t.m21() * y + t.dx(), t.m12() * x + t.m22() * y + t.dy()])


class MidsagittalView(_PlaneView):
    """The x–z plane: tongue contour (TD–TB–TT spline), lips, jaw and the palate."""

    def __init__(self) -> None:
        super().__init__((0, 2), "midsagittal", "x, anterior", "z, up")
        self.palate = pg.PlotDataItem(pen=pg.mkPen(PALATE_COLOR, width=3))
        self.tongue = pg.PlotDataItem(pen=pg.mkPen(TONGUE_COLOR, width=4))
        self.lips = pg.PlotDataItem(pen=pg.mkPen(LIP_COLOR, width=3))
        self.jaw = pg.PlotDataItem(pen=pg.mkPen(JAW_COLOR, width=3))
        for item in (self.palate, self.tongue, self.lips, self.jaw):
            item.setZValue(-1)  # under the dots
            self.addItem(item)

    def set_palate(self, xz: np.ndarray | None) -> None:
        """The palate contour ((m, 2) x, z mm, occlusal frame), or ``None`` for none."""
        if xz is None or not len(xz):
            self.palate.setData([], [])
        else:
            self.palate.setData(xz[:, 0], xz[:, 1])
        self.set_note("palate", palate_warning(xz))

    def show_frame(self, frame: np.ndarray, trail: np.ndarray, lost: np.ndarray | None = None) -> None:
        super().show_frame(frame, trail, lost)
        g = self.groups
        if g is None:
            return
        for item, chans, smooth in ((self.tongue, g.tongue, True), (self.lips, g.lips, False),
                                    (self.jaw, g.jaw, False)):  # fmt: skip
            curve = contour(frame, chans, smooth=smooth) if len(chans) >= 2 else np.zeros((0, 2))
            item.setData(curve[:, 0], curve[:, 1]) if len(curve) else item.setData([], [])


class CoronalView(_PlaneView):
    """The y–z plane of the lateral sensors (BL, BR, lip corners, jaw sides)."""

    def __init__(self) -> None:
        # Seen from the front: the subject's left (+y) on the screen's right, the
        # x axis not inverted (docs/viewer.md).
        super().__init__((1, 2), "coronal", "y, left", "z, up")


class TimeSeriesView(pg.PlotWidget):
    """The chosen sensor coordinates over the last ``window_s`` seconds."""

    def __init__(self, window_s: float = 5.0) -> None:
        super().__init__()
        self.window_s = window_s
        fixed_units(self, "bottom", "time", "s")
        fixed_units(self, "left", "position", "mm")
        self.getAxis("left").setWidth(TIME_AXIS_PX)
        self.addLegend(offset=(5, 5), labelTextSize="8pt", brush=pg.mkBrush(PANEL_BRUSH),
                       pen=pg.mkPen("#b0b0b0"))  # fmt: skip
        self.showGrid(x=True, y=True, alpha=0.2)
        self.curves: list[pg.PlotDataItem] = []
        self.series: list[tuple[int, int]] = []
        self.cursor = pg.InfiniteLine(angle=90, pen=pg.mkPen("#888888", style=QtCore.Qt.PenStyle.DashLine))
        self.addItem(self.cursor)

    def set_series(self, labels: Sequence[str], series: Sequence[tuple[int, int]]) -> None:
        """``series``: (channel, axis) pairs, 0-based, axis 0/1/2 for x/y/z."""
        for c in self.curves:
            self.removeItem(c)
        self.plotItem.legend.clear()
        self.series = list(series)
        self.curves = [
            self.plot(pen=pg.mkPen(pg.intColor(i, hues=max(len(series), 1)), width=TRACE_WIDTH_PX),
                      name=f"{labels[ch]} {'xyz'[ax]}", connect="finite", antialias=TRACE_ANTIALIAS)
            for i, (ch, ax) in enumerate(self.series)
        ]  # fmt: skip

    def show_window(self, times: np.ndarray, positions: np.ndarray, now_s: float) -> None:
        """``times`` (k,) s and ``positions`` (k, n_ch, 3) mm, ending at ``now_s``."""
        for curve, (ch, ax) in zip(self.curves, self.series, strict=True):
            curve.setData(times, positions[:, ch, ax])
        self.cursor.setPos(now_s)
        self.setXRange(now_s - self.window_s, now_s, padding=0)


class AudioView(QtWidgets.QWidget):
    """The speech waveform of the last seconds, a peak level meter and a clipping warning."""

    def __init__(self) -> None:
        super().__init__()
        self.plot = pg.PlotWidget()
        fixed_units(self.plot, "bottom", "time", "s")
        self.plot.getAxis("left").setWidth(TIME_AXIS_PX)
        self.plot.setYRange(-1.0, 1.0, padding=0.02)
        self.plot.setMouseEnabled(y=False)
        self.wave = pg.PlotDataItem(pen=pg.mkPen("#333333", width=1), antialias=TRACE_ANTIALIAS)
        self.plot.addItem(self.wave)
        self.meter = QtWidgets.QProgressBar()
        self.meter.setOrientation(QtCore.Qt.Orientation.Vertical)
        self.meter.setRange(-60, 0)
        self.meter.setValue(-60)  # a new bar holds -1, nearly full on a -60..0 scale
        self.meter.setTextVisible(False)
        self.meter.setFixedWidth(18)
        self.level = QtWidgets.QLabel("< -60 dBFS")
        self.level.setMinimumWidth(self.level.fontMetrics().horizontalAdvance("< -60 dBFS") + 4)
        self.clip = QtWidgets.QLabel("")
        self.clip.setStyleSheet("QLabel { color: white; background: #c0392b; font-weight: bold; padding: 2px }")
        self.clip.hide()
        column = QtWidgets.QWidget()
        column.setFixedWidth(METER_COLUMN_PX)
        side = QtWidgets.QVBoxLayout(column)
        side.setContentsMargins(0, 0, 0, 0)
        side.addWidget(self.meter, 1, QtCore.Qt.AlignmentFlag.AlignHCenter)
        side.addWidget(self.level)
        side.addWidget(self.clip)
        lay = QtWidgets.QHBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.addWidget(self.plot, 1)
        lay.addWidget(column)
        self.peak_dbfs = float("-inf")

    def show_audio(self, samples: np.ndarray, rate_hz: float, end_s: float, window_s: float) -> None:
        """``samples`` (m,) full scale 1.0 at ``rate_hz``, ending at ``end_s``, in a
        ``window_s`` wide view; the meter shows the peak of the last 50 ms, the
        warning any clipping in the samples given."""
        n = len(samples)
        per = max(1, -(-n // AUDIO_COLUMNS))
        _, lo, hi = envelope(samples, -(-n // per)) if n else (None, np.zeros(0), np.zeros(0))
        recent = samples[-max(1, int(0.05 * rate_hz)):]
        self.show_envelope(lo, hi, per / rate_hz, end_s, window_s, level_dbfs(recent),
                           bool(n) and level_dbfs(samples) >= CLIP_DBFS)  # fmt: skip

    def show_envelope(self, lo: np.ndarray, hi: np.ndarray, column_s: float, end_s: float,
                      window_s: float, peak_dbfs: float, clipping: bool,
                      view_end_s: float | None = None) -> None:  # fmt: skip
        """A min/max envelope (columns ``column_s`` wide, the last ending at ``end_s``),
        the meter's level (dBFS) and whether to warn of clipping; the view shows the
        ``window_s`` up to ``view_end_s`` (default ``end_s``), the traces' window."""
        if len(lo):
            step = max(1, len(lo) // AUDIO_COLUMNS)
            if step > 1:  # a live window holds more columns than the screen has pixels
                k = len(lo) // step * step
                lo = lo[len(lo) - k:].reshape(-1, step).min(axis=1)
                hi = hi[len(hi) - k:].reshape(-1, step).max(axis=1)
            t = end_s - (len(lo) - np.arange(len(lo)) - 0.5) * column_s * step
            # low and high of each column in turn: one line that fills the envelope
            # and stays visible (flat) through silence
            self.wave.setData(np.repeat(t, 2), np.column_stack([lo, hi]).ravel())
        else:
            self.wave.setData([], [])
        view_end = end_s if view_end_s is None else view_end_s
        self.plot.setXRange(view_end - window_s, view_end, padding=0)
        self.peak_dbfs = peak_dbfs
        shown = peak_dbfs if np.isfinite(peak_dbfs) else -60.0
        self.meter.setValue(int(np.clip(shown, -60, 0)))
        self.level.setText(f"{peak_dbfs:.0f} dBFS" if peak_dbfs >= -60 else "< -60 dBFS")
        self.clip.setText("CLIPPING")
        self.clip.setVisible(clipping)


class StatusTable(QtWidgets.QTableWidget):
    """One row per sensor (rms, dropout %) and per reference pair (rigidity), coloured by level."""

    HEADERS = ("sensor", "role", "rms", "dropout %", "status")

    def __init__(self) -> None:
        super().__init__(0, len(self.HEADERS))
        self.setHorizontalHeaderLabels(list(self.HEADERS))
        self.verticalHeader().hide()
        self.setEditTriggers(QtWidgets.QAbstractItemView.EditTrigger.NoEditTriggers)
        # sized to the contents once per change of rows, not at every cell's change
        # (ResizeToContents measured every cell at each of them: 1.3 ms a cell live)
        self.horizontalHeader().setSectionResizeMode(QtWidgets.QHeaderView.ResizeMode.Interactive)
        self.setFont(QtGui.QFont(self.font().family(), 8))
        self.verticalHeader().setDefaultSectionSize(18)
        self.rows: list[StatusRow] = []

    def set_rows(self, rows: Sequence[StatusRow]) -> None:
        """Show ``rows``; only the cells whose text or level changed are touched."""
        old = self.rows
        self.rows = list(rows)
        resize = len(rows) != len(old) or any(r.name != o.name for r, o in zip(rows, old, strict=False))
        self.setRowCount(len(rows))
        for i, r in enumerate(rows):
            cells = (r.name, r.role, _num(r.rms, 1), _num(r.dropout_pct, 1), r.note or r.level)
            colour = QtGui.QColor(LEVEL_COLORS.get(r.level, "#ffffff"))
            for j, text in enumerate(cells):
                item = self.item(i, j)
                if item is None:
                    item = QtWidgets.QTableWidgetItem(text)
                    self.setItem(i, j, item)
                elif item.text() != text:
                    item.setText(text)
                    resize |= j == 4  # a longer note
                if item.background().color() != colour:
                    item.setBackground(colour)
        if resize:
            self.resizeColumnsToContents()


def _num(v: float, digits: int) -> str:
    return f"{v:.{digits}f}" if np.isfinite(v) else ""


class ArticulationPanel(QtWidgets.QWidget):
    """The midsagittal and coronal views, the time series, the audio and the status table."""

    def __init__(self, trail_s: float = 0.3, window_s: float = 5.0) -> None:
        super().__init__()
        self.trail_s = trail_s
        self.mid = MidsagittalView()
        self.coronal = CoronalView()
        self.series = TimeSeriesView(window_s)
        self.audio = AudioView()
        self.status = StatusTable()
        grid = QtWidgets.QGridLayout(self)
        grid.setContentsMargins(2, 2, 2, 2)
        grid.addWidget(self.mid, 0, 0, 2, 1)
        grid.addWidget(self.coronal, 0, 1)
        grid.addWidget(self.status, 1, 1)
        # the traces keep the meter's column free beside them: their time axis and the
        # waveform's are then one (the same x for the same time, to the pixel)
        traces = QtWidgets.QWidget()
        row = QtWidgets.QHBoxLayout(traces)
        row.setContentsMargins(0, 0, 0, 0)
        row.addWidget(self.series, 1)
        margin = QtWidgets.QWidget()
        margin.setFixedWidth(METER_COLUMN_PX)
        row.addWidget(margin)
        grid.addWidget(traces, 2, 0, 1, 2)
        grid.addWidget(self.audio, 3, 0, 1, 2)
        grid.setColumnStretch(0, 3)
        grid.setColumnStretch(1, 2)
        grid.setRowStretch(0, 3)
        grid.setRowStretch(1, 2)
        grid.setRowStretch(2, 2)
        grid.setRowStretch(3, 1)
        self.groups: SensorGroups | None = None

    def set_sensors(self, groups: SensorGroups, series: Sequence[tuple[int, int]]) -> None:
        """The layout's roles (:meth:`SensorGroups.of`) and the (channel, axis) series to plot."""
        self.groups = groups
        lateral = set(groups.lateral)
        self.mid.set_groups(groups, groups.midsagittal)
        self.coronal.set_groups(groups, [c for c in groups.drawn
                                         if c in lateral or c in groups.tongue[1:2] or c in groups.jaw[-1:]])
        self.series.set_series(groups.labels, series)

    def set_frame(self, name: str, anatomical: bool) -> None:
        """Name the frame both head views draw in (e.g. ``anatomical head frame``); the axes
        say anterior, left and up only for an ``anatomical`` one (head frames that are not
        are the device's axes, tilted)."""
        self.mid.set_frame(name, anatomical)
        self.coronal.set_frame(name, anatomical)

    def set_held(self, text: str | None) -> None:
        """Say on both head views that this frame's head pose is not its own (``text``:
        why, e.g. ``head pose held from 1.20 s: LMA not tracked``), or clear it (None)."""
        self.mid.set_note("held", text)
        self.coronal.set_note("held", text)

    def show_frames(self, times: np.ndarray, positions: np.ndarray, rate_hz: float) -> None:
        """Draw the last frame of ``positions`` ((k, n_ch, 3) mm at ``times`` (k,) s)
        as the current one, its trail and the series window."""
        if not len(times):
            return
        frame = positions[-1]
        tail = positions[-max(1, int(round(self.trail_s * rate_hz))):]
        lost = last_seen(positions)
        self.mid.show_frame(frame, tail, lost)
        self.coronal.show_frame(frame, tail, lost)
        self.series.show_window(times, positions, float(times[-1]))
