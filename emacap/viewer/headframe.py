"""The frame the head views draw in, and a head pose that never leaves them blank.

A biteplate trial gives the occlusal frame (:mod:`emacap.calibration.occlusal`).
Without one, head correction alone leaves the device's axes, tilted as the head
sat when the reference pose was taken (10° and more): "anterior" and "up" would
be untrue. The views then draw in the **anatomical head frame** of the
reference sensors at their pose: origin at the upper incisor UI (else the
nasion NAS), x from the mastoids' midpoint towards it, y towards the left
mastoid LMA along the line between the mastoids (made orthogonal to x), z up
(x × y). It is :func:`~emacap.calibration.occlusal.occlusal_frame` with UI as
the front point and the mastoids as left and right, so it is built one way
only. The device frame is drawn only when asked for (``device=True``).

A frame whose references cannot be fitted (one of three lost, a loose one)
comes out of head correction as NaN. The views draw it with the last good
frame's head pose instead (the pose from the remaining references when three
or more are still tracked is head correction's own), and mark it
(:attr:`ViewFrame.held`, :meth:`ViewFrame.held_note`): never a blank head.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..calibration.occlusal import OcclusalFrame, occlusal_frame
from ..calibration.rigid import RigidTransform, fit_rigid
from ..errors import EmaError
from ..model import FrameBlock, FrameFlag, Recording
from ..recording_info import CoordinateFrame
from ..sensors import canonical_name

if TYPE_CHECKING:
    from ..calibration.session import SessionCalibration

__all__ = [
    "ANATOMICAL",
    "ViewFrame",
    "anatomical_calibration",
    "anatomical_frame",
    "frame_name",
    "held_text",
    "hold_pose",
    "is_anatomical",
    "view_frame",
]

#: The name the views give the anatomical head frame.
ANATOMICAL = "anatomical head frame (UI, mastoid midpoint, LMA–RMA)"


def anatomical_frame(names: Sequence[str], positions: np.ndarray) -> OcclusalFrame | None:
    """The anatomical head frame (module docstring) of the reference sensors ``names``
    (lab aliases too) at ``positions`` ((k, 3) mm, in the frame they are given in).

    Returns the transform into it as an :class:`OcclusalFrame` whose ``points`` are
    the three references in the new frame, by name (``UI``, ``LMA``, ``RMA``: how
    :func:`is_anatomical` tells it from a biteplate's), or None when the references
    are not UI (or NAS), LMA and RMA, or lie on a line.
    """
    at = {canonical_name(n): i for i, n in enumerate(names)}
    front = "UI" if "UI" in at else "NAS"
    if not {front, "LMA", "RMA"} <= at.keys():
        return None
    p = np.asarray(positions, np.float64)
    try:
        occ = occlusal_frame(p[at[front]], p[at["LMA"]], p[at["RMA"]])
    except EmaError:  # coinciding or collinear references: no axes
        return None
    return dataclasses.replace(
        occ, points=dict(zip((front, "LMA", "RMA"), occ.points.values(), strict=True))
    )


def is_anatomical(frame: OcclusalFrame | None) -> bool:
    """Whether ``frame`` is an :func:`anatomical_frame` (not a biteplate's occlusal frame)."""
    return frame is not None and "LMA" in frame.points


def anatomical_calibration(calibration: SessionCalibration) -> SessionCalibration:
    """``calibration`` with the anatomical head frame of its references (at its pose) as
    its output frame when it has no occlusal frame; as it is otherwise (or without UI,
    LMA and RMA). What a session's trials and palate should both be drawn in."""
    if calibration.occlusal is not None:
        return calibration
    anat = anatomical_frame(calibration.references, calibration.reference_pose.positions)
    return calibration if anat is None else dataclasses.replace(calibration, occlusal=anat)


def frame_name(output: OcclusalFrame | None, corrected: bool = True) -> str:
    """What the views call the frame of data head-corrected with ``output`` as the
    output frame (``corrected=False``: not head-corrected, the device frame)."""
    if not corrected:
        return "device frame"
    if output is None:
        return "head frame (device axes)"
    return ANATOMICAL if is_anatomical(output) else f"{output.mode} frame"


def hold_pose(
    raw: FrameBlock,
    out: FrameBlock,
    refs: Sequence[int],
    target: np.ndarray,
    last: RigidTransform | None = None,
) -> tuple[FrameBlock, np.ndarray, RigidTransform | None]:
    """``out`` (``raw`` head-corrected onto ``target``) with its blank frames filled.

    Parameters
    ----------
    raw : FrameBlock
        Device-frame positions, mm.
    out : FrameBlock
        The same frames head-corrected; frames flagged
        :attr:`~emacap.model.FrameFlag.HEAD_INVALID` are NaN.
    refs : sequence of int
        0-based reference channels, in the order of ``target``.
    target : (k, 3) float
        The reference pose in the output frame, mm.
    last : RigidTransform, optional
        The last good device → output motion before ``raw`` (a stream's previous block).

    Returns
    -------
    (FrameBlock, (n,) bool, RigidTransform or None)
        The frames, every invalid one mapped by the motion of the last frame whose
        references fitted (the first such frame for those before it, when there is
        no ``last``); which frames were so held (they keep their HEAD_INVALID flag);
        and the last good motion, for the next block.
    """
    invalid = (out.flags & np.uint16(FrameFlag.HEAD_INVALID)) != 0
    fit = fit_rigid(raw.positions[:, list(refs)], np.asarray(target, np.float64))
    good = np.flatnonzero(fit.ok)
    newest = (
        RigidTransform(fit.rotation[good[-1]], fit.translation[good[-1]]) if len(good) else last
    )
    if not invalid.any() or (not len(good) and last is None):
        return out, np.zeros(len(out), bool), newest
    rows = np.flatnonzero(invalid)
    # the last good frame at or before each row; -1: none in this block
    before = np.searchsorted(good, rows, side="right") - 1
    rot = np.empty((len(rows), 3, 3))
    trans = np.empty((len(rows), 3))
    have = before >= 0
    rot[have], trans[have] = fit.rotation[good[before[have]]], fit.translation[good[before[have]]]
    if last is not None:
        rot[~have], trans[~have] = last.rotation, last.translation
    else:  # no earlier pose: the first good one of the block
        rot[~have], trans[~have] = fit.rotation[good[0]], fit.translation[good[0]]
    pos = out.positions.copy()
    src = np.asarray(raw.positions[rows], np.float64)
    pos[rows] = np.einsum("mab,mcb->mca", rot, src) + trans[:, None]
    return dataclasses.replace(out, positions=pos), invalid, newest


@dataclass(frozen=True)
class ViewFrame:
    """A trial as the head views draw it.

    Attributes
    ----------
    recording : Recording
        Positions (mm) in the frame :attr:`name` names.
    name : str
        The frame, as the views' titles name it (``anatomical head frame (…)``,
        ``occlusal frame``, ``device frame``).
    anatomical : bool
        Its axes are anterior, left and up (else the device's, tilted).
    note : str
        One line for the details panel: the frame and what made it.
    held : (n,) bool
        Frames drawn with the last good head pose (their references did not fit).
    ref_names : tuple of str
        The reference sensors, in the order of :attr:`ref_tracked`'s columns.
    ref_tracked : (n, k) bool
        Which reference was tracked in each frame (for :meth:`held_note`).
    """

    recording: Recording
    name: str
    anatomical: bool
    note: str
    held: np.ndarray
    ref_names: tuple[str, ...] = ()
    ref_tracked: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0), bool))

    def held_note(self, index: int) -> str | None:
        """What the views say on frame ``index`` (0-based) when its head pose is held, else None."""
        if not 0 <= index < len(self.held) or not self.held[index]:
            return None
        return held_text(
            [n for n, ok in zip(self.ref_names, self.ref_tracked[index], strict=True) if not ok]
        )


