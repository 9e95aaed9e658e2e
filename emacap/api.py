"""The top-level calls of :mod:`emacap`, for scripts and notebooks.

``emacap.read_recording``, ``emacap.open_device`` and ``emacap.synchronize`` are
the library's own functions, re-exported; :func:`head_correct` is a front for the
two ways a user corrects a trial (a session calibration, or the trial's own
reference sensors at rest). Everything here takes and returns whole recordings.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .devices.registry import open_device
from .errors import UsageError
from .formats import LayoutSpec, detect_format, write_recording
from .formats import read_recording as _read_file
from .model import Recording
from .sync.align import synchronize_recording as synchronize

if TYPE_CHECKING:  # the calibration pulls in scipy: not for reading a file or sync check
    from .calibration.session import SessionCalibration

__all__ = ["head_correct", "open_device", "read_recording", "synchronize", "write_recording"]


def read_recording(
    path: str | os.PathLike[str], *, layout: LayoutSpec = None, lenient: bool = False
) -> Recording:
    """Read any positions file as a :class:`~emacap.model.Recording`: every format
    :func:`emacap.formats.read_recording` reads, and a trial file of a session emacap
    recorded (``trials/NNNN.h5``, :func:`emacap.acquisition.read_trial_file`), with
    its sync and calibration records; ``layout`` and ``lenient`` as there (an
    ``.h5`` trial is read as it was stored: ``lenient`` does not apply).
    """
    if Path(path).is_file() and detect_format(path) == "h5":
        from .acquisition.storage import read_trial_file
        from .formats import resolve_layout
        from .sensors import mark_silent_unused

        data = read_trial_file(path)
        rec = data.to_recording()
        if rec.info.sync is None and data.attrs.get("sync"):
            # the sync record finalizing stored beside the frames is the trial's own
            rec.info = dataclasses.replace(rec.info, sync=data.attrs["sync"])
        if layout is not None:
            rec.layout = resolve_layout(layout, rec.layout.n_channels, Path(path))
        rec.layout = mark_silent_unused(rec.layout, rec.frames.positions, rec.frames.rms)
        return rec
    return _read_file(path, layout=layout, lenient=lenient)


def head_correct(
    recording: Recording,
    calibration: SessionCalibration | None = None,
    *,
    ref_channels: Sequence[int] | None = None,
    start_s: float | None = None,
    duration_s: float = 10.0,
    **options: Any,
) -> Recording:
    """Remove head motion from a device-frame recording.

    Parameters
    ----------
    recording : Recording
        A trial in the device frame (positions in mm).
    calibration : SessionCalibration, optional
        The session's calibration (:func:`emacap.calibration.calibrate_session`,
        or ``SessionCalibration.load(path)``): the output is in its head or
        occlusal frame, the same for every trial of the session. Without it, the
        reference pose is the median of the trial's own references over
        ``start_s`` … ``start_s + duration_s`` (default: the first quiet stretch),
        and the output is in that head frame.
    ref_channels : sequence of 3 or more int, optional
        0-based reference channels, the upper incisor first. Default: the
        layout's reference channels (``SensorLayout.references``). Ignored with
        ``calibration``, which names its own.
    options
        ``filters``, ``max_residual_mm``, ``rotate_angles``: see
        :func:`emacap.calibration.correct_recording`.

    Returns
    -------
    Recording
        A new recording whose ``info.frame`` is ``head``, ``occlusal`` or
        ``normpos``, with the calibration record in ``info.calibration`` and a
        ``head_correct`` provenance step; sensor names and roles are kept.
    """
    if calibration is not None:
        return calibration.correct(recording, **options)
    refs = list(recording.layout.references if ref_channels is None else ref_channels)
    if len(refs) < 3:
        raise UsageError(
            f"ref_channels: {len(refs)} reference channels, at least 3 needed "
            f"(layout {recording.layout.name!r} marks {len(recording.layout.references)})"
        )
    # the trial is its own calibration recording: a session calibration without biteplate
    from .calibration.session import calibrate_session

    own = calibrate_session(recording, refs, start_s=start_s, duration_s=duration_s)
    return own.correct(recording, **options)
