"""The trial figure: audio, spectrogram, per-sensor x/z trajectories and the midsagittal view.

Time axes are nominal: frame ``seq`` lies at ``(seq - seq[0]) / rate_hz`` s and
audio sample ``j`` at ``j / audio_rate_hz`` s, which is how a ``.pos``/``.wav``
pair from the AG501 lines up before ``emacap sync`` corrects the sub-millisecond
offset and drift. x and z are the midsagittal dimensions of the device and
head frames (x along the head's anterior–posterior axis, z vertical).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from ..errors import UsageError
from ..model import Recording, SensorLayout
from ._figure import (
    DEFAULT_SIZE_IN,
    DROPOUT_COLOR,
    LINE_POINTS,
    decimate_line,
    envelope,
    new_figure,
    note,
    shade_spans,
    shade_where,
    style,
    text_block,
)

__all__ = ["trial_figure", "resolve_sensors", "default_sensors", "spectrogram_db"]

#: What each frame name means for the two axes drawn (``docs/units.md``).
_FRAME_AXES = {
    "device": "device frame",
    "head": "head frame",
    "occlusal": "occlusal frame, x anterior, z up",
    "normpos": "NormPos frame",
}
#: Audio panels are drawn from at most this many columns (min/max envelope, STFT frames).
_MAX_COLUMNS = 2000
#: Spectrogram window (s): wide-band, so formant transitions and bursts show.
_STFT_WINDOW_S = 0.008
_SPEC_MAX_HZ = 8000.0
#: Windows averaged per spectrogram column at most, when there are more windows than columns.
_SUBFRAMES = 8
_SPEC_RANGE_DB = 70.0


def resolve_sensors(layout: SensorLayout, text: str) -> list[int]:
    """``"TT,TB,5"`` → 0-based channel indices (names, ``ChN`` or 1-based numbers).

    Raises
    ------
    UsageError
        An unknown name or out-of-range number; the message names ``--sensors``.
    """
    out: list[int] = []
    for part in text.split(","):
        if not part.strip():
            raise UsageError(f"--sensors {text!r}: empty sensor name")
        try:
            idx = layout.parse_channel(part)
        except UsageError as e:
            raise UsageError(f"--sensors: {e}") from None
        if idx not in out:
            out.append(idx)
    return out


def default_sensors(rec: Recording) -> list[int]:
    """The articulators that were tracked at least once (all tracked channels if none are)."""
    tracked = np.asarray(rec.frames.valid().any(axis=0), bool)
    arts = [i for i in rec.layout.articulators if tracked[i]]
    if arts:
        return arts
    return [
        i for i in range(rec.layout.n_channels) if tracked[i] and i not in rec.layout.references
    ]


def spectrogram_db(
    x: np.ndarray, rate_hz: float, max_columns: int = _MAX_COLUMNS
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Power spectrogram in dB with no more than ``max_columns`` columns.

    When the audio holds more windows than columns (a long trial), each
    column averages the power of up to :data:`_SUBFRAMES` windows spread over
    its span, so a column stands for its stretch of audio rather than for one
    8 ms glimpse of it. Windows are gathered at the chosen instants only, so a
    ten-minute trial costs no more memory than a short one.

    Parameters
    ----------
    x : (n,) float
        Audio, full scale ±1.
    rate_hz : float
        Sample rate, Hz.

    Returns
    -------
    times : (c,) float64
        Column centres, s from the first sample.
    freqs : (f,) float64
        Hz.
    power_db : (f, c) float64
        10·log10 of the mean windowed power; the floor is 1e-12 (−120 dB).
    """
    nper = max(16, int(round(_STFT_WINDOW_S * rate_hz)))
    n = len(x)
    if n < nper:
        raise UsageError(f"audio too short for a spectrogram ({n} samples < {nper})")
    n_windows = max(1, (n - nper) // max(1, nper // 4) + 1)  # at a quarter-window hop
    n_cols = min(max_columns, n_windows)
    sub = int(np.clip(n_windows // n_cols, 1, _SUBFRAMES))
    starts = np.linspace(0, n - nper, n_cols * sub).astype(np.int64)
    frames = x[starts[:, None] + np.arange(nper)[None, :]].astype(np.float64)
    frames -= frames.mean(axis=1, keepdims=True)
    spec = np.abs(np.fft.rfft(frames * np.hanning(nper), axis=1)) ** 2
    spec = spec.reshape(n_cols, sub, -1).mean(axis=1)
    freqs = np.fft.rfftfreq(nper, 1.0 / rate_hz)
    times = (starts.reshape(n_cols, sub).mean(axis=1) + nper / 2) / rate_hz
    return times, freqs, 10.0 * np.log10(np.maximum(spec.T, 1e-12))


def _window(rec: Recording, start_s: float | None, end_s: float | None) -> tuple[float, float]:
    """The checked time range in s; defaults to the whole trial."""
    seq = rec.frames.seq
    if len(seq) == 0:
        raise UsageError(f"{rec.source or 'recording'}: no frames to plot")
    dur = float(seq[-1] - seq[0] + 1) / rec.rate_hz
    a = 0.0 if start_s is None else float(start_s)
    b = dur if end_s is None else float(end_s)
    for opt, v in (("--start", a), ("--end", b)):
        if not math.isfinite(v):
            raise UsageError(f"{opt} {v}: not a number of seconds")
    if a >= dur or b <= 0:
        raise UsageError(f"--start {a:g} / --end {b:g}: outside the trial (0..{dur:.3f} s)")
    if b <= a:
        raise UsageError(f"--start {a:g} / --end {b:g}: empty time range")
    return max(a, 0.0), min(b, dur)


def _frame_axes_name(rec: Recording) -> str:
    frame = rec.info.frame.value
    return _FRAME_AXES.get(frame, f"{frame} frame")


def _with_breaks(t: np.ndarray, v: np.ndarray, breaks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Insert a NaN before each index in ``breaks`` so a line does not bridge lost frames."""
    if breaks.size == 0:
        return t, v
    return np.insert(t, breaks, np.nan), np.insert(v, breaks, np.nan, axis=0)


def _draw_audio(ax_wave: Axes, ax_spec: Axes, rec: Recording, a: float, b: float) -> None:
    assert rec.audio is not None and rec.audio_rate_hz
    sr = float(rec.audio_rate_hz)
    j0, j1 = int(math.floor(a * sr)), int(math.ceil(b * sr))
    x = rec.audio[j0:j1, 0]  # a view: a long trial's audio is not copied
    if len(x) < 2:
        note(ax_wave, "no audio in this time range")
        note(ax_spec, "no audio in this time range")
        return
    if len(x) <= 2 * _MAX_COLUMNS:
        ax_wave.plot((j0 + np.arange(len(x))) / sr, x, lw=0.6, color="0.2")
    else:
        centre, lo, hi = envelope(x, _MAX_COLUMNS)
        ax_wave.fill_between((j0 + centre) / sr, lo, hi, color="0.2", lw=0.3)
    peak = float(np.max(np.abs(x))) or 1.0
    ax_wave.set_ylim(-1.1 * peak, 1.1 * peak)
    ax_wave.set_ylabel("speech\n(full scale)")
    ax_wave.yaxis.set_major_locator(MaxNLocator(3, symmetric=True))
    _draw_words(ax_wave, rec, a, b)
    try:
        times, freqs, db = spectrogram_db(x, sr)
    except UsageError as e:
        note(ax_spec, str(e))
        return
    keep = freqs <= min(_SPEC_MAX_HZ, sr / 2)
    top = float(db[keep].max())
    ax_spec.imshow(
        db[keep],
        origin="lower",
        aspect="auto",
        cmap="gray_r",
        vmin=top - _SPEC_RANGE_DB,
        vmax=top,
        extent=(j0 / sr + times[0], j0 / sr + times[-1], 0.0, float(freqs[keep][-1]) / 1000),
        interpolation="nearest",
    )
    ax_spec.set_ylabel("frequency\n(kHz)")
    ax_spec.grid(False)


def _draw_words(ax: Axes, rec: Recording, a: float, b: float) -> None:
    """Word labels (``rec.info.words``: mview WORDS, TextGrids) along the top of the waveform."""
    for w in rec.info.words:
        s, e, label = w.start_s, w.end_s, w.label
        if e <= a or s >= b or label.lower() in ("sp", "sil", ""):
            continue
        ax.axvline(s, color="0.6", lw=0.6)
        ax.text(
            0.5 * (max(s, a) + min(e, b)),
            0.97,
            label.lower(),
            transform=ax.get_xaxis_transform(),
            ha="center",
            va="top",
            fontsize=9,
            color="#1f4e79",
        )


def _sensor_colors(n: int) -> list[tuple[float, float, float, float]]:
    import matplotlib

    cmap = matplotlib.colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


def _draw_strips(
    axes_x: list[Axes],
    axes_z: list[Axes],
    rec: Recording,
    sel: np.ndarray,
    sensors: Sequence[int],
    colors: Sequence[tuple[float, float, float, float]],
) -> None:
    frames = rec.frames[sel]
    t = (frames.seq - rec.frames.seq[0]) / rec.rate_hz
    breaks = frames.gaps()
    half = 0.5 / rec.rate_hz
    valid = frames.valid()
    for row, ch in enumerate(sensors):
        pos = frames.positions[:, ch]
        lost = ~valid[:, ch]
        name = rec.layout.channels[ch].name
        pct = 100 * float(lost.mean()) if len(lost) else 0.0
        label = name if not lost.any() else f"{name}\n{pct:.{1 if pct < 10 else 0}f}% lost"
        for ax, dim in ((axes_x[row], 0), (axes_z[row], 2)):
            ax.plot(
                *decimate_line(*_with_breaks(t, pos[:, dim], breaks)), lw=1.0, color=colors[row]
            )
            shade_where(ax, t, lost, color=DROPOUT_COLOR, alpha=0.35)
            # the slots of the frames that never arrived, between the frames either side
            shade_spans(ax, t[breaks - 1] + half, t[breaks] - half, color="0.5", alpha=0.4)
            ax.yaxis.set_major_locator(MaxNLocator(3))
            if lost.all():
                ax.text(0.5, 0.5, "not tracked", transform=ax.transAxes, ha="center", va="center")
                ax.set_yticks([])
        axes_x[row].set_ylabel(label, rotation=0, ha="right", va="center", labelpad=8)


#: Where a label may sit beside its point, in points from it (dx, dy of the text's
#: lower-left corner; "w" is replaced by minus the text width), nearest first.
_LABEL_SPOTS: tuple[tuple[float | str, float], ...] = (
    (4, 4), (4, -13), ("w", 4), ("w", -13), (4, 14), ("w", 14), (4, -23), ("w", -23),
    (14, -4), ("w", -4), (4, 24), ("w", 24),
)  # fmt: skip
LABEL_FONT_PT = 9.0


def place_labels(ax: Axes, labels: Sequence[tuple[float, float, str, dict[str, Any]]]) -> None:
    """Label points (x, z, text, text style) so that no two labels overlap.

    Each label takes the first spot of :data:`_LABEL_SPOTS` whose box is clear of
    the labels placed before it and of every marked point; where none is clear,
    the spot with the least overlap. Sensors that sit close in the midsagittal
    plane (the lateral BL/BR beside TB, LC beside UL) otherwise print on top of
    each other.
    """
    if not labels:
        return
    ax.apply_aspect()  # the data→pixel map is final only once the equal aspect is applied
    px = ax.figure.dpi / 72.0
    xy = ax.transData.transform([(x, z) for x, z, _, _ in labels])
    marker = 4.0 * px
    taken = [(x - marker, y - marker, x + marker, y + marker) for x, y in xy]
    h = (1.2 * LABEL_FONT_PT + 2.0) * px
    for (x, y), (mx, mz, text, text_style) in zip(xy, labels, strict=True):
        w = (0.75 * LABEL_FONT_PT * len(text) + 2.0) * px  # bold capitals, 1 pt clear each side
        best, best_cost = (4.0, 4.0), math.inf
        for sx, sy in _LABEL_SPOTS:
            dx = -(w / px) - 4.0 if sx == "w" else float(sx)
            box = (x + dx * px, y + sy * px, x + dx * px + w, y + sy * px + h)
            cost = sum(_overlap(box, t) for t in taken)
            if cost < best_cost:
                best, best_cost = (dx, float(sy)), cost
                if cost == 0:
                    break
        dx, dy = best
        taken.append((x + dx * px, y + dy * px, x + dx * px + w, y + dy * px + h))
        ax.annotate(text, (mx, mz), xytext=(dx, dy), textcoords="offset points",
                    ha="left", va="bottom", fontsize=LABEL_FONT_PT, annotation_clip=True,
                    **text_style)  # fmt: skip


def _overlap(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    """Area shared by two (x0, y0, x1, y1) boxes."""
    return max(0.0, min(a[2], b[2]) - max(a[0], b[0])) * max(0.0, min(a[3], b[3]) - max(a[1], b[1]))


def _draw_midsagittal(
    ax: Axes,
    rec: Recording,
    sel: np.ndarray,
    sensors: Sequence[int],
    colors: Sequence[tuple[float, float, float, float]],
    frame_name: str,
    *,
    close_up: bool = False,
) -> None:
    """x–z traces of the articulators (median marked ●) and the references (▲).

    ``close_up`` fits the view to the articulators alone: the mastoid
    references lie 5–10 cm behind the tongue and would shrink it to a smudge.
    """
    pos = rec.frames.positions[sel]
    # every k-th frame for the traces (a cloud of 150 000 points shows no more than 8000);
    # the medians are taken over all frames
    trace = pos[:: max(1, len(pos) // LINE_POINTS)]
    refs = [r for r in rec.layout.references if np.isfinite(pos[:, r, 0]).any()]
    arts = [
        (ch, color)
        for ch, color in zip(sensors, colors, strict=True)
        if ch not in refs and np.isfinite(pos[:, ch, 0]).any()
    ]
    if not arts and not refs:
        note(ax, "no tracked sensor")
        return
    labels: list[tuple[float, float, str, dict[str, Any]]] = []
    for ch, color in arts:
        ax.plot(trace[:, ch, 0], trace[:, ch, 2], lw=0.5, alpha=0.45, color=color)
        mx, mz = float(np.nanmedian(pos[:, ch, 0])), float(np.nanmedian(pos[:, ch, 2]))
        ax.plot(mx, mz, "o", ms=6, color=color, mec="white", mew=0.8)
        labels.append((mx, mz, rec.layout.channels[ch].name, {"color": color, "weight": "bold"}))
    for r in refs:
        ax.plot(trace[:, r, 0], trace[:, r, 2], lw=0.5, color="0.5")
        mx, mz = float(np.nanmedian(pos[:, r, 0])), float(np.nanmedian(pos[:, r, 2]))
        ax.plot(mx, mz, "^", ms=9, color="black", label="reference" if r == refs[0] else None)
        labels.append((mx, mz, rec.layout.channels[r].name, {}))
    if close_up and arts:
        xz = pos[:, [ch for ch, _ in arts]][:, :, [0, 2]].reshape(-1, 2)
        lo, hi = np.nanpercentile(xz, 0.5, axis=0), np.nanpercentile(xz, 99.5, axis=0)
        pad = 0.08 * (hi - lo) + 1.0
        ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
        ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])
    else:
        ax.margins(0.08)
    # equal mm on both axes; the box shrinks to the data and sits at the top of its cell
    ax.set_aspect("equal", adjustable="box", anchor="N")
    place_labels(ax, labels)
    ax.set_xlabel(f"x (mm, {frame_name})")
    ax.set_ylabel("z (mm)")
    ax.set_title("articulators, close-up (x–z)" if close_up else "midsagittal plane (x–z)")
    if refs and not close_up:
        ax.legend(loc="best")
    elif not refs:
        ax.text(
            0.02,
            0.02,
            "no reference sensors in the layout",
            transform=ax.transAxes,
            fontsize=9,
            color="0.4",
        )


def trial_figure(
    rec: Recording,
    *,
    sensors: Sequence[int] | None = None,
    start_s: float | None = None,
    end_s: float | None = None,
    title: str | None = None,
) -> Figure:
    """The overview of one trial, for looking at rather than reading.

    Top to bottom: the speech waveform (audio channel 1) and its wide-band
    spectrogram when audio is attached; then one strip per sensor with its x
    and z position over time (mm, in the recording's frame, see
    ``rec.info.frame``), untracked frames (NaN) shaded red and lost
    frames (seq gaps) grey; beside the strips the midsagittal (x–z) traces of
    the sensors with the reference sensors marked ▲.

    Parameters
    ----------
    rec : Recording
    sensors : sequence of int, optional
        0-based channels for the strips; default :func:`default_sensors`.
    start_s, end_s : float, optional
        Time range, s from the first frame; default the whole trial.
    title : str, optional
        Default: the file name with duration and rate.

    Returns
    -------
    Figure
        Agg-backed; save it with :func:`~emacap.viewer.plots.save_png`.

    Raises
    ------
    UsageError
        Empty or out-of-trial time range (names ``--start``/``--end``), bad
        channel indices, or no sensor to draw.
    """
    a, b = _window(rec, start_s, end_s)
    chans = list(default_sensors(rec) if sensors is None else sensors)
    if not chans:
        raise UsageError(f"{rec.source or 'recording'}: no tracked sensor to plot (try --sensors)")
    for c in chans:
        if not 0 <= c < rec.frames.n_channels:
            raise UsageError(f"--sensors: channel {c + 1} out of range 1..{rec.frames.n_channels}")
    t_all = (rec.frames.seq - rec.frames.seq[0]) / rec.rate_hz
    sel = np.flatnonzero((t_all >= a) & (t_all < b))
    if sel.size == 0:
        raise UsageError(f"--start {a:g} / --end {b:g}: no frames in this range")
    has_audio = rec.audio is not None and bool(rec.audio_rate_hz)
    n = len(chans)
    audio_rows = [1.1, 1.5] if has_audio else []
    height = min(max(2.2 + 0.48 * n + (1.8 if has_audio else 0.0), 5.0), 9.0)
    with style():
        fig = new_figure((DEFAULT_SIZE_IN[0], height))
        gs = fig.add_gridspec(
            len(audio_rows) + n, 3, height_ratios=audio_rows + [1.0] * n, width_ratios=[3, 3, 2.4]
        )
        strips_x: list[Axes] = []
        strips_z: list[Axes] = []
        first: Axes | None = None
        if has_audio:
            first = fig.add_subplot(gs[0, :2])
            spec = fig.add_subplot(gs[1, :2], sharex=first)
            _draw_audio(first, spec, rec, a, b)
            first.tick_params(labelbottom=False)
            spec.tick_params(labelbottom=False)
        r0 = len(audio_rows)
        for row in range(n):
            ax_x = fig.add_subplot(gs[r0 + row, 0], sharex=first)
            ax_z = fig.add_subplot(gs[r0 + row, 1], sharex=ax_x)
            first = first or ax_x  # without audio the first strip leads the time axis
            strips_x.append(ax_x)
            strips_z.append(ax_z)
            if row < n - 1:
                ax_x.tick_params(labelbottom=False)
                ax_z.tick_params(labelbottom=False)
        frame_name = _frame_axes_name(rec)
        strips_x[0].set_title(f"x (mm, {frame_name})", loc="left")
        strips_z[0].set_title(f"z (mm, {frame_name})", loc="left")
        strips_x[-1].set_xlabel("time (s)")
        strips_z[-1].set_xlabel("time (s)")
        colors = _sensor_colors(n)
        _draw_strips(strips_x, strips_z, rec, sel, chans, colors)
        strips_x[0].set_xlim(a, b)
        has_refs = any(r not in chans for r in rec.layout.references)
        # full view with the references above, the articulators' close-up below; a
        # nested grid, so the panels' titles do not push the strips apart
        closes = [False, True] if has_refs and n >= 4 else [False]
        right = gs[r0:, 2].subgridspec(len(closes), 1)
        for k, close in enumerate(closes):
            _draw_midsagittal(
                fig.add_subplot(right[k]), rec, sel, chans, colors, frame_name, close_up=close
            )
        if has_audio:
            ax_info = fig.add_subplot(gs[:r0, 2])
            _draw_legend_box(ax_info, rec, sel, chans)
        name = Path(rec.source).name if rec.source else "recording"
        span = "" if (start_s is None and end_s is None) else f", {a:.2f}–{b:.2f} s"
        fig.suptitle(
            title
            or f"{name}: {rec.duration_s:.2f} s at {rec.rate_hz:g} Hz, {len(chans)} sensors{span}"
        )
    return fig


def _draw_legend_box(ax: Axes, rec: Recording, sel: np.ndarray, chans: Sequence[int]) -> None:
    """What the shading means, and the drawn sensors' dropout in the drawn range."""
    lost = 100 * float((~rec.frames[sel].valid()[:, list(chans)]).mean())
    lines = [
        f"audio {rec.audio_rate_hz:g} Hz, {rec.audio.shape[1] if rec.audio is not None else 0} ch",
        f"positions {rec.rate_hz:g} Hz, {_frame_axes_name(rec)}",
        f"untracked (NaN): {lost:.1f}% of sensor-frames",
        "red shading: sensor not tracked",
        "grey shading: frames lost",
        "time: nominal (before sync)",
    ]
    text_block(ax, lines)
