"""What the interactive views draw, computed from numbers alone (no Qt, no I/O).

Positions are mm in the recording's frame; the views expect the head or
occlusal frame (x anterior, y left, z up), where the midsagittal view is the
x–z plane and the coronal view the y–z plane. Sensors are recognised by name
(with the usual lab aliases: ``TR`` is the tongue dorsum, ``JAW`` the lower
incisor …, see :func:`emacap.sensors.canonical_name`); a name
that is not recognised is still drawn as a dot with its own label, it just
takes no part in a contour.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..model import ChannelRole, SensorLayout

if TYPE_CHECKING:
    from ..acquisition.monitor import MonitorSnapshot
    from ..calibration.qa import PairRigidity, QaReport

__all__ = [
    "TONGUE",
    "LIPS",
    "JAW",
    "LATERAL",
    "SensorGroups",
    "StatusRow",
    "catmull_rom",
    "contour",
    "trail",
    "speech_channel",
    "level_dbfs",
    "place_labels",
    "palate_warning",
    "status_from_qa",
    "status_from_snapshot",
]

#: Midsagittal tongue sensors, posterior to anterior (the contour's order).
TONGUE = ("TD", "TB", "TT")
#: Upper lip, lip corner (right, else left), lower lip: the lip outline, top to bottom.
LIPS = ("UL", ("LC", "LCL"), "LL")
#: Jaw side (left, else right) to lower incisor: the jaw line, posterior to anterior.
JAW = (("LJ", "RJ"), "LI")
#: Sensors off the midline: drawn in the coronal view.
LATERAL = ("BL", "BR", "LC", "LCL", "LJ", "RJ")
#: Lateral sensors left out of the midsagittal view (the tongue's sides would sit
#: on the contour; lip corners and jaw sides stay, as the lip and jaw lines' ends).
OFF_MIDSAGITTAL = ("BL", "BR")
#: A level at or above this (dB re full scale) is clipping.
CLIP_DBFS = -0.1
#: A palate trace shorter than this (mm, along the contour) covers too little of the
#: palate to draw the tongue against (a hard palate is 40-50 mm from the incisors back).
PALATE_MIN_MM = 30.0


@dataclass(frozen=True)
class SensorGroups:
    """Which channels of a layout play which part in the views (0-based indices).

    ``labels`` are the layout's names, or ``Ch{i+1}`` for an empty one; unused
    channels are in none of the groups and not drawn.
    """

    labels: tuple[str, ...]
    drawn: tuple[int, ...]
    references: tuple[int, ...]
    tongue: tuple[int, ...]
    lips: tuple[int, ...]
    jaw: tuple[int, ...]
    lateral: tuple[int, ...]
    midsagittal: tuple[int, ...]

    @classmethod
    def of(cls, layout: SensorLayout) -> SensorGroups:
        labels = tuple(c.name.strip() or f"Ch{i + 1}" for i, c in enumerate(layout.channels))
        canon = {c.canonical: i for i, c in enumerate(layout.channels)}
        canon.pop(None, None)

        def pick(names: Sequence[str | tuple[str, ...]]) -> tuple[int, ...]:
            # a tuple is a choice: the first of its sensors the layout has
            found = (next((canon[m] for m in ((n,) if isinstance(n, str) else n) if m in canon), None)
                     for n in names)  # fmt: skip
            return tuple(c for c in found if c is not None)

        drawn = tuple(i for i, c in enumerate(layout.channels) if c.role is not ChannelRole.UNUSED)
        return cls(
            labels,
            drawn,
            tuple(layout.references),
            pick(TONGUE),
            pick(LIPS),
            pick(JAW),
            pick(LATERAL),
            tuple(c for c in drawn if c not in pick(OFF_MIDSAGITTAL)),
        )


def catmull_rom(points: np.ndarray, samples: int = 16) -> np.ndarray:
    """A smooth curve through ``points`` ((n, 2), in order), centripetal Catmull–Rom.

    The curve passes through every point; ``samples`` points per segment.
    Rows with NaN are skipped; fewer than two points give what is left.
    """
    p = np.asarray(points, np.float64)
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) < 2:
        return p
    if len(p) == 2:
        return np.linspace(p[0], p[1], samples + 1)
    # Mirrored end points make the curve start and end at the first and last sensor.
    ext = np.vstack([2 * p[0] - p[1], p, 2 * p[-1] - p[-2]])
    out = []
    u = np.linspace(0.0, 1.0, samples, endpoint=False)[:, None]
    for k in range(1, len(ext) - 2):
        p0, p1, p2, p3 = ext[k - 1], ext[k], ext[k + 1], ext[k + 2]
        # Centripetal knots (alpha 0.5) never loop or cusp between close sensors.
        d01, d12, d23 = (max(float(np.linalg.norm(q - r)) ** 0.5, 1e-6)
                         for q, r in ((p1, p0), (p2, p1), (p3, p2)))  # fmt: skip
        t0, t1 = 0.0, d01
        t2, t3 = t1 + d12, t1 + d12 + d23
        t = t1 + u * (t2 - t1)
        a1 = (t1 - t) / (t1 - t0) * p0 + (t - t0) / (t1 - t0) * p1
        a2 = (t2 - t) / (t2 - t1) * p1 + (t - t1) / (t2 - t1) * p2
        a3 = (t3 - t) / (t3 - t2) * p2 + (t - t2) / (t3 - t2) * p3
        b1 = (t2 - t) / (t2 - t0) * a1 + (t - t0) / (t2 - t0) * a2
        b2 = (t3 - t) / (t3 - t1) * a2 + (t - t1) / (t3 - t1) * a3
        out.append((t2 - t) / (t2 - t1) * b1 + (t - t1) / (t2 - t1) * b2)
    out.append(p[-1:])
    return np.vstack(out)


def contour(
    frame: np.ndarray, channels: Sequence[int], axes: tuple[int, int] = (0, 2), *, smooth: bool = True
) -> np.ndarray:
    """The curve through ``channels`` of one frame ((n_ch, 3) mm) in plane ``axes``:
    a spline, or with ``smooth=False`` straight segments (lips and jaw: two or three
    sensors on different tissues, which a spline would bend into shapes they are not)."""
    if not channels:
        return np.zeros((0, 2))
    pts = frame[list(channels)][:, list(axes)]
    return catmull_rom(pts) if smooth else pts[np.isfinite(pts).all(axis=1)]


def trail(positions: np.ndarray, index: int, length: int) -> np.ndarray:
    """The last ``length`` frames up to and including ``index`` of (n, n_ch, 3) positions."""
    lo = max(0, index - length + 1)
    return positions[lo : index + 1]


def place_labels(
    anchors: np.ndarray,
    sizes: np.ndarray,
    marker_px: float = 11.0,
    bounds: tuple[float, float, float, float] | None = None,
) -> np.ndarray:
    """Where to put each label so that no two overlap, nor a label and a marker.

    ``anchors`` (n, 2): the labelled points, pixels (x right, y down; NaN: not
    shown); ``sizes`` (n, 2): each label's width and height, pixels. Returns the
    labels' top-left corners (n, 2), pixels (NaN where the anchor is). Each label
    takes, in turn, the first place free of the labels placed before it and of
    every marker (a ``marker_px`` square on each anchor): right above its point,
    right below, left above, left below, then the same four stacked one label
    height further out, up to 6 times; where none is free, the one overlapping
    least. Labels of coinciding points (LMA and RMA seen from the side) stack.
    ``bounds`` (x0, y0, x1, y1 px): the view; a label's part outside it counts as
    overlap (it would be cut off).
    """
    pts = np.asarray(anchors, np.float64).reshape(-1, 2)
    wh = np.asarray(sizes, np.float64).reshape(-1, 2)
    out = np.full_like(pts, np.nan)
    r = marker_px / 2.0
    shown = np.flatnonzero(np.isfinite(pts).all(axis=1))
    # boxes x0, y0, x1, y1: every marker, then each label as it is placed
    taken = np.empty((len(shown) * 2, 4))
    taken[: len(shown)] = np.hstack([pts[shown] - r, pts[shown] + r])
    m = len(shown)
    # every label's 28 places, ring by ring (right above, right below, left above,
    # left below, then one label height further out): (n, 28, 4)
    px, py = pts[:, :1, None], pts[:, 1:, None]
    w, h = wh[:, :1, None], wh[:, 1:, None]
    dy = np.arange(7)[None, :, None] * (h + 1.0)
    x0 = np.concatenate([px + r, px + r, px - r - w, px - r - w] * 1, axis=2) + 0 * dy
    y0 = np.concatenate([py - r - h - dy, py + r + dy, py - r - h - dy, py + r + dy], axis=2)
    x0, y0 = x0.reshape(len(pts), -1), y0.reshape(len(pts), -1)
    cand = np.stack([x0, y0, x0 + wh[:, :1], y0 + wh[:, 1:]], axis=2)
    for i in shown:
        boxes, t = cand[i], taken[:m]
        ow = np.minimum(boxes[:, None, 2], t[:, 2]) - np.maximum(boxes[:, None, 0], t[:, 0])
        oh = np.minimum(boxes[:, None, 3], t[:, 3]) - np.maximum(boxes[:, None, 1], t[:, 1])
        overlap = (np.maximum(ow, 0) * np.maximum(oh, 0)).sum(axis=1)
        if bounds is not None:
            bx0, by0, bx1, by1 = bounds
            iw = np.minimum(boxes[:, 2], bx1) - np.maximum(boxes[:, 0], bx0)
            ih = np.minimum(boxes[:, 3], by1) - np.maximum(boxes[:, 1], by0)
            inside = np.maximum(iw, 0) * np.maximum(ih, 0)
            overlap = overlap + (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]) - inside
        best = boxes[int(np.argmax(overlap == 0.0)) if (overlap == 0.0).any() else int(np.argmin(overlap))]
        taken[m] = best
        m += 1
        out[i] = best[:2]
    return out


def palate_warning(xz: np.ndarray | None) -> str | None:
    """A warning when the palate contour ((m, 2) x, z mm) is shorter than
    :data:`PALATE_MIN_MM` along its length, else None (no contour: None, nothing to warn of)."""
    if xz is None or len(xz) < 2:
        return None
    p = np.asarray(xz, np.float64)
    p = p[np.isfinite(p).all(axis=1)]
    length = float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0
    if length >= PALATE_MIN_MM:
        return None
    return (f"palate trace only {length:.0f} mm long (under {PALATE_MIN_MM:.0f} mm): "
            "trace the palate again, from the incisors back")  # fmt: skip


def speech_channel(n_channels: int, sync_channel: int | None) -> int:
    """The audio channel to show: the first one that is not the sync pulse."""
    for c in range(n_channels):
        if c != sync_channel:
            return c
    return 0


def level_dbfs(samples: np.ndarray) -> float:
    """Peak level of ``samples`` (full scale 1.0) in dB re full scale; -inf for silence."""
    if samples.size == 0:
        return float("-inf")
    peak = float(np.nanmax(np.abs(samples)))
    return 20.0 * float(np.log10(peak)) if peak > 0 else float("-inf")


@dataclass(frozen=True)
class StatusRow:
    """One line of the sensor status table. ``level``: ``ok``, ``warn`` or ``fail``."""

    name: str
    role: str
    rms: float
    dropout_pct: float
    level: str
    note: str = ""


def _level(rms: float, dropout: float, rms_limit: float, dropout_limit: float, bad: bool) -> str:
    if bad or dropout >= 50.0:
        return "fail"
    if (np.isfinite(rms) and rms > rms_limit) or dropout > dropout_limit:
        return "warn"
    return "ok"


def _rigidity_rows(pairs: Sequence[PairRigidity], loose: str | None) -> list[StatusRow]:
    rows = [
        StatusRow(f"{p.a}–{p.b}", "rigidity", float("nan"), float("nan"),
                  "fail" if p.flagged else "ok", f"{p.mean_mm:.1f} ± {p.std_mm:.2f} mm")
        for p in pairs
    ]  # fmt: skip
    if loose:
        rows.append(StatusRow(loose, "reference", float("nan"), float("nan"), "fail", "came loose"))
    return rows


def status_from_qa(report: QaReport) -> list[StatusRow]:
    """Rows from an offline :class:`~emacap.calibration.qa.QaReport` (a file's QA)."""
    st = report.settings
    rows = [
        StatusRow(s.name, s.role, s.rms_median, s.dropout_pct,
                  _level(s.rms_median, s.dropout_pct, st.rms_threshold, st.dropout_max_pct,
                         s.rms_over_pct > st.rms_max_pct))
        for s in report.sensors
        if s.role != "unused"
    ]  # fmt: skip
    return rows + _rigidity_rows(report.rigidity, report.loose_sensor)


def status_from_snapshot(
    snap: MonitorSnapshot, rms_threshold: float = 25.0, dropout_max_pct: float = 5.0
) -> list[StatusRow]:
    """Rows from the live :meth:`emacap.acquisition.monitor.QaMonitor.snapshot`
    (thresholds: the monitor's ``rms_threshold`` and the offline dropout limit, %)."""
    rows = [
        StatusRow(s.name, s.role, s.rms_median, s.dropout_pct,
                  _level(s.rms_median, s.dropout_pct, rms_threshold, dropout_max_pct, s.lost),
                  "lost" if s.lost else "rms high" if s.rms_high else "")
        for s in snap.sensors
    ]  # fmt: skip
    return rows + _rigidity_rows(snap.rigidity, snap.loose_sensor)
