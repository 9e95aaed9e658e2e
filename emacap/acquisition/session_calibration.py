"""A recorded session's calibration, from its own calibration trials: what the views
and the export correct every trial of the session with (``docs/session-format.md``).

The calibration record the manifest names (``"calibration": "PATH"``, relative to
the session), else one made from the last good biteplate trial (else the rest
trial, else the palate trial): the reference sensors' pose over it and, when
its biteplate sensors are tracked in it (:func:`biteplate_channels`: the
layout's ``BPF``, ``BPL``, ``BPR``, as ``emacap simulate --biteplate`` and
``sim://?biteplate=1`` name them; else exactly three tracked unused channels, in
layout order, as ``medina2022``'s spare channels Ch14-16 are described), its
occlusal frame.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..errors import CalibrationError
from ..model import ChannelRole, Recording
from .session import TrialRecord
from .storage import read_trial_file

__all__ = ["GOOD", "REFERENCE_KINDS", "biteplate_channels", "calibrate_from_trials", "last_good",
           "load_trial"]


#: Trial statuses whose recording counts (a retake's original is superseded).
GOOD = ("ok", "recovered")
#: Share of a biteplate trial's frames in which an unused channel must be tracked
#: to count as a biteplate sensor.
_TRACKED_SHARE = 0.9
#: Reference recordings in order of preference.
REFERENCE_KINDS = ("biteplate", "rest", "palate")


def biteplate_channels(rec: Recording) -> list[int] | None:
    """The biteplate's front, left and right channels (0-based) in a biteplate trial,
    else None: the layout's ``biteplate`` sensors by name (``BPF``, ``BPL``, ``BPR``
    or their aliases; else in layout order) if exactly three are tracked, else its
    unused channels tracked in the trial, if exactly three (layout order), as
    ``medina2022``'s spare channels Ch14-16 are described."""
    if not rec.frames.n_frames:
        return None
    order = {"BPF": 0, "BPL": 1, "BPR": 2}
    for role in (ChannelRole.BITEPLATE, ChannelRole.UNUSED):
        cands = sorted((i for i, c in enumerate(rec.layout.channels) if c.role is role),
                       key=lambda i: order.get(rec.layout.channels[i].canonical or "", 3))  # fmt: skip
        if not cands:
            continue
        tracked = np.isfinite(rec.frames.positions[:, cands]).all(axis=2).mean(axis=0)
        found = [c for c, share in zip(cands, tracked, strict=True) if share >= _TRACKED_SHARE]
        if len(found) == 3:
            return found
    return None


def last_good(manifest: dict[str, Any], kind: str) -> dict[str, Any] | None:
    found = [t for t in manifest.get("trials", [])
             if isinstance(t, dict) and t.get("kind") == kind and t.get("status") in GOOD]  # fmt: skip
    return found[-1] if found else None


def load_trial(folder: Path, entry: dict[str, Any]) -> Recording:
    return read_trial_file(folder / TrialRecord.from_dict(entry).h5).to_recording()


def calibrate_from_trials(folder: Path, manifest: dict[str, Any], notes: list[str] | None = None) -> Any:
    """The session calibration (``SessionCalibration``) of the session in ``folder``
    whose manifest is ``manifest``, or None when it has no calibration trial (or
    fewer than 3 reference sensors). Where it came from is appended to ``notes``.

    Raises
    ------
    EmaError
        A calibration record or trial file that cannot be read, or a trial whose
        references cannot be calibrated.
    """
    from ..calibration.session import SessionCalibration, calibrate_session

    notes = [] if notes is None else notes
    stored = manifest.get("calibration")
    if isinstance(stored, str):
        notes.append(f"calibration: {stored}")
        return SessionCalibration.load(folder / stored)
    entry = next((e for k in REFERENCE_KINDS if (e := last_good(manifest, k)) is not None), None)
    if entry is None:
        notes.append("calibration: none (no calibration trial in the session)")
        return None
    rec = load_trial(folder, entry)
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
