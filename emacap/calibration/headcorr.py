"""Head-movement correction: a rigid fit of the reference sensors in every frame.

Frames
------
*Device frame*: the articulograph's coordinates, mm. *Reference frame*: the
device frame at the moment the :class:`ReferencePose` was taken (a biteplate or
rest recording). Head correction maps every frame's sensors through the rigid
motion that carries that frame's reference sensors back onto the reference pose,
so the output is in the reference frame: the head is "frozen" where it was
during the reference recording. An optional ``output_transform`` (the occlusal
frame of :mod:`emacap.calibration.occlusal`) is applied on top, in the same pass.

Method
------
The per-frame fits come from :func:`emacap.calibration.rigid.fit_rigid` (Horn's
quaternion solution of Kabsch's problem, batched). A frame is *invalid* (NaN
output, :attr:`~emacap.model.FrameFlag.HEAD_INVALID`) when fewer than 3
references are tracked, when the tracked references are collinear in the
reference pose, when their rigid-fit residual exceeds ``max_residual_mm`` (a
sensor is loose or mistracked, or the references are degenerate in this
frame), or when the optimal rotation is not unique.

:func:`~emacap.calibration.session.calibrate_session` is the session level
above this: calibrate once, correct every trial.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..errors import UsageError
from ..model import FrameBlock, Recording
from .correction import CorrectionPlan, invalid_cause, plan_correction
from .filters import FilterSettings
from .motion import check_refs, fit_motion, moved_frames, selection
from .occlusal import OcclusalFrame
from .pose import ReferencePose
from .rigid import (
    CHUNK,
    DEFAULT_MAX_RESIDUAL_MM,
    DEFAULT_MIN_SPREAD_MM,
    RigidFit,
    RigidTransform,
    check_spread,
    fit_rigid,
    kabsch_svd,
)

__all__ = [
    "RigidTransform",
    "RigidFit",
    "fit_rigid",
    "kabsch_svd",
    "head_correct",
    "correct_recording",
    "plan_correction",
    "CorrectionPlan",
    "invalid_cause",
    "check_spread",
    "DEFAULT_MIN_SPREAD_MM",
    "DEFAULT_MAX_RESIDUAL_MM",
]


def head_correct(
    frames: FrameBlock,
    ref_channels: Sequence[int],
    reference_pose: ReferencePose,
    *,
    output_transform: RigidTransform | None = None,
    fit_positions: np.ndarray | None = None,
    max_residual_mm: float | None = DEFAULT_MAX_RESIDUAL_MM,
    rotate_angles: bool = True,
    chunk: int = CHUNK,
    channels: Sequence[int] | None = None,
) -> FrameBlock:
    """Remove head motion from every frame.

    Parameters
    ----------
    frames : FrameBlock
        Device-frame positions, mm; any number of channels.
    ref_channels : sequence of int
        0-based channels of the reference sensors in ``frames``, in the order of
        ``reference_pose.positions``.
    reference_pose : ReferencePose
        Target pose of the references (device frame of the reference recording).
    output_transform : RigidTransform, optional
        Applied after the correction, e.g. the occlusal frame
        (:func:`emacap.calibration.occlusal.occlusal_frame`). Default: output in
        the reference frame (the device frame of the reference pose).
    fit_positions : (n, k, 3) float, optional
        Reference positions to fit instead of ``frames.positions[:, ref_channels]``
        (e.g. low-passed ones); mm, device frame.
    max_residual_mm : float or None
        Frames whose references fit the pose worse than this (rms, mm) are invalid.
    rotate_angles : bool
        Also rotate the coil orientation (phi, theta). Off saves about half the time.
    chunk : int
        Frames per vectorized block.
    channels : sequence of int, optional
        0-based channels to map (default: all). The others come out NaN (their
        angles too, with ``rotate_angles``): for a caller that keeps a few sensors
        (the export's landmarks), the rest is work for nothing. The references are
        fitted whether they are among them or not.

    Returns
    -------
    FrameBlock
        Same frames; positions (mm) and angles (degrees) in the output frame.
        Invalid frames (see the module docstring) have NaN positions and angles
        and the :attr:`FrameFlag.HEAD_INVALID` bit.
    """
    refs = check_refs(ref_channels, len(reference_pose.positions), frames.n_channels)
    src = frames.positions[:, refs] if fit_positions is None else np.asarray(fit_positions)
    if src.shape != (len(frames), len(refs), 3):
        raise UsageError(
            f"fit_positions: shape {src.shape}, expected {(len(frames), len(refs), 3)}"
        )
    # Fitting onto the pose as seen in the output frame yields the composed motion
    # directly (the least-squares fit is equivariant under rigid maps of its target).
    target = reference_pose.positions
    if output_transform is not None:
        target = output_transform.apply(target)
    sel = selection(channels, frames.n_channels)
    rot, trans, ok = fit_motion(src, target, max_residual_mm, chunk)
    return moved_frames(frames, rot, trans, ~ok, sel, rotate_angles)


def correct_recording(
    recording: Recording,
    ref_channels: Sequence[int],
    reference_pose: ReferencePose,
    *,
    occlusal: OcclusalFrame | None = None,
    filters: FilterSettings | None = None,
    max_residual_mm: float | None = DEFAULT_MAX_RESIDUAL_MM,
    rotate_angles: bool = True,
    channels: Sequence[int] | None = None,
) -> Recording:
    """Filter and head-correct a whole trial; what the CLI and the session manager run.

    Steps: the references are low-passed (``filters.reference_cutoff_hz``, short
    gaps bridged) and fitted frame by frame onto ``reference_pose``; every
    channel is mapped through that motion (and ``occlusal``, if given); then the
    corrected articulators are low-passed at ``filters.articulator_cutoff_hz``
    and the corrected references at ``filters.reference_cutoff_hz``. Filtering
    after the correction keeps the filter from smearing head motion into the
    articulators. Frames that could not be corrected stay NaN with
    :attr:`FrameFlag.HEAD_INVALID`; frames with filled-in samples get
    :attr:`FrameFlag.INTERPOLATED`.

    The whole result is held in memory (positions and angles: 0.71 × a ``.pos``
    of the trial); :func:`~.correction.plan_correction` yields the same a block
    at a time, and its ``write_pos`` streams it into a file.

    Parameters
    ----------
    recording : Recording
        Device-frame trial.
    ref_channels : sequence of int
        0-based reference channels, in the order of ``reference_pose``.
    reference_pose : ReferencePose
    occlusal : OcclusalFrame, optional
        Output in this occlusal frame instead of the head (reference) frame.
    filters : FilterSettings, optional
        Default: 5 Hz references, 20 Hz articulators, 50 ms gap fill.
    max_residual_mm, rotate_angles, channels
        As for :func:`head_correct`: with ``channels``, only those are mapped and
        filtered (the others are NaN, and the interpolated-frame count is theirs).

    Returns
    -------
    Recording
        A new recording (audio shared) with the same layout (names, roles).
        ``info.frame`` is head, occlusal or NormPos; ``info.calibration`` records
        the pose, the occlusal transform, the filters, the count of invalid
        frames, ``corrected_fraction`` (share of frames corrected, 0..1) and
        ``head_invalid_cause`` (why frames were not correctable, or None); the
        provenance gains a ``head_correct`` step with the parameters.

    Raises
    ------
    CalibrationError
        The recording is already head-corrected, or not a single frame could be
        corrected (the message gives the cause).
    """
    return plan_correction(
        recording,
        ref_channels,
        reference_pose,
        occlusal=occlusal,
        filters=filters,
        max_residual_mm=max_residual_mm,
        rotate_angles=rotate_angles,
        channels=channels,
    ).to_recording()
