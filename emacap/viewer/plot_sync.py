"""The sync figure: pulse-fit residuals, clock drift and one edge up close.

It draws a :class:`~emacap.sync.SyncResult` (``docs/sync.md``) from the edges
:func:`emacap.sync.synchronize` paired with pulse frames
(``SyncResult.pulses``): each residual is the edge's audio position minus the
fitted model's position of its frame; edges the fit rejected as outliers are
marked apart.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from scipy.signal import resample_poly

from ..sync import MatchedPulses, SyncResult
from ._figure import (
    DEFAULT_SIZE_IN,
    OK_COLOR,
    THRESHOLD_COLOR,
    new_figure,
    note,
    style,
    text_block,
)

__all__ = ["sync_figure"]

#: Edge close-up: samples shown either side of the crossing, and the upsampling of the
#: band-limited curve drawn through them.
_ZOOM_HALF = 6
_ZOOM_UP = 16


def _frame_time(result: SyncResult, seq: np.ndarray) -> np.ndarray:
    """EMA time, s from the model's first frame."""
    return (seq - result.model.seq_start) / result.model.frame_rate_hz


def _draw_residuals(ax: Axes, result: SyncResult, p: MatchedPulses, resid: np.ndarray) -> None:
    q = result.quality
    used = p.used
    if not used.any():
        note(ax, "no sync pulse matched a pulse frame")
        return
    y = resid[used]
    ax.axhline(0.0, color="0.3", lw=0.8)
    if q.residual_rms_us is not None:
        r = q.residual_rms_us
        ax.axhspan(-r, r, color=OK_COLOR, alpha=0.12, lw=0, label=f"±RMS {r:.2f} µs")
    ax.plot(_frame_time(result, p.seq[used]), y, "o-", ms=4, lw=0.6, color=OK_COLOR,
            label="edge − model")  # fmt: skip
    # the scale is the fitted edges'; an outlier off it is drawn at the edge, with its value
    top = max(float(np.abs(y).max()), q.residual_rms_us or 0.0, 1e-3)
    lo_lim, hi_lim = -1.15 * top, 1.9 * top  # head room above the points for the legend
    ax.set_ylim(lo_lim, hi_lim)
    rej = ~used
    if rej.any():
        t_rej, r_rej = _frame_time(result, p.seq[rej]), resid[rej]
        inside = (r_rej >= lo_lim) & (r_rej <= hi_lim)
        if inside.any():
            ax.plot(t_rej[inside], r_rej[inside], "x", ms=7, mew=1.5, color=THRESHOLD_COLOR,
                    label="rejected by the fit")  # fmt: skip
        for k, (t, r) in enumerate(zip(t_rej[~inside], r_rej[~inside], strict=True)):
            edge = 0.92 * (hi_lim if r > 0 else lo_lim)
            ax.plot(t, edge, "^" if r > 0 else "v", ms=7, color=THRESHOLD_COLOR,
                    label="rejected, off the scale" if k == 0 else None)  # fmt: skip
            ax.annotate(f"{r:+.1f} µs", (t, edge), xytext=(5, 0), textcoords="offset points",
                        va="center", fontsize=8, color=THRESHOLD_COLOR)  # fmt: skip
    ax.set_ylabel("residual (µs)")
    ax.set_xlabel("EMA time (s from the first frame)")
    ax.set_title("pulse-fit residuals", loc="left")
    off_scale = int(((resid[rej] < lo_lim) | (resid[rej] > hi_lim)).sum())
    unpaired = (0 if result.edges is None else len(result.edges)) - len(p.seq)
    remarks = []
    if off_scale:
        remarks.append(f"{off_scale} rejected edge(s) off the scale")
    if unpaired > 0:
        remarks.append(f"{unpaired} edge(s) paired with no pulse frame (outside the EMA span)")
    if remarks:
        ax.text(0.01, 0.97, "; ".join(remarks), transform=ax.transAxes, ha="left",
                va="top", fontsize=9, color="0.4")  # fmt: skip
    ax.legend(loc="upper right", ncols=3)


