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

import dataclasses
from collections.abc import Callable, Sequence

import numpy as np

from ..errors import CalibrationError, UsageError
from ..model import FrameBlock, FrameFlag, Recording
from ..recording_info import CoordinateFrame
from .fastmath import atan2_f32
from .filters import FilterSettings, lowpass_inplace
from .occlusal import OcclusalFrame
from .pose import ReferencePose, channel_names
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
    "invalid_cause",
    "check_spread",
    "DEFAULT_MIN_SPREAD_MM",
    "DEFAULT_MAX_RESIDUAL_MM",
]


# --------------------------------------------------------------------------
# applying the correction


_DEG = np.float32(np.pi / 180)
_RAD = np.float32(180 / np.pi)
#: Frames per block when applying the motion: the ~10 float32 temporaries of the
#: coil-angle rotation (128 KiB each for 16 channels) stay in L2 cache.
_BLOCK = 2048


def _in_blocks(fn: Callable[..., None], *arrays: np.ndarray) -> None:
    """``fn(*blocks)`` over consecutive :data:`_BLOCK`-frame slices of ``arrays``."""
    n = len(arrays[0])
    for a in range(0, n, _BLOCK):
        fn(*(x[a : a + _BLOCK] for x in arrays))


def _rotate_rows(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, rot: np.ndarray, tmp: np.ndarray
) -> list[np.ndarray]:
    """``rot @ (x, y, z)`` for (m, ch) coordinate arrays and (m, 3, 3) rotations.

    Explicit products with per-frame (m, 1) coefficients: cheaper than a batched
    matmul of (ch, 3) by (3, 3), and no stacking or strided broadcasting.
    """
    out = []
    for i in range(3):
        vi = np.multiply(x, rot[:, i, 0, None])
        vi += np.multiply(y, rot[:, i, 1, None], out=tmp)
        vi += np.multiply(z, rot[:, i, 2, None], out=tmp)
        out.append(vi)
    return out


def _transform_block(pos: np.ndarray, rot: np.ndarray, trans: np.ndarray, out: np.ndarray) -> None:
    """``out = rot @ pos + trans`` per frame: (m, ch, 3) float32 mm, (m, 3, 3), (m, 3)."""
    x, y, z = (np.ascontiguousarray(pos[..., i]) for i in range(3))
    for i, vi in enumerate(_rotate_rows(x, y, z, rot, np.empty_like(x))):
        vi += trans[:, i, None]
        out[..., i] = vi


def _rotate_angles(angles: np.ndarray, rot: np.ndarray, out: np.ndarray) -> None:
    """Rotate coil axes given as (phi azimuth, theta elevation) degrees.

    Parameters
    ----------
    angles : (n, ch, 2) float32
        Degrees, in the input frame.
    rot : (n, 3, 3) float32
        Per-frame rotation into the output frame.
    out : (n, ch, 2) float32
        Receives the rotated (phi, theta), degrees; phi in [-180, 180],
        theta in [-90, 90]. NaN in, NaN out.
    """
    _in_blocks(_rotate_angle_block, angles, rot, out)


