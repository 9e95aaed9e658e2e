"""Word and phone labels under the audio: the recording's own (``info.words``,
``info.phones``: mview ``WORDS``/``PHONES``, a TextGrid's tiers), as intervals with
their text, on the traces' time axis.

Only the intervals in the visible window are drawn, and they are rebuilt only
when that set changes: a long trial's thousands of labels cost a step nothing.
Times are s from the recording's first EMA sample (:class:`~emacap.recording_info.Interval`),
which is the traces' axis.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pyqtgraph as pg
from PySide6 import QtGui

from ..recording_info import Interval, RecordingInfo
from .rows import TimeRow

__all__ = ["Tier", "LabelTrack", "SILENCE", "MAX_LABELS"]

#: Labels that mark silence: their boundaries are drawn, not their text.
SILENCE = frozenset({"", "sp", "sil", "<sil>", "#", "_"})
#: Labels drawn at once per tier at most; a wider window shows only their boundaries.
MAX_LABELS = 400
LABEL_COLOR = "#1f4e79"
BOUNDARY_COLOR = "#8a8a8a"


@dataclass(frozen=True)
class Tier:
    """One row of labels: ``start``/``end`` (n,) s sorted by start, and their texts;
    ``reach`` (n,) s the latest end so far (ends are not sorted where labels overlap)."""

    name: str
    start: np.ndarray
    end: np.ndarray
    text: tuple[str, ...]
    reach: np.ndarray

    @classmethod
    def of(cls, name: str, intervals: Sequence[Interval]) -> Tier:
        order = sorted(range(len(intervals)), key=lambda i: intervals[i].start_s)
        start = np.array([intervals[i].start_s for i in order], np.float64)
        end = np.array([intervals[i].end_s for i in order], np.float64)
        reach = np.maximum.accumulate(end) if len(end) else end
        return cls(name, start, end, tuple(intervals[i].label for i in order), reach)

    def visible(self, t0: float, t1: float) -> np.ndarray:
        """Indices of the intervals that overlap ``t0`` to ``t1`` s."""
        if not len(self.start):
            return np.zeros(0, np.int64)
        i0 = int(np.searchsorted(self.reach, t0, "right"))
        i1 = int(np.searchsorted(self.start, t1, "left"))
        idx = np.arange(i0, max(i0, i1))
        return idx[self.end[idx] > t0]


class LabelTrack(TimeRow):
    """Two rows under the audio: words on top, phones below (a row per tier present).

    Each interval is a pair of boundaries with its text centred between them; a
    text wider than its interval is left out (its boundaries stay), so labels never
    run into each other. Without labels a line says so.
    """

    def __init__(self) -> None:
        super().__init__()
        self.plot.hideAxis("bottom")
        self.plot.getAxis("left").setTicks([[]])
        self.boundaries = pg.PlotDataItem(pen=pg.mkPen(BOUNDARY_COLOR, width=1), connect="pairs", antialias=False)
        self.plot.addItem(self.boundaries)
        self.tiers: list[Tier] = []
        self.texts: list[pg.TextItem] = []  #: the labels drawn now (a pool, reused)
        self.shown: list[tuple[int, int]] = []  #: (tier, interval) of each text shown
        self._key: tuple[object, ...] | None = None
        self._font = QtGui.QFont()
        self._font.setPointSize(8)
        self._metrics = QtGui.QFontMetricsF(self._font)

    def set_labels(self, info: RecordingInfo) -> None:
        """The recording's words and phones (either may be empty)."""
        self.tiers = [Tier.of(n, v) for n, v in (("words", info.words), ("phones", info.phones)) if v]
        self._key = None
        self.shown = []
        for item in self.texts:
            item.hide()
        self.boundaries.setData([], [])
        if self.tiers:
            self.plot.setYRange(0, len(self.tiers), padding=0)
            rows = [(len(self.tiers) - 0.5 - k, t.name) for k, t in enumerate(self.tiers)]
            self.plot.getAxis("left").setTicks([rows])
        self.say_instead(None if self.tiers else "no word or phone labels in this recording")

    def show_window(self, view: tuple[float, float]) -> None:
        """Show the labels of ``view`` (s of the traces' axis)."""
        if not self.tiers:
            return
        t0, t1 = view
        visible = [t.visible(t0, t1) for t in self.tiers]
        width_px = max(1, self.plot.getViewBox().width())
        key = tuple((int(v[0]), len(v)) if len(v) else (0, 0) for v in visible) + (round(t1 - t0, 6), width_px)
        if key != self._key:  # the same labels at the same zoom: Qt pans them
            self._key = key
            self._draw(visible, width_px / max(t1 - t0, 1e-9))
        self.plot.setXRange(t0, t1, padding=0)

    def _draw(self, visible: list[np.ndarray], px_per_s: float) -> None:
        xs, ys, shown = [], [], []
        for k, (tier, idx) in enumerate(zip(self.tiers, visible, strict=True)):
            top = len(self.tiers) - k
            edges = np.unique(np.concatenate([tier.start[idx], tier.end[idx]]))
            xs.append(np.repeat(edges, 2))
            ys.append(np.tile([top - 1.0, float(top)], len(edges)))
            if len(idx) > MAX_LABELS:
                continue
            for i in idx:
                text = tier.text[i]
                wide = self._metrics.horizontalAdvance(text) + 4
                if text.strip().lower() not in SILENCE and (tier.end[i] - tier.start[i]) * px_per_s >= wide:
                    shown.append((k, int(i)))
        x, y = np.concatenate(xs), np.concatenate(ys)
        self.boundaries.setData(x, y) if len(x) else self.boundaries.setData([], [])
        while len(self.texts) < len(shown):
            item = pg.TextItem("", color=LABEL_COLOR, anchor=(0.5, 0.5))
            item.setFont(self._font)
            self.plot.addItem(item)
            self.texts.append(item)
        for item, (k, i) in zip(self.texts, shown, strict=False):
            tier = self.tiers[k]
            item.setText(tier.text[i])
            item.setPos(0.5 * (tier.start[i] + tier.end[i]), len(self.tiers) - k - 0.5)
            item.show()
        for item in self.texts[len(shown):]:
            item.hide()
        self.shown = shown
