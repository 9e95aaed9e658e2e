"""The replay view's spectrogram: the visible window's columns, in dBFS, under the waveform.

Columns stand on a fixed grid of the trial's audio samples (column ``j`` starts at
sample ``j * hop``), so a step of the cursor computes only the columns that came
into view and the picture does not shimmer as it moves; a column is computed
when it is first shown and kept while it stays in the window (memory bounded by
the window, never the whole trial). The image is drawn a page beyond the
window (:data:`PAGE_COLUMNS` at least), so a step only moves the view over it.
The levels are dB re full scale: a
full-scale sine's peak bin is 0 dBFS, so one colour means one level in every
trial and window.
"""

from __future__ import annotations

import math

import numpy as np
import pyqtgraph as pg
from PySide6 import QtCore

from .rows import TimeRow
from .widgets import fixed_units

__all__ = ["SpectrogramColumns", "SpectrogramView", "WINDOW_S", "MAX_HZ", "DB_RANGE"]

#: Analysis window (s): wide-band (8 ms, Hann), so formant transitions and bursts show.
WINDOW_S = 0.008
#: The highest frequency drawn (Hz), or the Nyquist frequency when lower.
MAX_HZ = 8000.0
#: Columns of one window at most; more stretch of audio per column beyond it.
MAX_COLUMNS = 1500
#: A column averages the power of at most this many windows spread over its stretch.
SUBFRAMES = 8
#: The colour scale (dBFS): quieter is white, louder darker.
DB_RANGE = (-90.0, 0.0)
#: Windows transformed at once: the scratch (the gather index, the samples, the float64
#: transform) stays near 3 MB.
BATCH_WINDOWS = 256
#: Columns drawn beyond the window at least, so that a step only moves the view.
PAGE_COLUMNS = 256
#: The floor of the levels (dBFS), for digital silence.
FLOOR_DB = -150.0