def held_text(lost: Sequence[str]) -> str:
    """What the views say on a frame drawn with the last good head pose; ``lost``: the
    references not tracked in it (none: they were, but did not fit rigidly)."""
    why = f"{', '.join(lost)} not tracked" if lost else "references do not fit rigidly"
    return f"head pose held (last good pose): {why}"


def _as_is(rec: Recording, name: str, anatomical: bool, note: str) -> ViewFrame:
    return ViewFrame(rec, name, anatomical, note, np.zeros(rec.frames.n_frames, bool))


def view_frame(rec: Recording, calibration: Any = None, *, device: bool = False) -> ViewFrame:
    """``rec`` in the frame the head views draw: occlusal when the data or the session
    calibration has one, else the anatomical head frame, the device frame only when
    asked (``device``) or when there are not three references.

    ``calibration`` is a :class:`~emacap.calibration.session.SessionCalibration` or
    None (the trial's own references at rest, their robust median pose, define the
    head frame). A trial that cannot be corrected is drawn in the device frame,
    and :attr:`ViewFrame.note` says why.
    """
    from ..calibration.headcorr import correct_recording
    from ..calibration.pose import reference_pose

    frame = rec.frame
    if frame in (CoordinateFrame.OCCLUSAL, CoordinateFrame.NORMPOS):
        return _as_is(rec, f"{frame.value} frame", True, f"{frame.value} frame")
    if device:
        return _as_is(rec, f"{frame.value} frame", False, f"{frame.value} frame (as asked)")
    refs = list(rec.layout.references) if calibration is None else []
    try:
        if calibration is not None:
            refs = calibration.channels_in(rec.layout, rec.source or "recording")
        if frame is CoordinateFrame.HEAD:
            return _reoriented(rec, refs)
        if len(refs) < 3:
            return _as_is(rec, "device frame", False,
                          f"device frame (not head-corrected: {len(refs)} reference sensors, 3 needed)")  # fmt: skip
        if calibration is None:
            pose = reference_pose(rec.frames, refs, rec.rate_hz, source=rec.source)
            occlusal = anatomical_frame([rec.layout.names[c] for c in refs], pose.positions)
            how = "the trial's references"
        else:
            # the calibration's own frame, which its palate is traced in too
            pose, occlusal, how = (
                calibration.reference_pose,
                calibration.occlusal,
                "session calibration",
            )
        name = frame_name(occlusal)
        out = correct_recording(rec, refs, pose, occlusal=occlusal, rotate_angles=False)
    except EmaError as e:
        return _as_is(rec, "device frame", False, f"device frame (not head-corrected: {e})")
    target = pose.positions if occlusal is None else occlusal.transform.apply(pose.positions)
    frames, held, _ = hold_pose(rec.frames, out.frames, refs, target)
    note = f"{name} (head-corrected by {how})"
    if held.any():
        note += f"; {int(held.sum())} frames with the last good head pose"
    tracked = np.isfinite(rec.frames.positions[:, refs]).all(axis=2)
    return ViewFrame(dataclasses.replace(out, frames=frames), name, occlusal is not None, note, held,
                     tuple(rec.layout.names[c] for c in refs), tracked)  # fmt: skip


def _reoriented(rec: Recording, refs: Sequence[int]) -> ViewFrame:
    """A head-corrected file (device axes at its pose) turned into the anatomical head
    frame of its references' median positions; as it is without UI, LMA and RMA."""
    if len(refs) >= 3:
        median = np.nanmedian(rec.frames.positions[:, list(refs)], axis=0)
        names = [rec.layout.names[c] for c in refs]
        anat = anatomical_frame(names, median) if np.isfinite(median).all() else None
        if anat is not None:
            pos = anat.transform.apply(rec.frames.positions).astype(np.float32)
            frames = dataclasses.replace(rec.frames, positions=pos)
            note = f"{ANATOMICAL} (from the file's head frame)"
            return _as_is(dataclasses.replace(rec, frames=frames), ANATOMICAL, True, note)
    return _as_is(
        rec, "head frame", False, "head frame (as recorded; no UI, LMA and RMA to orient it)"
    )
