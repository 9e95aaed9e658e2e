"""A session's calibration and palate, for drawing every trial in one frame with the palate.

A session ``emacap record`` wrote keeps its calibration trials in
``SESSION/calibration/NNNN.h5`` (``kind`` biteplate, palate or rest in
``session.json``; ``docs/session-format.md``). From them the views get:

* the **session calibration**
  (:func:`~emacap.acquisition.session_calibration.calibrate_from_trials`, the
  one the export corrects the session with too): the record the manifest names,
  else one made from the last good biteplate (else rest, else palate) trial,
  with its occlusal frame when the biteplate's three sensors are tracked;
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

from ..acquisition.session_calibration import (
    REFERENCE_KINDS,
    calibrate_from_trials,
    last_good,
    load_trial,
)
from ..errors import EmaError
from ..sensors import canonical_name

__all__ = ["ViewCalibration", "view_calibration"]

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


def _trace(folder: Path, manifest: dict[str, Any], cal: Any, notes: list[str]) -> np.ndarray | None:
    from ..calibration.palate import PalateTrace, midsagittal_contour, trace_palate
    from ..calibration.rigid import RigidTransform

    stored = manifest.get("palate")
    if isinstance(stored, str):
        notes.append(f"palate: {stored}")
        return PalateTrace.load(folder / stored).contour
    entry = last_good(manifest, "palate")
    if entry is None:
        notes.append("palate: none (no palate trial yet)")
        return None
    if cal is None:
        notes.append(f"palate: trial {entry['name']} not traced (no session calibration)")
        return None
    rec = load_trial(folder, entry)
    tip = next((i for i, n in enumerate(rec.layout.names) if canonical_name(n) == "TT"), None)
    if tip is None:
        notes.append(f"palate: trial {entry['name']} not traced (no tongue-tip sensor TT)")
        return None
    occlusal = cal.occlusal.transform if cal.occlusal is not None else RigidTransform.identity()
    # band_mm=inf: every head-corrected point; the midsagittal band is chosen below
    refs = cal.channels_in(rec.layout, f"trial {entry['name']}")
    trace = trace_palate(rec.frames, tip, refs, cal.reference_pose, occlusal,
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
            cal = calibrate_from_trials(folder, manifest, notes)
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
                      if isinstance(t, dict) and t.get("kind") in REFERENCE_KINDS]  # fmt: skip
    return _cached(p, json.dumps(used, sort_keys=True), calibration)
