"""A session's calibration and palate, for drawing every trial in one frame with the palate.

A session ``emacap record`` wrote keeps its calibration trials in
``SESSION/calibration/NNNN.h5`` (``kind`` biteplate, palate or rest in
``session.json``; ``docs/session-format.md``). From them the views get:

* the **session calibration** (:class:`~emacap.calibration.session.SessionCalibration`):
  a calibration record the manifest names (``"calibration": "PATH"``, relative
  to the session, as the export reads it), else one made from the last good
  biteplate trial (else the rest trial, else the palate trial): the reference
  sensors' pose over it and, when exactly three unused channels of the layout
  are tracked in it (the biteplate's front, left and right, in layout order, as
  ``medina2022``'s spare channels Ch14–16 are described), its occlusal frame;
* the **palate contour** ((m, 2) x, z mm, in that calibration's frame): a palate
  trace the manifest names (``"palate": "PATH"``, ``emacap palate``'s JSON),
  else the last good palate trial's tongue-tip sensor traced with
  :func:`~emacap.calibration.palate.trace_palate` through the session
  calibration. Without an occlusal frame the head frame's y = 0 is not the
  midsagittal plane, so the contour is taken around the tracing sensor's median
  y instead (its x and z, what the views draw, stay as they are).

Nothing is written. :func:`view_calibration` is computed once per session,
set of calibration trials and override, and kept in memory
(:func:`functools.lru_cache`): the replay window opens with it, and the
operator window asks again after every trial the recorder stops (the live view
gets the palate once the palate trial is recorded, at no cost after the
others).
"""

from __future__ import annotations

import functools
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import CalibrationError, EmaError
from ..model import ChannelRole, Recording
from ..simulators.articulation import canonical_sensor

__all__ = ["ViewCalibration", "view_calibration", "biteplate_channels"]

#: Trial statuses whose recording counts (a retake's original is superseded).
_GOOD = ("ok", "recovered")
#: Share of a biteplate trial's frames in which an unused channel must be tracked
#: to count as a biteplate sensor.
_TRACKED_SHARE = 0.9
#: Reference recordings in order of preference.
_REFERENCE_KINDS = ("biteplate", "rest", "palate")


@dataclass(frozen=True)
class ViewCalibration:
    """What a session's calibration gives the views.

    Attributes
    ----------
    calibration : SessionCalibration or None
        Head-corrects every trial of the session into one frame (None: each
        trial by its own references, as for a single file).
    palate : (m, 2) float64 or None
        Palate contour x, z (mm) in the frame of ``calibration``.
    notes : tuple of str
        Where both came from, or why there is none (for the details panel).
    """

    calibration: Any = None
    palate: np.ndarray | None = None
    notes: tuple[str, ...] = ()


def biteplate_channels(rec: Recording) -> list[int] | None:
    """The layout's unused channels tracked in a biteplate trial, if exactly three
    (0-based, layout order: front, left, right), else None."""
    unused = [i for i, c in enumerate(rec.layout.channels) if c.role is ChannelRole.UNUSED]
    if not unused or not rec.frames.n_frames:
        return None
    tracked = np.isfinite(rec.frames.positions[:, unused]).all(axis=2).mean(axis=0)
    found = [c for c, share in zip(unused, tracked, strict=True) if share >= _TRACKED_SHARE]
    return found if len(found) == 3 else None


def _last_good(manifest: dict[str, Any], kind: str) -> dict[str, Any] | None:
    found = [t for t in manifest.get("trials", [])
             if isinstance(t, dict) and t.get("kind") == kind and t.get("status") in _GOOD]  # fmt: skip
    return found[-1] if found else None


def _load(folder: Path, entry: dict[str, Any]) -> Recording:
    from ..acquisition.session import TrialRecord
    from ..acquisition.storage import read_trial_file

    return read_trial_file(folder / TrialRecord.from_dict(entry).h5).to_recording()


