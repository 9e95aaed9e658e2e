"""Calibration: filtering, head correction, occlusal (biteplate) frame, palate trace and sensor QA.

Typical use, per session and per trial (``docs/calibration.md``)::

    pose = reference_pose(bp.frames, refs, bp.rate_hz)          # biteplate or rest trial
    occ = occlusal_from_biteplate(bp.frames, bp_chans, refs, pose, ui_channel=refs[0])
    out = correct_recording(trial, refs, pose, occlusal=occ)   # filtered, head-corrected
    report = qa_report(trial)                                  # report.to_text()
"""

from __future__ import annotations

from .filters import FilterSettings, fill_short_gaps, lowpass
from .headcorr import (
    ReferencePose,
    RigidFit,
    RigidTransform,
    correct_recording,
    fit_rigid,
    head_correct,
    kabsch_svd,
    reference_pose,
)
from .occlusal import OcclusalFrame, occlusal_frame, occlusal_from_biteplate
from .palate import PalateTrace, midsagittal_contour, trace_palate
from .qa import QaReport, QaSettings, qa_report

__all__ = [
    "FilterSettings",
    "lowpass",
    "fill_short_gaps",
    "ReferencePose",
    "RigidFit",
    "RigidTransform",
    "fit_rigid",
    "kabsch_svd",
    "reference_pose",
    "head_correct",
    "correct_recording",
    "OcclusalFrame",
    "occlusal_frame",
    "occlusal_from_biteplate",
    "PalateTrace",
    "midsagittal_contour",
    "trace_palate",
    "QaReport",
    "QaSettings",
    "qa_report",
]
