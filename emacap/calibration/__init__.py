"""Calibration: filtering, head correction, occlusal (biteplate) frame, palate trace and sensor QA.

Typical use, per session and per trial (``docs/calibration.md``)::

    calib = calibrate_session(rest, refs, biteplate=bp, bp_channels=(13, 14, 15))
    out = calib.correct(trial)        # filtered, head-corrected, in the occlusal frame
    report = qa_report(trial)         # report.to_text(), report.to_dict()

or step by step: :func:`reference_pose`, :func:`occlusal_from_biteplate`,
:func:`correct_recording` (or :func:`head_correct` on bare frame blocks, live).
"""

from __future__ import annotations

from .filters import FilterSettings, fill_short_gaps, lowpass
from .headcorr import correct_recording, head_correct
from .occlusal import OcclusalFrame, occlusal_frame
from .palate import PalateTrace, midsagittal_contour, trace_palate
from .pose import ReferencePose, reference_pose
from .qa import QaReport, QaSettings, qa_report
from .rigid import RigidFit, RigidTransform, fit_rigid, kabsch_svd
from .session import SessionCalibration, calibrate_session, occlusal_from_biteplate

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
    "SessionCalibration",
    "calibrate_session",
    "occlusal_frame",
    "occlusal_from_biteplate",
    "PalateTrace",
    "midsagittal_contour",
    "trace_palate",
    "QaReport",
    "QaSettings",
    "qa_report",
]
