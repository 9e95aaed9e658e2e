"""The QA figure: per-sensor dropout and rms against their thresholds, and reference rigidity.

It draws a :class:`~emacap.calibration.QaReport`; the reference distances over
time are recomputed from the recording for exactly the pairs the report judged.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from ..calibration import QaReport
from ..model import Recording
from ._figure import (
    DEFAULT_SIZE_IN,
    OK_COLOR,
    THRESHOLD_COLOR,
    decimate_line,
    new_figure,
    note,
    style,
)

__all__ = ["qa_figure", "reference_distances"]

_STATUS_COLOR = {"ok": "#2ca02c", "warn": "#e08a00", "fail": "#d62728"}
#: Issues listed under the plots; the rest are counted.
_MAX_ISSUES = 6


def reference_distances(rec: Recording, report: QaReport) -> list[tuple[str, str, np.ndarray]]:
    """Distance over time of each reference pair in ``report.rigidity``.

    Returns
    -------
    list of (a, b, distance)
        Sensor names and the (n,) float64 distance, mm (NaN where either is untracked).
    """
    out = []
    pos = rec.frames.positions
    for p in report.rigidity:
        a, b = rec.layout.index(p.a), rec.layout.index(p.b)
        d = np.linalg.norm(pos[:, a].astype(np.float64) - pos[:, b], axis=1)
        out.append((p.a, p.b, d))
    return out


def _bars(
    ax: Axes,
    report: QaReport,
    values: Sequence[float],
    threshold: float,
    *,
    title: str,
    ylabel: str,
    threshold_label: str,
    missing: str | None = None,
) -> None:
    """One bar per sensor; red over ``threshold``; ``missing``: why there is nothing to show."""
    if missing is not None:
        note(ax, f"{title}: {missing}")
        return
    v = np.asarray(values, np.float64)
    names = [s.name for s in report.sensors]
    x = np.arange(len(names))
    over = np.nan_to_num(v) > threshold
    bars = ax.bar(x, np.nan_to_num(v), color=np.where(over, THRESHOLD_COLOR, OK_COLOR), width=0.7)
    for bar, s in zip(bars, report.sensors, strict=True):
        if s.role == "reference":
            bar.set_hatch("///")
            bar.set_edgecolor("white")
    if len(names) <= 10:
        ax.bar_label(bars, fmt="%.1f", fontsize=8, padding=2)
    elif not over.any() and np.nanmax(v) == 0:
        ax.text(0.5, 0.5, "0 for every sensor", transform=ax.transAxes, ha="center", color="0.4")
    ax.axhline(threshold, color=THRESHOLD_COLOR, ls="--", lw=1, label=threshold_label)
    top = max(float(np.nanmax(v)), threshold)
    ax.set_ylim(0, 1.25 * top if top > 0 else 1.0)
    ax.set_xticks(x, names, rotation=90 if len(names) > 10 else 0)
    ax.set_title(title, loc="left")
    ax.set_ylabel(ylabel)
    ax.grid(axis="x", visible=False)
    ax.legend(loc="upper right")


def _draw_rigidity(ax: Axes, rec: Recording, report: QaReport) -> None:
    pairs = reference_distances(rec, report)
    if not pairs:
        note(ax, "no reference sensor pairs (the layout names fewer than two references)")
        return
    lim = report.settings.rigidity_max_std_mm
    t = np.arange(len(rec.frames)) / rec.rate_hz
    ax.axhspan(
        -lim, lim, color=OK_COLOR, alpha=0.1, lw=0, label=f"±{lim:g} mm (rigidity limit, std)"
    )
    for (a, b, d), p in zip(pairs, report.rigidity, strict=True):
        ax.plot(
            *decimate_line(t, d - p.mean_mm),
            lw=1.4 if p.flagged else 0.8,
            label=f"{a}–{b}: {p.mean_mm:.1f} mm ± {p.std_mm:.2f}"
            + (" (not rigid)" if p.flagged else ""),
        )
        if p.flagged and p.change_at_s is not None:
            ax.plot(p.change_at_s, 0.0, "v", ms=8, color="black")
    if report.loose_at_s is not None:
        who = report.loose_sensor or "a reference sensor"
        ax.axvline(report.loose_at_s, color=THRESHOLD_COLOR, lw=2)
        ax.annotate(
            f"{who} came loose at {report.loose_at_s:.2f} s",
            (report.loose_at_s, 1.0),
            xycoords=("data", "axes fraction"),
            xytext=(6, -4),
            textcoords="offset points",
            va="top",
            color=THRESHOLD_COLOR,
            weight="bold",
            bbox={"fc": "white", "ec": "none", "alpha": 0.85},
        )
    ax.set_xlim(0, max(report.duration_s, 1.0 / rec.rate_hz))
    lo, hi = ax.get_ylim()
    ax.set_ylim(lo - 0.3 * (hi - lo), hi)  # room for the legend below the traces
    ax.set_xlabel("time (s)")
    ax.set_ylabel("distance − mean (mm)")
    ax.set_title("reference sensor distances (skull-fixed: should stay constant)", loc="left")
    ax.legend(loc="lower left", ncols=min(4, len(pairs) + 1))


def _draw_issues(ax: Axes, report: QaReport) -> None:
    ax.axis("off")
    issues = report.issues or [("ok", "no issues")]
    shown = issues[:_MAX_ISSUES]
    step = 1.0 / (_MAX_ISSUES + 1)
    for k, (lvl, msg) in enumerate(shown):
        ax.text(
            0.0,
            1.0 - k * step,
            f"{lvl.upper():4}  {msg}",
            transform=ax.transAxes,
            va="top",
            ha="left",
            color=_STATUS_COLOR.get(lvl, "black"),
            family="monospace",
            fontsize=9,
        )
    if len(issues) > len(shown):
        ax.text(
            0.0,
            1.0 - len(shown) * step,
            f"… and {len(issues) - len(shown)} more (emacap qa prints them all)",
            transform=ax.transAxes,
            va="top",
            ha="left",
            color="0.4",
            fontsize=9,
        )


def qa_figure(rec: Recording, report: QaReport, *, title: str | None = None) -> Figure:
    """Bars of per-sensor dropout and rms against the report's thresholds, and rigidity.

    Top row: dropout (% of frames), median device rms and the share of frames
    above the rms threshold, one bar per sensor (red: over the limit; hatched:
    reference sensors). Middle: each reference pair's distance minus its mean
    over time, mm, with the moment a sensor came loose marked. Bottom: the
    report's issues.

    Parameters
    ----------
    rec : Recording
        The recording the report was made from (same layout and frames).
    report : QaReport
        From :func:`emacap.calibration.qa_report`.
    title : str, optional
        Default: ``QA <file>: <STATUS>`` with the trial's length.

    Returns
    -------
    Figure
    """
    st = report.settings
    s = report.sensors
    # mview and EST files store no fit residual: rms is NaN throughout
    no_rms = None if np.isfinite([x.rms_median for x in s]).any() else "the file stores no rms"
    with style():
        fig = new_figure(DEFAULT_SIZE_IN)
        gs = fig.add_gridspec(3, 3, height_ratios=[1.3, 1.45, 0.45])
        panels = [
            # values, threshold, title, y label, threshold label, why nothing to show
            ([x.dropout_pct for x in s], st.dropout_max_pct, "dropout", "% of frames untracked",
             f"limit {st.dropout_max_pct:g}%", None),
            ([x.rms_median for x in s], st.rms_threshold, "median rms", "device rms",
             f"bad-sample rms {st.rms_threshold:g}", no_rms),
            ([x.rms_over_pct for x in s], st.rms_max_pct, f"frames with rms > {st.rms_threshold:g}",
             "% of tracked frames", f"limit {st.rms_max_pct:g}%", no_rms),
        ]  # fmt: skip
        for col, (values, limit, name, ylabel, label, missing) in enumerate(panels):
            _bars(fig.add_subplot(gs[0, col]), report, values, limit, title=name,
                  ylabel=ylabel, threshold_label=label, missing=missing)  # fmt: skip
        _draw_rigidity(fig.add_subplot(gs[1, :]), rec, report)
        _draw_issues(fig.add_subplot(gs[2, :]), report)
        name = Path(report.source).name if report.source else "trial"
        fig.suptitle(
            title
            or f"QA {name}: {report.status.upper()}  ({report.n_frames} frames, "
            f"{report.duration_s:.2f} s at {report.rate_hz:g} Hz)",
            color=_STATUS_COLOR[report.status],
            weight="bold",
        )
    return fig
