"""Per-trial sensor quality report.

:func:`qa_report` looks at one recording, as captured (device frame) or already
head-corrected, and answers the operator's questions in a few lines:

* is any sensor badly tracked: its fit residual (``rms``) above a threshold too
  often, or missing (dropout) too often?
* are the reference sensors still rigid with each other? The distance between
  two sensors glued to the skull does not change; its standard deviation over
  the trial is flagged above 0.5 mm, and the moment a sensor came loose is
  located as the best single step in those distances;
* does any sensor jump faster than a tongue or lip can move?
* are two sensors swapped or mislabelled? In a head frame (x anterior, y left,
  z up), the tongue tip lies anterior of the blade, the blade anterior of the
  dorsum, the upper lip above the lower lip and the left blade sensor left of
  the right one.

The frame for the anatomy checks is the one the data is in
(``recording.info.frame``): occlusal and NormPos data are judged on their own
axes (so a biteplate given in the wrong order, which turns the data upside
down, fails "UL above LL"; the references are checked too: UI anterior of
both mastoids, LMA left of RMA). Device- and head-frame data get a per-frame
frame built from the ``UI``, ``LMA`` and ``RMA`` references (origin at UI, y
from the right to the left mastoid, x from the mastoid midpoint towards UI).
That frame is tilted from the occlusal plane by roughly 10–20°, which is
harmless for these centimetre-scale orderings.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ..errors import CalibrationError, UsageError
from ..kinematics import span_frames, speed
from ..model import ChannelRole, FrameBlock, Recording, SensorLayout
from ..recording_info import CoordinateFrame
from .rigid import check_spread

__all__ = [
    "QaSettings",
    "SensorQa",
    "PairRigidity",
    "AnatomyCheck",
    "QaReport",
    "qa_report",
    "best_step",
    "reference_rigidity",
    "frozen_sensors",
    "articulators_as_references",
    "ANATOMY_RULES",
]

#: (sensor, other, axis, relation): ``sensor`` has the larger coordinate on ``axis``.
#: Sensors by their canonical names (:data:`emacap.sensors.SENSORS`), found by alias too.
ANATOMY_RULES: tuple[tuple[str, str, int, str], ...] = (
    ("TT", "TB", 0, "anterior of"),
    ("TB", "TD", 0, "anterior of"),
    ("UL", "LL", 2, "above"),
    ("BL", "BR", 1, "left of"),
    ("LCL", "LC", 1, "left of"),  # LC is the right lip corner (Medina et al.)
    ("UI", "LMA", 0, "anterior of"),
    ("UI", "RMA", 0, "anterior of"),
    ("LMA", "RMA", 1, "left of"),
)
#: The references a frame is rebuilt from when the data has no anatomical axes;
#: rules between them hold in that frame by construction, so they are not checked there.
_FRAME_REFS = frozenset({"UI", "NAS", "LMA", "RMA"})


@dataclass(frozen=True)
class QaSettings:
    """Thresholds of the report (all configurable, all recorded in it).

    Attributes
    ----------
    rms_threshold : float
        Device fit residual above which a sample counts as badly tracked (AG501 rms units).
    rms_max_pct : float
        A sensor is flagged when more than this percentage of its tracked samples is above.
    dropout_max_pct : float
        Flag a sensor missing in more than this percentage of frames.
    rigidity_max_std_mm : float
        Flag a reference pair whose distance varies more than this (std, mm).
    max_speed_mm_s : float
        Faster than any articulator (tongue tip peaks near 0.5 m/s), mm/s.
    anatomy_ok_fraction, anatomy_fail_fraction : float
        An anatomy rule holding in fewer than these fractions of frames is a warning / failure.
    frozen_max_mm : float
        A sensor whose tracked positions span no more than this on every axis (max − min,
        mm) over the trial is frozen: no sensor on a head stays still to a nanometre.
    """

    rms_threshold: float = 25.0
    rms_max_pct: float = 5.0
    dropout_max_pct: float = 5.0
    rigidity_max_std_mm: float = 0.5
    max_speed_mm_s: float = 1000.0
    anatomy_ok_fraction: float = 0.9
    anatomy_fail_fraction: float = 0.5
    frozen_max_mm: float = 1e-6


@dataclass
class SensorQa:
    """Tracking quality of one sensor. Times in s from the trial start."""

    name: str
    channel: int  #: 1-based, as AG501 ``ChN``
    role: str
    dropout_pct: float
    rms_median: float
    rms_over_pct: float
    max_speed_mm_s: float
    spikes: int
    spike_times_s: list[float] = field(default_factory=list)


@dataclass
class PairRigidity:
    """Distance between two reference sensors over the trial, mm."""

    a: str
    b: str
    mean_mm: float
    std_mm: float
    flagged: bool
    change_at_s: float | None = None
    step_mm: float | None = None


@dataclass
class AnatomyCheck:
    """One anatomical ordering rule and how often it held."""

    rule: str
    fraction: float
    frames: int
    status: str  #: "ok", "warn" or "fail"


@dataclass
class QaReport:
    """Everything :func:`qa_report` found about one trial."""

    source: str | None
    n_frames: int
    rate_hz: float
    duration_s: float
    sensors: list[SensorQa]
    rigidity: list[PairRigidity]
    loose_sensor: str | None
    loose_at_s: float | None
    anatomy: list[AnatomyCheck]
    anatomy_frame: str
    head_valid_pct: float | None  #: None: no reference sensors to correct with
    issues: list[tuple[str, str]]  #: (level "warn" | "fail", message)
    settings: QaSettings

    @property
    def status(self) -> str:
        """``"fail"``, ``"warn"`` or ``"ok"``: the worst issue."""
        levels = {lvl for lvl, _ in self.issues}
        return "fail" if "fail" in levels else "warn" if "warn" in levels else "ok"

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["status"] = self.status
        d["issues"] = [{"level": lvl, "message": m} for lvl, m in self.issues]
        return d

    def to_text(self) -> str:
        """A readable report: verdict, issues, then the per-sensor table."""
        name = self.source or "trial"
        correctable = (
            "no reference sensors"
            if self.head_valid_pct is None
            else f"head-correctable {self.head_valid_pct:.1f}% of frames"
        )
        lines = [
            f"QA {name}: {self.status.upper()}  ({self.n_frames} frames, "
            f"{self.duration_s:.2f} s at {self.rate_hz:g} Hz; {correctable})"
        ]
        lines += [f"  {lvl.upper():4} {msg}" for lvl, msg in self.issues]
        lines.append("")
        lines.append(
            f"  {'ch':>3} {'sensor':<8} {'role':<11} {'dropout%':>8} {'rms med':>8} "
            f"{'rms>thr%':>8} {'vmax mm/s':>10} {'spikes':>6}"
        )
        for s in self.sensors:
            lines.append(
                f"  {s.channel:>3} {s.name:<8} {s.role:<11} {s.dropout_pct:>8.1f} "
                f"{s.rms_median:>8.2f} {s.rms_over_pct:>8.1f} {s.max_speed_mm_s:>10.0f} "
                f"{s.spikes:>6}"
            )
        if self.rigidity:
            lines.append("")
            lines.append("  reference distances (mm):")
            for p in self.rigidity:
                mark = "  <-- not rigid" if p.flagged else ""
                where = (
                    f", changed by {p.step_mm:+.2f} at {p.change_at_s:.2f} s"
                    if p.flagged and p.change_at_s is not None and p.step_mm is not None
                    else ""
                )
                lines.append(f"    {p.a}-{p.b}: {p.mean_mm:.2f} ± {p.std_mm:.3f}{where}{mark}")
        if self.anatomy:
            lines.append("")
            lines.append(f"  anatomy ({self.anatomy_frame} frame):")
            for c in self.anatomy:
                lines.append(
                    f"    {c.rule:<22} holds in {100 * c.fraction:5.1f}% of {c.frames} frames  "
                    f"[{c.status}]"
                )
        return "\n".join(lines)


def best_step(values: np.ndarray) -> tuple[int, float]:
    """Split a series where a single step fits it best.

    Parameters
    ----------
    values : (m,) float
        Finite samples, m >= 2.

    Returns
    -------
    index : int
        First sample after the step (1..m-1).
    step : float
        Mean after minus mean before, in the units of ``values``.
    """
    v = np.asarray(values, np.float64)
    m = len(v)
    c = np.cumsum(v)
    i = np.arange(1, m)
    before = c[:-1] / i
    after = (c[-1] - c[:-1]) / (m - i)
    # Between-segment sum of squares of a split at i: i(m-i)/m (mean₂ - mean₁)².
    score = i * (m - i) / m * (after - before) ** 2
    k = int(np.argmax(score))
    return k + 1, float(after[k] - before[k])


#: Velocity spikes are judged over one AG501 frame (4 ms) at any rate, so noise
#: does not look like spikes at high rates and a one-frame glitch still does.
SPIKE_SPAN_S = 0.004


def _sensor_qa(
    frames: FrameBlock, layout: SensorLayout, chans: list[int], rate_hz: float, st: QaSettings
) -> list[SensorQa]:
    out = []
    valid = frames.valid()
    for c in chans:
        v = valid[:, c]
        rms = frames.rms[v, c].astype(np.float64)
        span = span_frames(rate_hz, SPIKE_SPAN_S)
        sp = speed(frames.positions[:, c], rate_hz, span)
        spikes = np.flatnonzero(sp > st.max_speed_mm_s)
        finite = sp[np.isfinite(sp)]
        out.append(
            SensorQa(
                name=layout.channels[c].name,
                channel=c + 1,
                role=layout.channels[c].role.value,
                dropout_pct=100.0 * (1.0 - float(v.mean())) if len(v) else 0.0,
                rms_median=float(np.median(rms)) if len(rms) else float("nan"),
                rms_over_pct=100.0 * float((rms > st.rms_threshold).mean()) if len(rms) else 0.0,
                max_speed_mm_s=float(finite.max()) if len(finite) else float("nan"),
                spikes=int(len(spikes)),
                spike_times_s=[round((i + span) / rate_hz, 4) for i in spikes[:10]],
            )
        )
    return out


_FROZEN_BLOCK_FRAMES = 65536


def frozen_sensors(
    frames: FrameBlock, layout: SensorLayout, chans: Sequence[int], st: QaSettings
) -> list[tuple[str, str]]:
    """The issue of sensors whose position does not move at all over the trial.

    A sensor is frozen when its tracked (finite) positions, at least two frames
    of them, span no more than ``st.frozen_max_mm`` on every axis: a stuck
    tracker, a value repeated by a device or a converter, never a sensor on a
    head. One ``("fail", message)`` naming all of them, or none.
    """
    if len(frames) < 2 or not chans:
        return []
    k = len(chans)
    tracked = np.zeros(k, np.int64)
    lo, hi = np.full((k, 3), np.inf), np.full((k, 3), -np.inf)
    for start in range(0, len(frames), _FROZEN_BLOCK_FRAMES):  # bounded memory, any length
        pos = frames.positions[start:start + _FROZEN_BLOCK_FRAMES, list(chans)]
        finite = np.isfinite(pos)
        tracked += finite.all(axis=2).sum(axis=0)
        # the finite positions' range, without NaN warnings for an untracked sensor
        lo = np.minimum(lo, np.where(finite, pos, np.inf).min(axis=0))
        hi = np.maximum(hi, np.where(finite, pos, -np.inf).max(axis=0))
    span = hi - lo  # (k, 3), mm
    still = (tracked >= 2) & (span <= st.frozen_max_mm).all(axis=1)
    if not still.any():
        return []
    names = [f"{layout.channels[c].name} (Ch{c + 1})"
             for c, f in zip(chans, still.tolist(), strict=True) if f]  # fmt: skip
    return [("fail", f"frozen: {', '.join(names)} did not move at all over the trial "
             f"(positions span <= {st.frozen_max_mm:g} mm; a stuck or repeated value)")]


def articulators_as_references(layout: SensorLayout, refs: Sequence[int]) -> list[str]:
    """The sensors among ``refs`` that the layout names as articulators (``TT (Ch5)``).

    A channel without a name of its own (``ChN``: the layout does not say what it
    is) is not one of them.
    """
    out = []
    for c in refs:
        ch = layout.channels[c]
        if ch.role is ChannelRole.ARTICULATOR and not re.fullmatch(r"Ch\d+", ch.name):
            out.append(f"{ch.name} (Ch{c + 1})")
    return out


def reference_rigidity(
    frames: FrameBlock, layout: SensorLayout, refs: list[int], rate_hz: float, st: QaSettings
) -> tuple[list[PairRigidity], str | None, float | None]:
    """Distances between the reference channels ``refs`` (0-based) over ``frames``.

    Returns the pairs (flagged above ``st.rigidity_max_std_mm``, with the best
    single step located, in s from the first frame), the one sensor in every
    flagged pair and in no rigid one (the loose sensor, or None) and when it
    came loose (s). The live monitor (:mod:`emacap.acquisition.monitor`) uses it too.
    """
    pairs = []
    for i, a in enumerate(refs):
        for b in refs[i + 1 :]:
            d = np.linalg.norm(
                frames.positions[:, a].astype(np.float64) - frames.positions[:, b], axis=1
            )
            ok = np.flatnonzero(np.isfinite(d))
            if len(ok) < 2:
                continue
            dv = d[ok]
            std = float(dv.std())
            pr = PairRigidity(
                layout.channels[a].name,
                layout.channels[b].name,
                float(dv.mean()),
                std,
                std > st.rigidity_max_std_mm,
            )
            if pr.flagged:
                k, step = best_step(dv)
                pr.change_at_s, pr.step_mm = float(ok[k] / rate_hz), step
            pairs.append(pr)
    flagged = [p for p in pairs if p.flagged]
    if not flagged:
        return pairs, None, None
    # The loose sensor is in every flagged pair and in no rigid one.
    names = {layout.channels[c].name for c in refs}
    suspects = [
        n
        for n in names
        if all(n in (p.a, p.b) for p in flagged)
        and not any(n in (p.a, p.b) for p in pairs if not p.flagged)
    ]
    if len(suspects) != 1:
        return pairs, None, float(min(p.change_at_s or 0.0 for p in flagged))
    times = [p.change_at_s for p in flagged if p.change_at_s is not None]
    return pairs, suspects[0], float(np.median(times)) if times else None


def _reference_geometry(frames: FrameBlock, layout: SensorLayout, refs: list[int]) -> str | None:
    """Why the references cannot define a head frame (coincident, collinear), or None."""
    if len(refs) < 3:
        return None
    pos = frames.positions[:, refs]
    both = np.isfinite(pos).all(axis=(1, 2))
    if not both.any():
        return None  # the dropout check already reports untracked references
    try:
        check_spread(
            np.median(pos[both], axis=0),
            "references",
            names=[layout.channels[c].name for c in refs],
        )
    except CalibrationError as e:
        return f"{e}: head correction is impossible"
    return None


#: Frames the anatomy checks transform at a time: a rebuilt head frame makes float64
#: (block, ch, 3) positions, so the block, not the trial's length, bounds the memory.
ANATOMY_BLOCK_FRAMES = 4096

HeadPositions = Callable[[slice], np.ndarray]


def _head_frame_positions(
    rec: Recording, named: dict[str, int]
) -> tuple[HeadPositions | None, str, bool]:
    """A function giving the positions of a slice of frames, (m, ch, 3), in an
    anatomical frame (or None), the frame's name, and whether that frame was
    rebuilt from the UI/LMA/RMA references.

    The frame is the one the data says it is in (``rec.info.frame``): occlusal
    and NormPos data already have anatomical axes and are judged as they are,
    so data corrected with a wrong biteplate shows up upside down or mirrored.
    Device and head frames keep the device's axes; only for them is a frame
    rebuilt from the references.
    """
    frame = rec.info.frame
    pos = rec.frames.positions
    if frame in (CoordinateFrame.OCCLUSAL, CoordinateFrame.NORMPOS):
        return (lambda rows: pos[rows]), frame.value, False
    # the front reference: the upper incisor, else the nasion (a lab's nose sensor)
    front = "UI" if "UI" in named else "NAS"
    if not {front, "LMA", "RMA"} <= named.keys():
        return None, f"none ({frame.value} frame, no UI/LMA/RMA references in the layout)", False
    refs = named[front], named["LMA"], named["RMA"]
    name = f"reference ({front}/LMA/RMA, rebuilt from the {frame.value} frame)"
    return (lambda rows: _rebuilt_head_frame(pos[rows], *refs)), name, True


def _rebuilt_head_frame(pos: np.ndarray, front: int, lma: int, rma: int) -> np.ndarray:
    """(m, ch, 3) float64 ``pos`` in the frame of the references ``front``, ``lma``, ``rma``
    (origin at the front one, y from the right to the left mastoid, x from their
    midpoint towards the front), frame by frame."""
    ui = pos[:, front].astype(np.float64)
    lm = pos[:, lma].astype(np.float64)
    rm = pos[:, rma].astype(np.float64)
    # Frames whose references coincide or line up have no axes: they come out
    # NaN and the anatomy checks leave them out (the geometry check reports them).
    with np.errstate(invalid="ignore", divide="ignore"):
        y = lm - rm
        y /= np.linalg.norm(y, axis=1, keepdims=True)
        x = ui - 0.5 * (lm + rm)
        x -= np.sum(x * y, axis=1, keepdims=True) * y
        x /= np.linalg.norm(x, axis=1, keepdims=True)
    z = np.cross(x, y)
    axes = np.stack([x, y, z], axis=1)  # (m, 3, 3): rows are the head axes
    return np.einsum("nab,ncb->nca", axes, pos - ui[:, None])


def _anatomy(
    head: HeadPositions, n_frames: int, named: dict[str, int], st: QaSettings, rebuilt: bool
) -> tuple[list[AnatomyCheck], list[tuple[str, str]]]:
    rules = [(s, o, axis, rel) for s, o, axis, rel in ANATOMY_RULES
             if s in named and o in named and not (rebuilt and {s, o} <= _FRAME_REFS)]  # fmt: skip
    judged = np.zeros(len(rules), np.int64)  # frames where both sensors are finite
    held = np.zeros(len(rules), np.int64)  # ... and the rule holds
    for start in range(0, n_frames, ANATOMY_BLOCK_FRAMES):
        block = head(slice(start, start + ANATOMY_BLOCK_FRAMES))
        for k, (s, o, axis, _) in enumerate(rules):
            diff = block[:, named[s], axis] - block[:, named[o], axis]
            diff = diff[np.isfinite(diff)]
            judged[k] += len(diff)
            held[k] += int(np.count_nonzero(diff > 0))
    checks, issues = [], []
    for (s, o, _, rel), n, m in zip(rules, judged.tolist(), held.tolist(), strict=True):
        if n < 10:
            continue
        frac = m / n
        status = (
            "ok"
            if frac >= st.anatomy_ok_fraction
            else "warn"
            if frac >= st.anatomy_fail_fraction
            else "fail"
        )
        rule = f"{s} {rel} {o}"
        checks.append(AnatomyCheck(rule, frac, n, status))
        if status != "ok":
            issues.append(
                (
                    status,
                    f"{rule} in only {100 * frac:.0f}% of frames: sensors swapped or mislabelled?",
                )
            )
    return checks, issues


def qa_report(
    recording: Recording,
    *,
    ref_channels: Sequence[int] | None = None,
    settings: QaSettings | None = None,
) -> QaReport:
    """Check the sensors of one trial.

    Parameters
    ----------
    recording : Recording
        The trial, in the frame ``recording.info.frame`` names: device, head,
        occlusal or NormPos. The anatomy checks trust that frame.
    ref_channels : sequence of int, optional
        0-based reference channels; default: the layout's reference channels.
    settings : QaSettings, optional
        Thresholds; defaults as documented in :class:`QaSettings`.

    Returns
    -------
    QaReport
        ``report.to_dict()`` for JSON, ``report.to_text()`` for people.
    """
    st = settings or QaSettings()
    layout, frames, rate = recording.layout, recording.frames, recording.rate_hz
    if not rate or rate <= 0:
        raise UsageError(f"recording rate {rate!r} Hz: cannot compute speeds")
    refs = list(layout.references if ref_channels is None else ref_channels)
    for c in refs:
        if not 0 <= c < frames.n_channels:
            raise UsageError(f"ref_channels: channel {c + 1} out of range 1..{frames.n_channels}")
    if ref_channels is not None:
        if len(set(refs)) != len(refs):
            raise UsageError(f"ref_channels: channels repeat ({', '.join(str(c + 1) for c in refs)})")
        if len(refs) < 3:
            raise UsageError(f"ref_channels: {len(refs)} reference channels given, at least 3 needed")
    chans = [i for i, c in enumerate(layout) if c.role is not ChannelRole.UNUSED or i in refs]
    sensors = _sensor_qa(frames, layout, chans, rate, st)
    issues: list[tuple[str, str]] = []
    if len(frames) == 0:
        issues.append(("fail", "the trial has no frames"))
    for s in sensors:
        tag = f"{s.name} (Ch{s.channel})"
        if s.dropout_pct > st.dropout_max_pct:
            lvl = "fail" if s.dropout_pct >= 50 else "warn"
            issues.append((lvl, f"{tag} missing in {s.dropout_pct:.1f}% of frames"))
        if s.rms_over_pct > st.rms_max_pct:
            issues.append(
                ("warn", f"{tag} rms above {st.rms_threshold:g} in {s.rms_over_pct:.1f}% of frames")
            )
        if s.spikes:
            issues.append(
                (
                    "warn",
                    f"{tag} {s.spikes} velocity spikes above {st.max_speed_mm_s:g} mm/s "
                    f"(first at {s.spike_times_s[0]:.3f} s)",
                )
            )
    issues += frozen_sensors(frames, layout, chans, st)
    if ref_channels is not None and (named_art := articulators_as_references(layout, refs)):
        issues.append(("warn", f"ref_channels: {', '.join(named_art)} the layout calls "
                       "articulator(s), not references; judged as references as asked"))
    rigidity, loose, loose_at = reference_rigidity(frames, layout, refs, rate, st)
    for p in rigidity:
        if p.flagged:
            issues.append(
                (
                    "fail",
                    f"references {p.a}-{p.b} not rigid: distance std {p.std_mm:.2f} mm "
                    f"> {st.rigidity_max_std_mm:g} mm",
                )
            )
    if loose is not None:
        at = f" at {loose_at:.2f} s" if loose_at is not None else ""
        issues.append(("fail", f"reference sensor {loose} came loose{at}"))
    geometry = _reference_geometry(frames, layout, refs)
    if geometry is not None:
        issues.append(("fail", geometry))
    # by the vocabulary's names, so a Haskins TR/JAW/REF layout is judged too
    named = {c.canonical: i for i, c in enumerate(layout)
             if c.canonical is not None and c.role is not ChannelRole.UNUSED}  # fmt: skip
    head, head_name, rebuilt = _head_frame_positions(recording, named)
    anatomy: list[AnatomyCheck] = []
    if head is not None:
        anatomy, an_issues = _anatomy(head, len(frames), named, st, rebuilt)
        issues += an_issues
    head_valid = None
    if refs:
        n_refs_ok = frames.valid()[:, refs].sum(axis=1)
        head_valid = 100.0 * float((n_refs_ok >= 3).mean()) if len(frames) else 0.0
        if geometry is not None:
            head_valid = 0.0
    return QaReport(
        source=recording.source,
        n_frames=len(frames),
        rate_hz=float(rate),
        duration_s=recording.duration_s,
        sensors=sensors,
        rigidity=rigidity,
        loose_sensor=loose,
        loose_at_s=loose_at,
        anatomy=anatomy,
        anatomy_frame=head_name,
        head_valid_pct=head_valid,
        issues=issues,
        settings=st,
    )