def _rotate_angle_block(angles: np.ndarray, rot: np.ndarray, out: np.ndarray) -> None:
    phi = np.multiply(angles[..., 0], _DEG)
    theta = np.multiply(angles[..., 1], _DEG)
    ct = np.cos(theta)
    uz = np.sin(theta, out=theta)
    ux = np.cos(phi)
    ux *= ct
    uy = np.sin(phi, out=phi)
    uy *= ct
    tmp = ct
    vx, vy, vz = _rotate_rows(ux, uy, uz, rot, tmp)
    horiz = np.multiply(vx, vx, out=ux)
    horiz += np.multiply(vy, vy, out=tmp)
    np.sqrt(horiz, out=horiz)
    # Elevation as atan2(vz, |(vx, vy)|): unlike arcsin(vz) it keeps its
    # precision near ±90°, and it needs only the one fast inverse function.
    out[..., 0] = atan2_f32(vy, vx, out=vx)
    out[..., 1] = atan2_f32(vz, horiz, out=vz)
    out *= _RAD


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
    refs = list(ref_channels)
    if len(refs) != len(reference_pose.positions):
        raise UsageError(
            f"ref_channels: {len(refs)} channels, but the reference pose has "
            f"{len(reference_pose.positions)} references"
        )
    for c in refs:
        if not 0 <= c < frames.n_channels:
            raise UsageError(f"ref_channels: channel {c + 1} out of range 1..{frames.n_channels}")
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
    n = len(frames)
    sel = _selection(channels, frames.n_channels)
    pos = np.empty_like(frames.positions) if sel is None else np.full_like(frames.positions, np.nan)
    if not rotate_angles:
        ang = frames.angles
    else:
        ang = np.empty_like(frames.angles) if sel is None else np.full_like(frames.angles, np.nan)
    flags = frames.flags.copy()
    bad_rows = []
    for a in range(0, n, chunk):
        b = min(a + chunk, n)
        fit = fit_rigid(src[a:b], target, max_residual_mm=max_residual_mm, chunk=chunk)
        rot32 = fit.rotation.astype(np.float32)
        trans32 = fit.translation.astype(np.float32)
        if sel is None:
            _in_blocks(_transform_block, frames.positions[a:b], rot32, trans32, pos[a:b])
        else:
            part = np.empty((b - a, len(sel), 3), pos.dtype)
            _in_blocks(_transform_block, frames.positions[a:b, sel], rot32, trans32, part)
            pos[a:b, sel] = part
        if rotate_angles:
            if sel is None:
                _rotate_angles(frames.angles[a:b], rot32, ang[a:b])
            else:
                turned = np.empty((b - a, len(sel), 2), ang.dtype)
                _rotate_angles(frames.angles[a:b, sel], rot32, turned)
                ang[a:b, sel] = turned
        bad_rows.append(np.flatnonzero(~fit.ok) + a)
    bad = np.concatenate(bad_rows) if bad_rows else np.zeros(0, np.int64)
    if len(bad):
        if ang is frames.angles:
            ang = ang.copy()  # never write NaN into the caller's (maybe memory-mapped) input
        pos[bad] = np.nan
        ang[bad] = np.nan
        flags[bad] |= np.uint16(FrameFlag.HEAD_INVALID)
    return FrameBlock(
        frames.seq,
        frames.device_time_ns,
        frames.host_time_ns,
        pos,
        ang,
        frames.rms,
        flags,
        frames.extra,
    )


def _selection(channels: Sequence[int] | None, n_channels: int) -> list[int] | None:
    """The sorted channels asked for, or None for all of them."""
    if channels is None:
        return None
    sel = sorted({int(c) for c in channels})
    bad = [c for c in sel if not 0 <= c < n_channels]
    if bad:
        raise UsageError(f"channels: channel {bad[0] + 1} out of range 1..{n_channels}")
    return None if len(sel) == n_channels else sel


def _lowpass_channels(
    pos: np.ndarray, chans: list[int], rate_hz: float, cutoff: float | None, fs: FilterSettings
) -> np.ndarray:
    """Low-pass ``pos[:, chans]`` (float32) in place; returns the (n,) rows with filled-in samples."""
    if cutoff is None or not chans:
        return np.zeros(len(pos), bool)
    interp = lowpass_inplace(
        pos, rate_hz, cutoff, channels=chans, order=fs.order, max_gap_s=fs.max_gap_s
    )
    return np.asarray(interp.any(axis=1))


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
    if recording.info.frame.head_corrected:
        raise CalibrationError(
            f"recording: already in the {recording.info.frame.value} frame; "
            "head correction needs device-frame data"
        )
    fs = filters or FilterSettings()
    rate = recording.rate_hz
    refs = list(ref_channels)
    frames = recording.frames
    fit_pos = np.array(frames.positions[:, refs], np.float32)
    ref_filled = _lowpass_channels(
        fit_pos, list(range(len(refs))), rate, fs.reference_cutoff_hz, fs
    )
    out = head_correct(
        frames,
        refs,
        reference_pose,
        output_transform=None if occlusal is None else occlusal.transform,
        fit_positions=fit_pos,
        max_residual_mm=max_residual_mm,
        rotate_angles=rotate_angles,
        channels=channels,
    )
    invalid = (out.flags & np.uint16(FrameFlag.HEAD_INVALID)) != 0
    cause = (
        invalid_cause(fit_pos, invalid, refs, reference_pose, max_residual_mm)
        if invalid.any()
        else None
    )
    if len(out) and invalid.all():
        raise CalibrationError(
            f"no frame could be head-corrected: {cause}; "
            "check ref_channels and the reference recording"
        )
    sel = _selection(channels, frames.n_channels)
    wanted = range(frames.n_channels) if sel is None else sel
    others = [c for c in wanted if c not in refs]
    filled = _lowpass_channels(out.positions, others, rate, fs.articulator_cutoff_hz, fs)
    filled |= _lowpass_channels(out.positions, [c for c in refs if c in wanted], rate,
                                fs.reference_cutoff_hz, fs)  # fmt: skip
    # Gap filling must not resurrect frames the head correction refused.
    out.positions[invalid] = np.nan
    out.flags[(filled | ref_filled) & ~invalid] |= np.uint16(FrameFlag.INTERPOLATED)
    frame = CoordinateFrame.HEAD if occlusal is None else CoordinateFrame.parse(occlusal.mode)
    calibration = {
        "frame": frame.value,
        "references": [recording.layout.names[c] for c in refs],
        "ref_channels": [c + 1 for c in refs],
        "reference_pose": reference_pose.to_dict(),
        "occlusal": None if occlusal is None else occlusal.to_dict(),
        "filters": fs.to_dict(),
        "max_residual_mm": max_residual_mm,
        "head_invalid_frames": int(invalid.sum()),
        "corrected_fraction": float(1.0 - invalid.mean()) if len(invalid) else 1.0,
        "head_invalid_cause": cause,
        "interpolated_frames": int(((filled | ref_filled) & ~invalid).sum()),
    }
    step = {
        "references": calibration["references"],
        "ref_channels": calibration["ref_channels"],
        "reference": reference_pose.source,
        "frame": frame.value,
        "filters": calibration["filters"],
        "max_residual_mm": max_residual_mm,
        "rotate_angles": rotate_angles,
        **({} if sel is None else {"channels": [c + 1 for c in sel]}),  # the rest left NaN
    }
    info = recording.info.replace(frame=frame, calibration=calibration)
    # The frame and the record live in info; stale copies in the verbatim metadata would contradict it.
    meta = {k: v for k, v in recording.metadata.items() if k not in ("frame", "calibration")}
    return dataclasses.replace(
        recording, frames=out, metadata=meta, info=info.with_step("head_correct", step)
    )