class SpectrogramColumns:
    """Power spectra of one trial's speech channel on a fixed column grid (numbers only).

    Parameters
    ----------
    samples : (n,) float
        The speech channel, full scale 1.0 (a view of the trial's audio: not copied).
    rate_hz : float
        Its sample rate, Hz.
    """

    def __init__(self, samples: np.ndarray, rate_hz: float) -> None:
        self.samples = samples
        self.rate_hz = float(rate_hz)
        self.nper = max(16, int(round(WINDOW_S * self.rate_hz)))
        self.step = max(1, self.nper // 4)  #: the finest column hop, samples
        freqs = np.fft.rfftfreq(self.nper, 1.0 / self.rate_hz)
        self.freqs = freqs[freqs <= min(MAX_HZ, self.rate_hz / 2)]  #: (f,) Hz of the rows
        self.hann = np.hanning(self.nper).astype(np.float32)
        # a sine of amplitude A puts (A * sum(w) / 2)^2 into its bin: full scale is 0 dB
        self.ref_db = 20.0 * math.log10(float(self.hann.sum()) / 2.0)
        self._per = 0  # windows per column hop of the cached columns
        self._first = 0  # the cached columns' first index
        self._cache = np.zeros((0, len(self.freqs)), np.float32)

    def hop(self, span: int) -> int:
        """The column hop (samples, a multiple of :attr:`step`) for a window of ``span``
        samples: at most :data:`MAX_COLUMNS` columns."""
        return self.step * max(1, -(-int(span) // (self.step * MAX_COLUMNS)))

    def window(self, start: int, end: int, span: int | None = None) -> tuple[np.ndarray, float, int]:
        """The columns covering audio samples ``start`` to ``end``, at the hop of a
        window of ``span`` samples (default ``end - start``).

        Returns
        -------
        levels : (k, f) float32
            dBFS per column and row (:attr:`freqs`); NaN where a column's window
            reaches past the audio.
        first : float
            Sample where the first column's stretch starts (column ``i`` stands
            for ``first + i * hop`` to ``first + (i + 1) * hop``, centred on the
            middle of the windows it averages).
        hop : int
            Samples per column.
        """
        hop = self.hop(end - start if span is None else span)
        a, b = start // hop, max(start // hop + 1, -(-end // hop))
        if hop != self._per * self.step:  # another zoom: another grid
            self._per, self._first = hop // self.step, a
            self._cache = np.zeros((0, len(self.freqs)), np.float32)
        have_a, have_b = self._first, self._first + len(self._cache)
        if b <= have_a or a >= have_b:
            self._cache, self._first = self._columns(a, b, hop), a
        else:
            parts = [self._columns(a, have_a, hop), self._cache[max(0, a - have_a): b - have_a],
                     self._columns(have_b, b, hop)]  # fmt: skip
            self._cache, self._first = np.concatenate(parts), a
        per = hop // self.step
        middle = (self._offsets(per)[-1] + self.nper) / 2  # of a column's windows
        return self._cache, a * hop + middle - hop / 2, hop

    def _offsets(self, per: int) -> np.ndarray:
        """Where a column's windows start within its stretch of ``per`` steps, samples."""
        sub = min(per, SUBFRAMES)
        return (np.arange(sub) * per // sub) * self.step

    def _columns(self, a: int, b: int, hop: int) -> np.ndarray:
        """dBFS of columns ``a`` to ``b`` (each the mean power of up to :data:`SUBFRAMES`
        windows spread over its ``hop`` samples)."""
        if b <= a:
            return np.zeros((0, len(self.freqs)), np.float32)
        offsets = self._offsets(hop // self.step)
        sub = len(offsets)
        starts = (np.arange(a, b)[:, None] * hop + offsets[None, :]).ravel()
        inside = (starts >= 0) & (starts + self.nper <= len(self.samples))
        power = np.full((len(starts), len(self.freqs)), np.nan, np.float32)
        idx = np.flatnonzero(inside)
        for k in range(0, len(idx), BATCH_WINDOWS):
            rows = idx[k:k + BATCH_WINDOWS]
            frames = self.samples[starts[rows][:, None] + np.arange(self.nper)].astype(np.float32)
            frames -= frames.mean(axis=1, keepdims=True)
            spec = np.fft.rfft(frames * self.hann, axis=1)[:, : len(self.freqs)]
            power[rows] = spec.real**2 + spec.imag**2
        mean = power.reshape(b - a, sub, -1).mean(axis=1)
        with np.errstate(divide="ignore"):
            return np.maximum(10.0 * np.log10(mean) - self.ref_db, FLOOR_DB).astype(np.float32)


class SpectrogramView(TimeRow):
    """The spectrogram of the waveform's window, on the traces' time axis, with a dB
    scale in the meter's column (:class:`~.rows.TimeRow`). A trial without audio shows
    a line saying so instead (nothing drawn per step)."""

    def __init__(self) -> None:
        cmap = pg.ColorMap([0.0, 1.0], [(255, 255, 255), (0, 0, 0)])  # white quiet, black loud
        # the dB scale: the same map on a ramp, its axis in dBFS
        scale = pg.PlotWidget()
        for side in ("bottom", "left"):
            scale.hideAxis(side)
        scale.showAxis("right")
        scale.setLabel("right", "dBFS")
        scale.setMouseEnabled(x=False, y=False)
        scale.hideButtons()
        ramp = pg.ImageItem(np.linspace(*DB_RANGE, 256, dtype=np.float32)[None, :], axisOrder="col-major")
        ramp.setColorMap(cmap)
        ramp.setLevels(DB_RANGE)
        ramp.setRect(QtCore.QRectF(0, DB_RANGE[0], 1, DB_RANGE[1] - DB_RANGE[0]))
        scale.addItem(ramp)
        scale.setXRange(0, 1, padding=0)
        scale.setYRange(*DB_RANGE, padding=0)
        super().__init__(scale)
        self.scale = scale
        self.plot.hideAxis("bottom")  # the waveform's axis above is this one's
        fixed_units(self.plot, "left", "frequency", "kHz")
        self.image = pg.ImageItem(axisOrder="col-major")
        self.image.setColorMap(cmap)
        self.image.setLevels(DB_RANGE)
        self.plot.addItem(self.image)
        self.columns: SpectrogramColumns | None = None
        self.levels = np.zeros((0, 0), np.float32)  #: the drawn (k, f) dBFS
        self._shown: tuple[int, int, int] | None = None  # the image's samples and hop

    def set_audio(self, samples: np.ndarray | None, rate_hz: float | None, why: str = "") -> None:
        """The trial's speech channel (or None: then ``why`` is shown, in words)."""
        self._shown = None
        self.levels = np.zeros((0, 0), np.float32)
        self.columns = None
        if samples is not None and rate_hz:
            cols = SpectrogramColumns(samples, rate_hz)
            if len(samples) >= cols.nper:
                self.columns = cols
                self.plot.setYRange(0, float(cols.freqs[-1]) / 1000, padding=0)
            else:
                why = f"audio too short for a spectrogram ({len(samples)} samples < {cols.nper})"
        self.say_instead(None if self.columns is not None else why)

    def show_window(self, start: int, end: int, at_sample: float, at_s: float, rate_hz: float,
                    view: tuple[float, float]) -> None:  # fmt: skip
        """Draw the columns over audio samples ``start`` to ``end``, sample ``at_sample``
        standing at ``at_s`` s of the traces' axis (the trial's sync model, as the
        waveform), the plot showing ``view`` (s)."""
        if self.columns is None:
            return
        start, end = max(0, start), max(start + 1, end)
        hop = self.columns.hop(end - start)
        page = self._shown
        if page is None or hop != page[2] or start < page[0] or end > page[1]:
            # drawn a page ahead (the window again, or 256 columns): a step moves the
            # view over the image, and the image is made again once a window
            slack = max(end - start, PAGE_COLUMNS * hop)
            page = (max(0, start - slack // 4), end + slack, hop)
            self._shown = page
            levels, first, hop = self.columns.window(page[0], page[1], end - start)
            self.levels = levels
            t0 = at_s + (first - at_sample) / rate_hz
            top = float(self.columns.freqs[-1]) / 1000
            f_step = top / max(1, len(self.columns.freqs) - 1)
            self.image.setImage(np.nan_to_num(levels, nan=DB_RANGE[0]), autoLevels=False)
            self.image.setRect(QtCore.QRectF(t0, -f_step / 2, len(levels) * hop / rate_hz, top + f_step))
        self.plot.setXRange(*view, padding=0)