def _keep_span_above_noise(ax: Axes, min_span: float) -> None:
    """Widen the y axis to at least ``min_span`` (one audio sample, µs) around the data.

    Without drift the curve varies by floating-point noise only (1e-9 µs), which
    autoscaling would blow up into staircase steps that look like clock jumps.
    """
    lo, hi = ax.get_ylim()
    if hi - lo < min_span:
        mid = 0.5 * (lo + hi)
        ax.set_ylim(mid - min_span / 2, mid + min_span / 2)


def _draw_drift(ax: Axes, result: SyncResult, p: MatchedPulses | None) -> None:
    """Audio clock against the EMA clock, relative to the nominal rates from the first frame."""
    m = result.model
    s0 = m.seq_start
    off0 = m.segments[0].offset

    def rel_us(seq: np.ndarray, position: np.ndarray) -> np.ndarray:
        return (position - (off0 + (seq - s0) * m.nominal_ratio)) / m.audio_rate_hz * 1e6

    last = max(m.segments[-1].seq_end - 1, s0 + 1)
    if m.segments[-1].seq_end > 2**61:  # an open-ended segment: stop at the last edge
        last = int(p.seq.max()) if p is not None and len(p.seq) else s0 + int(m.frame_rate_hz)
    grid = np.linspace(s0, last, 400)
    ax.plot(
        _frame_time(result, grid),
        rel_us(grid, m.position(grid)),
        color=THRESHOLD_COLOR,
        lw=1.5,
        label=f"clock model ({result.quality.method}, {result.quality.drift_ppm:+.2f} ppm)",
    )
    if p is not None and len(p.seq):
        groups: list[tuple[np.ndarray, dict[str, Any]]] = [
            (p.used, {"marker": "o", "ms": 4, "color": OK_COLOR, "label": "fitted edges"}),
            (~p.used, {"marker": "x", "ms": 7, "mew": 1.5, "color": THRESHOLD_COLOR,
                       "label": "rejected edges"}),
        ]  # fmt: skip
        for sel, style_kw in groups:
            if sel.any():
                ax.plot(_frame_time(result, p.seq[sel]), rel_us(p.seq[sel], p.position[sel]),
                        ls="none", **style_kw)  # fmt: skip
    for seg in m.segments[1:]:
        ax.axvline(
            _frame_time(result, np.array([seg.seq_start]))[0],
            color="0.4",
            ls=":",
            lw=1,
            label="new clock segment" if seg is m.segments[1] else None,
        )
    _keep_span_above_noise(ax, 1e6 / m.audio_rate_hz)
    ax.set_ylabel("audio − EMA clock (µs)")
    ax.set_xlabel("EMA time (s from the first frame)")
    ax.set_title(
        f"drift against the nominal rates ({m.frame_rate_hz:g} Hz / {m.audio_rate_hz:g} Hz)",
        loc="left",
    )
    ax.legend(loc="best")


def _draw_edge(
    ax: Axes, result: SyncResult, p: MatchedPulses, resid: np.ndarray, signal: np.ndarray
) -> None:
    """The fitted edge nearest the middle of the trial, sample by sample."""
    edges = result.edges
    if edges is None or not p.used.any():
        note(ax, "no detected edge to show")
        return
    idx = np.flatnonzero(p.used)
    pick = int(idx[np.argmin(np.abs(p.position[idx] - np.median(p.position[idx])))])
    pos = float(p.position[pick])
    i0 = int(np.floor(pos))
    # a wide window for the band-limited curve, so its filter's edge effects stay off view
    lo, hi = max(i0 - 8 * _ZOOM_HALF, 0), min(i0 + 8 * _ZOOM_HALF + 1, len(signal))
    win = np.asarray(signal[lo:hi], np.float64)
    fine = resample_poly(win, _ZOOM_UP, 1)
    x_fine = lo - i0 + np.arange(len(fine)) / _ZOOM_UP
    show = np.abs(x_fine) <= _ZOOM_HALF + 1
    ax.plot(x_fine[show], fine[show], color="0.6", lw=1, label="band-limited curve")
    xs = np.arange(max(lo, i0 - _ZOOM_HALF), min(hi, i0 + _ZOOM_HALF + 2))
    ax.plot(xs - i0, signal[xs], "o", ms=4, color="0.15", label="audio samples")
    mid = edges.baseline + edges.polarity * edges.amplitude / 2
    ax.axhline(mid, color="0.4", ls=":", lw=1, label="mid level")
    ax.axvline(
        pos - i0,
        color=THRESHOLD_COLOR,
        lw=1.5,
        label=f"edge at {pos - i0:.3f} (sub-sample crossing)",
    )
    ax.plot(pos - i0, mid, "o", ms=8, mfc="none", mec=THRESHOLD_COLOR, mew=1.5)
    model_p = float(result.model.position(p.seq[pick]))
    ax.axvline(
        model_p - i0,
        color=OK_COLOR,
        ls="--",
        lw=1.2,
        label=f"model: frame {int(p.seq[pick])} ({resid[pick]:+.2f} µs)",
    )
    ax.set_xlim(-_ZOOM_HALF, _ZOOM_HALF + 1)
    ax.set_xlabel(f"audio samples from sample {i0} ({i0 / result.model.audio_rate_hz:.4f} s)")
    ax.set_ylabel("sync channel (full scale)")
    ax.set_title("one leading edge, close up", loc="left")
    ax.legend(loc="best", fontsize=8)


