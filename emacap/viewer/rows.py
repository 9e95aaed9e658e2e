"""One row of the replay view under the waveform, on the traces' time axis.

Its plot has the traces' left axis width and keeps the level meter's column on
its right (blank, or a scale), so one time is one x in the traces, the waveform
and every row. A row says in words what it lacks: over the plot (``say``), or
in place of it when it has nothing to draw (``say_instead``: a line of text,
nothing redrawn per step).
"""

from __future__ import annotations

import pyqtgraph as pg
from PySide6 import QtCore, QtWidgets

from .widgets import METER_COLUMN_PX, PANEL_BRUSH, TIME_AXIS_PX, WARNING_COLOR

__all__ = ["TimeRow"]


class TimeRow(QtWidgets.QWidget):
    """``plot`` (a :class:`pyqtgraph.PlotWidget`), a ``notice`` over it, and ``note``
    shown instead of it; ``right``: the widget in the meter's column (None: blank)."""

    def __init__(self, right: QtWidgets.QWidget | None = None) -> None:
        super().__init__()
        self.plot = pg.PlotWidget()
        self.plot.getAxis("left").setWidth(TIME_AXIS_PX)
        self.plot.setMouseEnabled(x=False, y=False)
        self.plot.hideButtons()
        # one-pixel lines and an image: antialiasing would only make a step dearer
        self.plot.setAntialiasing(False)
        self.notice = pg.TextItem("", color=WARNING_COLOR, fill=pg.mkBrush(PANEL_BRUSH), anchor=(0, 0))
        self.notice.setParentItem(self.plot.getViewBox())  # in the box's pixels, not the data's
        self.notice.setPos(4, 2)
        self.notice.hide()
        self.note = QtWidgets.QLabel("")
        self.note.setAlignment(QtCore.Qt.AlignmentFlag.AlignCenter)
        self.note.setStyleSheet(f"QLabel {{ color: {WARNING_COLOR}; background: white }}")
        self.stack = QtWidgets.QStackedWidget()
        self.stack.addWidget(self.plot)
        self.stack.addWidget(self.note)
        row = QtWidgets.QHBoxLayout(self)
        row.setContentsMargins(0, 0, 0, 0)  # the spacing is the panel's rows' own
        row.addWidget(self.stack, 1)
        column = right if right is not None else QtWidgets.QWidget()
        column.setFixedWidth(METER_COLUMN_PX)
        row.addWidget(column)

    def say(self, text: str | None) -> None:
        """Show ``text`` over the plot (what it lacks), or nothing with None."""
        self.notice.setText(text or "")
        self.notice.setVisible(bool(text))

    def say_instead(self, text: str | None) -> None:
        """Show ``text`` in place of the plot, or the plot again with None."""
        self.note.setText(text or "")
        self.stack.setCurrentWidget(self.note if text else self.plot)

    def said(self) -> str:
        """What the row says in words now ("" for nothing)."""
        if self.stack.currentWidget() is self.note:
            return self.note.text()
        return self.notice.toPlainText() if self.notice.isVisible() else ""