def _calibrate(folder: Path, manifest: dict[str, Any], notes: list[str]) -> Any:
    from ..calibration.session import SessionCalibration, calibrate_session

    stored = manifest.get("calibration")
    if isinstance(stored, str):
        notes.append(f"calibration: {stored}")
        return SessionCalibration.load(folder / stored)
    entry = next((e for k in _REFERENCE_KINDS if (e := _last_good(manifest, k)) is not None), None)
    if entry is None:
        notes.append("calibration: none (no calibration trial in the session)")
        return None
    rec = _load(folder, entry)
    refs = rec.layout.references
    if len(refs) < 3:
        notes.append(f"calibration: none ({len(refs)} reference sensors, 3 needed)")
        return None
    what = f"trial {entry['name']} ({entry['kind']})"
    bp = biteplate_channels(rec) if entry["kind"] == "biteplate" else None
    if bp is not None:
        try:
            cal = calibrate_session(rec, refs, biteplate=rec, bp_channels=bp)
            notes.append(f"calibration: {what}, occlusal frame from channels "
                         f"{', '.join(rec.layout.names[c] for c in bp)}")  # fmt: skip
            return cal
        except CalibrationError as e:
            notes.append(f"no occlusal frame ({e})")
    cal = calibrate_session(rec, refs)
    notes.append(f"calibration: {what}, head frame (its reference pose)")
    return cal


def _trace(folder: Path, manifest: dict[str, Any], cal: Any, notes: list[str]) -> np.ndarray | None:
    from ..calibration.palate import PalateTrace, midsagittal_contour, trace_palate
    from ..calibration.rigid import RigidTransform

    stored = manifest.get("palate")
    if isinstance(stored, str):
        notes.append(f"palate: {stored}")
        return PalateTrace.load(folder / stored).contour
    entry = _last_good(manifest, "palate")
    if entry is None:
        notes.append("palate: none (no palate trial yet)")
        return None
    if cal is None:
        notes.append(f"palate: trial {entry['name']} not traced (no session calibration)")
        return None
    rec = _load(folder, entry)
    tip = next((i for i, n in enumerate(rec.layout.names) if canonical_sensor(n) == "TT"), None)
    if tip is None:
        notes.append(f"palate: trial {entry['name']} not traced (no tongue-tip sensor TT)")
        return None
    occlusal = cal.occlusal.transform if cal.occlusal is not None else RigidTransform.identity()
    # band_mm=inf: every head-corrected point; the midsagittal band is chosen below
    trace = trace_palate(rec.frames, tip, list(cal.ref_channels), cal.reference_pose, occlusal,
                         band_mm=np.inf)  # fmt: skip
    points = trace.points
    if cal.occlusal is None:
        points = points - [0.0, float(np.median(points[:, 1])), 0.0]
    notes.append(f"palate: trial {entry['name']} traced by {rec.layout.names[tip]}")
    return midsagittal_contour(points)


@functools.lru_cache(maxsize=8)
def _cached(folder: Path, key: str, override: Any) -> ViewCalibration:
    manifest = json.loads(key)
    notes: list[str] = []
    cal = override
    if cal is None:
        try:
            cal = _calibrate(folder, manifest, notes)
        except EmaError as e:
            notes.append(f"calibration: none ({e})")
    else:
        notes.append("calibration: given")
    try:
        palate = _trace(folder, manifest, cal, notes)
    except EmaError as e:
        notes.append(f"palate: none ({e})")
        palate = None
    return ViewCalibration(cal, palate, tuple(notes))


def view_calibration(folder: str | os.PathLike[str], calibration: Any = None) -> ViewCalibration:
    """The session calibration and palate of the session in ``folder`` (module docstring).

    ``calibration`` (a ``SessionCalibration``, e.g. ``--calibration``) replaces
    the session's own; the palate is then traced through it, so that it is in
    the frame the trials are drawn in. A calibration or trace that fails leaves
    the result without it and says why in ``notes``; nothing raises but an
    unreadable manifest. Only the manifest is read again on a later call: the
    result is recomputed when its calibration trials (or the records it names)
    change, not at every speech trial.
    """
    from ..formats.sidecar import read_json

    p = Path(folder).resolve()
    manifest = read_json(p / "session.json")
    used = {k: manifest.get(k) for k in ("calibration", "palate")}
    used["trials"] = [t for t in manifest.get("trials", [])
                      if isinstance(t, dict) and t.get("kind") in _REFERENCE_KINDS]  # fmt: skip
    return _cached(p, json.dumps(used, sort_keys=True), calibration)