def _summary(ax: Axes, result: SyncResult) -> None:
    q, m = result.quality, result.model

    def us(v: float | None) -> str:
        return "n/a" if v is None else f"{v:.2f} µs"

    # offset rounded before +0.0 (which turns -0.0 into +0.0): no "-0.0000 ms"
    lines = [
        f"method          {q.method}",
        f"offset          {round(q.offset_s * 1e3, 4) + 0.0:+.4f} ms (frame {m.seq_start})",
        f"drift           {q.drift_ppm:+.3f} ppm",
        f"residual        RMS {us(q.residual_rms_us)}, max {us(q.residual_max_us)}",
        f"expected error  RMS {us(q.expected_rms_us)}, max {us(q.expected_max_us)}",
        f"pulses          {q.pulses_found} found, {q.pulses_expected} expected,",
        f"                {q.pulses_used} used, {q.pulses_rejected} rejected",
        f"segments        {len(m.segments)}",
        f"flags           {', '.join(q.flags) or 'none'}",
    ]
    text_block(ax, lines, monospace=True)


def sync_figure(result: SyncResult, sync_signal: np.ndarray, *, title: str = "sync") -> Figure:
    """Residuals over time, the drift line and one edge up close.

    Parameters
    ----------
    result : SyncResult
        From :func:`emacap.sync.synchronize` (``result.pulses`` holds the fitted edges).
    sync_signal : (n,) float
        The sync channel the edges were detected on, full scale ±1.
    title : str
        What is being aligned (file names); the method, drift and residuals are appended.

    Returns
    -------
    Figure
    """
    q = result.quality
    p = result.pulses
    resid = p.residual_us(result.model) if p is not None else np.zeros(0)
    with style():
        fig = new_figure(DEFAULT_SIZE_IN)
        gs = fig.add_gridspec(3, 2, height_ratios=[1.0, 1.0, 1.2], width_ratios=[1.6, 1.0])
        ax_res, ax_edge = fig.add_subplot(gs[0, :]), fig.add_subplot(gs[2, 0])
        if p is None:
            note(ax_res, "no sync pulse matched a pulse frame")
            note(ax_edge, "no detected edge to show")
        else:
            _draw_residuals(ax_res, result, p, resid)
            _draw_edge(ax_edge, result, p, resid, np.asarray(sync_signal))
        _draw_drift(fig.add_subplot(gs[1, :]), result, p)
        _summary(fig.add_subplot(gs[2, 1]), result)
        rms = "n/a" if q.residual_rms_us is None else f"{q.residual_rms_us:.2f}"
        mx = "n/a" if q.residual_max_us is None else f"{q.residual_max_us:.2f}"
        fig.suptitle(
            f"{title}: sync by {q.method}, drift {q.drift_ppm:+.2f} ppm, "
            f"residual RMS {rms} µs, max {mx} µs"
        )
    return fig
