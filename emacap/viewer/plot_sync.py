"""The sync figure: pulse-fit residuals, clock drift and one edge up close.

It draws a :class:`~emacap.sync.SyncResult` (``docs/sync.md``): each detected
leading edge is paired with the pulse frame (``seq % P == 0``) the fitted
clock model puts nearest to it, as :func:`emacap.sync.synchronize` did when it
matched them, and its residual is the edge's audio position minus the model's
position of that frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from scipy.signal import resample_poly

from ..sync import SyncResult
from ._figure import (
    DEFAULT_SIZE_IN,
    OK_COLOR,
    THRESHOLD_COLOR,
    new_figure,
    note,
    style,
    text_block,
)

__all__ = ["PulseResiduals", "pulse_residuals", "sync_figure"]

#: An edge further than this (pulse periods) from its nearest pulse frame is unmatched;
#: the same tolerance :func:`emacap.sync.pulses.match_edges` applies after its first fit.
_MATCH_TOL = 0.25
#: Edge close-up: samples shown either side of the crossing, and the upsampling of the
#: band-limited curve drawn through them.
_ZOOM_HALF = 6
_ZOOM_UP = 16


@dataclass(frozen=True)
class PulseResiduals:
    """Detected edges against the fitted clock model.

    Attributes
    ----------
    positions : (k,) float64
        Edge positions, audio samples (sub-sample).
    seq : (k,) int64
        The pulse frame each edge is paired with (nearest multiple of the period).
    residual_us : (k,) float64
        Edge position minus model position of ``seq``, µs.
    matched : (k,) bool
        The edge lies within a quarter period of a pulse frame inside the model's
        seq range (unmatched edges: audio recorded before/after the EMA, glitches).
    """

    positions: np.ndarray
    seq: np.ndarray
    residual_us: np.ndarray
    matched: np.ndarray


def pulse_residuals(result: SyncResult, pulse_period: int) -> PulseResiduals:
    """Pair each detected edge with its nearest pulse frame under ``result.model``.

    Parameters
    ----------
    result : SyncResult
    pulse_period : int
        Frames between pulses ``P``.
    """
    m = result.model
    pos = np.zeros(0) if result.edges is None else np.asarray(result.edges.positions, np.float64)
    q = m.seq_at(pos) / pulse_period
    k = np.round(np.nan_to_num(q))
    seq = (k * pulse_period).astype(np.int64)
    matched = (
        np.isfinite(q) & (np.abs(q - k) <= _MATCH_TOL) & (seq >= m.seq_start) & (seq < m.seq_end)
    )
    resid = (pos - m.position(seq)) / m.audio_rate_hz * 1e6
    return PulseResiduals(pos, seq, resid, matched)


def _frame_time(result: SyncResult, seq: np.ndarray) -> np.ndarray:
    """EMA time, s from the model's first frame."""
    return (seq - result.model.seq_start) / result.model.frame_rate_hz


def _draw_residuals(ax: Axes, result: SyncResult, pr: PulseResiduals) -> None:
    q = result.quality
    ok = pr.matched
    if not ok.any():
        note(ax, "no sync pulse matched a pulse frame")
        return
    t = _frame_time(result, pr.seq[ok])
    y = pr.residual_us[ok]
    ax.axhline(0.0, color="0.3", lw=0.8)
    if q.residual_rms_us is not None:
        r = q.residual_rms_us
        ax.axhspan(-r, r, color=OK_COLOR, alpha=0.12, lw=0, label=f"±RMS {r:.2f} µs")
    ax.plot(t, y, "o-", ms=4, lw=0.6, color=OK_COLOR, label="edge − model")
    # head room above the points for the legend
    top = max(float(np.abs(y).max()), q.residual_rms_us or 0.0, 1e-3)
    ax.set_ylim(-1.15 * top, 1.9 * top)
    ax.set_ylabel("residual (µs)")
    ax.set_xlabel("EMA time (s from the first frame)")
    ax.set_title("pulse-fit residuals", loc="left")
    n_un = int((~ok).sum())
    if n_un:
        ax.text(
            0.99,
            0.02,
            f"{n_un} edge(s) outside the EMA span or unmatched (not shown)",
            transform=ax.transAxes,
            ha="right",
            va="bottom",
            fontsize=9,
            color="0.4",
        )
    ax.legend(loc="upper right", ncols=2)