#: Frames re-fitted to explain why frames were not correctable (bounded, so a
#: failing hour-long file costs no more than a short one).
_CAUSE_SAMPLE = 20000


def invalid_cause(
    fit_positions: np.ndarray,
    invalid: np.ndarray,
    ref_channels: Sequence[int],
    reference_pose: ReferencePose,
    max_residual_mm: float | None,
) -> str:
    """Why the ``invalid`` frames could not be head-corrected, in one phrase.

    Parameters
    ----------
    fit_positions : (n, k, 3) float
        The reference positions the fit saw, mm, device frame (NaN: untracked).
    invalid : (n,) bool
        Frames that were not corrected.
    ref_channels : sequence of int
        0-based channels of the ``k`` references (named 1-based in the text).
    reference_pose : ReferencePose
    max_residual_mm : float or None
        The residual limit the fit used.

    Returns
    -------
    str
        E.g. ``"reference Ch12 untracked in 99.9% of frames"`` or ``"references
        Ch11, Ch12, Ch13 are not rigid: median fit residual 14 mm >
        max_residual_mm 1.5 mm"``.
    """
    names = channel_names(ref_channels)
    bad = np.flatnonzero(invalid)
    tracked = np.isfinite(fit_positions[bad]).all(axis=2)  # (m, k)
    short = tracked.sum(axis=1) < 3
    if short.mean() >= 0.5:
        n = len(invalid)
        lost = 100.0 * (n - np.isfinite(fit_positions).all(axis=2).sum(axis=0)) / n
        lost = np.floor(lost * 10 + 1e-9) / 10  # 99.96% must not read as 100.0%
        worst = [f"{names[i]} untracked in {lost[i]:.1f}%" for i in np.argsort(-lost) if lost[i] > 0]
        return f"fewer than 3 references tracked: {', '.join(worst[:3])} of frames"
    full = bad[~short]
    sample = full[:: max(1, len(full) // _CAUSE_SAMPLE)]
    fit = fit_rigid(fit_positions[sample], reference_pose.positions, max_residual_mm=None)
    resid = fit.residual_mm[np.isfinite(fit.residual_mm)]
    if max_residual_mm is not None and len(resid) and np.median(resid) > max_residual_mm:
        return (
            f"references {', '.join(names)} are not rigid with the reference pose: median fit "
            f"residual {np.median(resid):.3g} mm > max_residual_mm {max_residual_mm:g} mm"
        )
    return (
        f"the tracked references ({', '.join(names)}) are collinear or their rotation is "
        "not unique in those frames"
    )