def _draw_drift(ax: Axes, result: SyncResult, pr: PulseResiduals) -> None:
    """Audio clock against the EMA clock, relative to the nominal rates from the first frame."""
    m = result.model
    s0 = m.seq_start
    off0 = m.segments[0].offset

    def rel_us(seq: np.ndarray, position: np.ndarray) -> np.ndarray:
        return (position - (off0 + (seq - s0) * m.nominal_ratio)) / m.audio_rate_hz * 1e6

    last = max(m.segments[-1].seq_end - 1, s0 + 1)
    if m.segments[-1].seq_end > 2**61:  # an open-ended segment: stop at the last edge
        last = int(pr.seq[pr.matched].max()) if pr.matched.any() else s0 + int(m.frame_rate_hz)
    grid = np.linspace(s0, last, 400)
    ax.plot(
        _frame_time(result, grid),
        rel_us(grid, m.position(grid)),
        color=THRESHOLD_COLOR,
        lw=1.5,
        label=f"clock model ({result.quality.method}, {result.quality.drift_ppm:+.2f} ppm)",
    )
    ok = pr.matched
    if ok.any():
        ax.plot(
            _frame_time(result, pr.seq[ok]),
            rel_us(pr.seq[ok], pr.positions[ok]),
            "o",
            ms=4,
            color=OK_COLOR,
            label="detected edges",
        )
    for seg in m.segments[1:]:
        ax.axvline(
            _frame_time(result, np.array([seg.seq_start]))[0],
            color="0.4",
            ls=":",
            lw=1,
            label="new clock segment" if seg is m.segments[1] else None,
        )
    ax.set_ylabel("audio − EMA clock (µs)")
    ax.set_xlabel("EMA time (s from the first frame)")
    ax.set_title(
        f"drift against the nominal rates ({m.frame_rate_hz:g} Hz / {m.audio_rate_hz:g} Hz)",
        loc="left",
    )
    ax.legend(loc="best")


def _draw_edge(ax: Axes, result: SyncResult, pr: PulseResiduals, signal: np.ndarray) -> None:
    """The matched edge nearest the middle of the trial, sample by sample."""
    edges = result.edges
    if edges is None or not pr.matched.any():
        note(ax, "no detected edge to show")
        return
    idx = np.flatnonzero(pr.matched)
    pick = int(idx[np.argmin(np.abs(pr.positions[idx] - np.median(pr.positions[idx])))])
    p = float(pr.positions[pick])
    i0 = int(np.floor(p))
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
        p - i0, color=THRESHOLD_COLOR, lw=1.5, label=f"edge at {p - i0:.3f} (sub-sample crossing)"
    )
    ax.plot(p - i0, mid, "o", ms=8, mfc="none", mec=THRESHOLD_COLOR, mew=1.5)
    model_p = float(result.model.position(pr.seq[pick]))
    ax.axvline(
        model_p - i0,
        color=OK_COLOR,
        ls="--",
        lw=1.2,
        label=f"model: frame {int(pr.seq[pick])} ({pr.residual_us[pick]:+.2f} µs)",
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


def sync_figure(
    result: SyncResult,
    sync_signal: np.ndarray,
    *,
    pulse_period: int,
    title: str = "sync",
) -> Figure:
    """Residuals over time, the drift line and one edge up close.

    Parameters
    ----------
    result : SyncResult
        From :func:`emacap.sync.synchronize`.
    sync_signal : (n,) float
        The sync channel the edges were detected on, full scale ±1.
    pulse_period : int
        Frames between pulses ``P`` (the one ``synchronize`` used).
    title : str
        What is being aligned (file names); the method, drift and residuals are appended.

    Returns
    -------
    Figure
    """
    q = result.quality
    pr = pulse_residuals(result, pulse_period)
    with style():
        fig = new_figure(DEFAULT_SIZE_IN)
        gs = fig.add_gridspec(3, 2, height_ratios=[1.0, 1.0, 1.2], width_ratios=[1.6, 1.0])
        _draw_residuals(fig.add_subplot(gs[0, :]), result, pr)
        _draw_drift(fig.add_subplot(gs[1, :]), result, pr)
        _draw_edge(fig.add_subplot(gs[2, 0]), result, pr, np.asarray(sync_signal))
        _summary(fig.add_subplot(gs[2, 1]), result)
        rms = "n/a" if q.residual_rms_us is None else f"{q.residual_rms_us:.2f}"
        mx = "n/a" if q.residual_max_us is None else f"{q.residual_max_us:.2f}"
        fig.suptitle(
            f"{title}: sync by {q.method}, drift {q.drift_ppm:+.2f} ppm, "
            f"residual RMS {rms} µs, max {mx} µs"
        )
    return fig
