"""Session calibration: calibrate once from a session's calibration recordings, correct every trial.

:func:`calibrate_session` takes the reference pose from a biteplate or rest
recording (:func:`~emacap.calibration.pose.reference_pose`) and, with a
biteplate recording, the occlusal frame (:func:`occlusal_from_biteplate`,
axes in :mod:`emacap.calibration.occlusal`). The :class:`SessionCalibration` it
returns is what the session manager stores (``to_dict``, ``save``) and applies
to every trial (``correct``).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import CalibrationError, FormatError, UsageError
from ..formats.sidecar import read_json, write_json
from ..model import FrameBlock, Recording
from ..sensors import ChannelRole, SensorLayout
from .correction import CorrectionPlan, plan_correction
from .filters import FilterSettings
from .headcorr import head_correct
from .occlusal import OcclusalFrame, occlusal_frame, robust_point
from .pose import ReferencePose, reference_pose

__all__ = [
    "SessionCalibration",
    "calibrate_session",
    "occlusal_from_biteplate",
    "check_biteplate_order",
    "UI_HEIGHT_MARGIN_MM",
]


def occlusal_from_biteplate(
    frames: FrameBlock,
    bp_channels: Sequence[int],
    ref_channels: Sequence[int],
    reference_pose: ReferencePose,
    *,
    ui_channel: int | None = None,
    incisor_channel: int | None = None,
    mode: str = "occlusal",
) -> OcclusalFrame:
    """Occlusal frame from a biteplate recording.

    Parameters
    ----------
    frames : FrameBlock
        The biteplate recording, device frame.
    bp_channels : sequence of 3 int
        0-based channels of the front, left and right biteplate points.
    ref_channels : sequence of int
        0-based reference channels in ``frames`` (order of ``reference_pose``).
    reference_pose : ReferencePose
        The pose that defines the reference frame.
    ui_channel : int, optional
        0-based channel of the upper-incisor reference (one of ``ref_channels``);
        sets the origin (see the module docstring).
    incisor_channel : int, optional
        0-based channel of the upper-incisor reference (one of ``ref_channels``)
        for :func:`check_biteplate_order`, which refuses a biteplate given in the
        wrong order. Default: ``ui_channel``; with neither, the order is not checked.
    mode : {"occlusal", "normpos"}

    Returns
    -------
    OcclusalFrame
        Its transform maps the reference frame into the occlusal frame.
    """
    bp = list(bp_channels)
    if len(bp) != 3:
        raise UsageError(f"bp_channels: {len(bp)} channels given; need front, left, right")
    if len(set(bp)) != 3:
        raise UsageError(f"bp_channels: channels repeat ({', '.join(str(c + 1) for c in bp)})")
    for c in bp:
        if not 0 <= c < frames.n_channels:
            raise UsageError(
                f"bp_channels: channel {c + 1} out of range 1..{frames.n_channels} "
                "of the biteplate recording"
            )
    refs = list(ref_channels)
    incisor = ui_channel if incisor_channel is None else incisor_channel
    for name, given in (("ui_channel", ui_channel), ("incisor_channel", incisor)):
        if given is not None and given not in refs:
            raise UsageError(f"{name}: channel {given + 1} is not one of ref_channels")
    corrected = head_correct(frames, ref_channels, reference_pose, rotate_angles=False)
    names = ("front", "left", "right")
    pts = [
        robust_point(corrected.positions[:, c], f"biteplate {names[i]} sensor (channel {c + 1})")
        for i, c in enumerate(bp)
    ]
    if incisor is not None:
        check_biteplate_order(pts, reference_pose.positions[refs.index(incisor)], bp, incisor)
    ui = None if ui_channel is None else reference_pose.positions[refs.index(ui_channel)]
    return occlusal_frame(pts[0], pts[1], pts[2], ui=ui, mode=mode)


#: The upper-incisor reference sits on the gum above the incisors, about 8–12 mm
#: above the biteplane; within this margin of the plane its side is not judged.
UI_HEIGHT_MARGIN_MM = 2.0


def _height_above(front: np.ndarray, left: np.ndarray, right: np.ndarray, p: np.ndarray) -> float:
    """Signed distance of ``p`` from the plane of a biteplate, along its up normal, mm."""
    z = np.cross(front - 0.5 * (left + right), left - right)
    return float((p - front) @ z / np.linalg.norm(z))


def check_biteplate_order(
    points: Sequence[np.ndarray], ui: np.ndarray, bp_channels: Sequence[int], ui_channel: int
) -> None:
    """Refuse biteplate points given in the wrong order (front, left, right).

    Two facts of anatomy fix the order whatever the device's axes: the front
    sensor is the one nearest the upper-incisor reference, and that reference
    (on the gum above the incisors) lies above the biteplane. Swapping left and
    right turns the plane's normal, and so the whole occlusal frame, upside
    down; the incisor then appears below the plane.

    Parameters
    ----------
    points : 3 (3,) float arrays
        The biteplate points as given (front, left, right), mm, reference frame.
    ui : (3,) float
        The upper-incisor reference, mm, same frame.
    bp_channels : 3 int
        0-based channels of ``points`` (named 1-based in the message).
    ui_channel : int
        0-based channel of the incisor reference.

    Raises
    ------
    UsageError
        Naming the likely swap and the order that fits, e.g. "bp_channels:
        biteplate sensors 15 and 16 look swapped: ...".
    """
    p = [np.asarray(x, np.float64) for x in points]
    u = np.asarray(ui, np.float64)
    front = int(np.argmin([np.linalg.norm(x - u) for x in p]))
    a, b = (i for i in range(3) if i != front)
    height = _height_above(p[front], p[a], p[b], u)
    if abs(height) < UI_HEIGHT_MARGIN_MM:
        return  # the incisor is too close to the plane to tell up from down
    order = (front, a, b) if height > 0 else (front, b, a)
    if order == (0, 1, 2):
        return
    ch = [int(c) + 1 for c in bp_channels]
    wrong = sorted(ch[i] for i in range(3) if order[i] != i)
    given_h = _height_above(p[0], p[1], p[2], u)
    what = (
        f"biteplate sensors {wrong[0]} and {wrong[1]} look swapped"
        if len(wrong) == 2
        else "the biteplate sensors are out of order"
    )
    side = "below" if given_h < 0 else "above"
    raise UsageError(
        f"bp_channels: {what}: in the order given ({', '.join(map(str, ch))}) the "
        f"upper-incisor reference {ui_channel + 1} lies {abs(given_h):.1f} mm {side} the "
        f"biteplane{' (it sits above it, on the gum)' if side == 'below' else ''} and "
        f"sensor {ch[front]} is the one nearest it (the front); the order front, left, "
        f"right that fits is {', '.join(str(ch[i]) for i in order)}"
    )


@dataclass(eq=False)
class SessionCalibration:
    """What a session's calibration recordings yield, to apply to every trial.

    The references are sensor **names**: a trial's reference channels are found by
    name in its own layout (:meth:`channels_in`), so a trial whose channels are
    ordered differently is corrected by the same sensors, and a trial that lacks
    one is refused, never corrected by whatever sits at a position.

    Attributes
    ----------
    reference_pose : ReferencePose
        Defines the head (reference) frame; its ``channels`` are those of the
        calibration recording (for display only).
    references : tuple of str
        The reference sensors' names, in the order of the pose.
    occlusal : OcclusalFrame or None
        Output in this occlusal frame; ``None``: the head frame.
    biteplate : tuple of str
        The names of the biteplate sensors (front, left, right) the occlusal frame
        came from, for the record; empty without one.
    """

    reference_pose: ReferencePose
    references: tuple[str, ...]
    occlusal: OcclusalFrame | None = None
    biteplate: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        self.references = tuple(str(n) for n in self.references)
        if len(self.references) != len(self.reference_pose.positions):
            raise UsageError(f"references: {len(self.references)} names for a pose of "
                             f"{len(self.reference_pose.positions)} sensors")  # fmt: skip
        if len({n.lower() for n in self.references}) != len(self.references):
            raise UsageError(f"references: names repeat ({', '.join(self.references)})")

    def channels_in(self, layout: SensorLayout, where: str = "recording") -> list[int]:
        """0-based channels of :attr:`references` in ``layout``, by name (or alias).

        Raises
        ------
        CalibrationError
            One line naming ``where`` (the trial) and the first reference sensor it
            lacks, or has but silent (``unused``).
        """
        out = []
        for name in self.references:
            i = layout.find(name)
            if i is None:
                raise CalibrationError(
                    f"{where}: no reference sensor {name} (the calibration's references are "
                    f"{', '.join(self.references)}; this trial has {', '.join(layout.names)})"
                )
            if layout.channels[i].role is ChannelRole.UNUSED:
                raise CalibrationError(f"{where}: reference sensor {name} (Ch{i + 1}) is unused "
                                       "in this trial (no signal)")  # fmt: skip
            out.append(i)
        return out

    def correct(
        self, recording: Recording, filters: FilterSettings | None = None, **options: Any
    ) -> Recording:
        """Filter and head-correct one trial, its references found by name; the
        whole result in memory (:meth:`plan` streams it instead).

        ``options`` (``max_residual_mm``, ``rotate_angles``, ``channels``) go to
        :func:`~.headcorr.correct_recording`.
        """
        return self.plan(recording, filters, **options).to_recording()

    def plan(
        self, recording: Recording, filters: FilterSettings | None = None, **options: Any
    ) -> CorrectionPlan:
        """:meth:`correct` as a :class:`~.correction.CorrectionPlan`: the fits done,
        the corrected frames yielded a block at a time (``blocks``, ``write_pos``)."""
        refs = self.channels_in(recording.layout, recording.source or "recording")
        return plan_correction(
            recording,
            refs,
            self.reference_pose,
            occlusal=self.occlusal,
            filters=filters,
            **options,
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "references": list(self.references),
            "ref_channels": [c + 1 for c in self.reference_pose.channels],
            "biteplate": list(self.biteplate),
            "reference_pose": self.reference_pose.to_dict(),
            "occlusal": None if self.occlusal is None else self.occlusal.to_dict(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "<dict>") -> SessionCalibration:
        """Also reads the ``calibration`` record of a corrected trial (the same keys).

        ``ref_channels`` (1-based) is display only; a record without
        ``references`` (names) is refused: applying it would mean trusting positions.
        """
        if isinstance(d, dict) and "references" not in d and "ref_channels" in d:
            raise FormatError("calibration record names no reference sensors (only channel "
                              "numbers, an older emacap): calibrate again", source)  # fmt: skip
        try:
            occ = d.get("occlusal")
            return cls(
                ReferencePose.from_dict(d["reference_pose"]),
                tuple(str(n) for n in d["references"]),
                None if occ is None else OcclusalFrame.from_dict(occ),
                tuple(str(n) for n in d.get("biteplate") or ()),
            )
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            if isinstance(e, UsageError):
                raise
            msg = f"not a calibration record ({type(e).__name__}: {e})"
            raise FormatError(msg, source) from None

    def save(self, path: str | os.PathLike[str], *, overwrite: bool = True) -> None:
        """Write as JSON, atomically (:func:`emacap.formats.sidecar.write_json`)."""
        write_json(path, self.to_dict(), overwrite=overwrite)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> SessionCalibration:
        """Read :meth:`save` output, or the ``OUT.calibration.json`` of ``emacap headcorrect``."""
        return cls.from_dict(read_json(path), str(path))


def calibrate_session(
    reference: Recording,
    ref_channels: Sequence[int],
    *,
    biteplate: Recording | None = None,
    bp_channels: Sequence[int] | None = None,
    mode: str = "occlusal",
    origin: str = "ui",
    start_s: float | None = None,
    duration_s: float = 10.0,
) -> SessionCalibration:
    """Reference pose (and occlusal frame) from a session's calibration recordings.

    Parameters
    ----------
    reference : Recording
        Biteplate or rest recording for the reference pose (device frame).
    ref_channels : sequence of int
        0-based reference channels; the first is the upper incisor, which the
        biteplate order is checked against (:func:`check_biteplate_order`).
    biteplate : Recording, optional
        Biteplate recording for the occlusal frame (may be ``reference`` itself).
    bp_channels : sequence of 3 int, optional
        0-based front, left, right biteplate channels; required with ``biteplate``.
    mode : {"occlusal", "normpos"}
    origin : {"ui", "front"}
        Occlusal-mode origin: the upper incisor (first reference) or the biteplate front.
    start_s, duration_s : float
        Reference segment (:func:`~.pose.reference_pose`).
    """
    if (biteplate is None) != (bp_channels is None):
        raise UsageError("biteplate and bp_channels go together: give both or neither")
    if origin not in ("ui", "front"):
        raise UsageError(f"origin: {origin!r} is not one of ui, front")
    if mode == "normpos" and origin == "front":
        raise UsageError(
            "origin: 'front' does not go with mode 'normpos', which always puts the upper "
            "incisor at the origin"
        )
    refs = list(ref_channels)
    pose = reference_pose(
        reference.frames,
        refs,
        reference.rate_hz,
        start_s=start_s,
        duration_s=duration_s,
        source=reference.source,
    )
    head = SessionCalibration(pose, tuple(reference.layout.names[c] for c in refs))
    if biteplate is None or bp_channels is None:
        return head
    # the biteplate trial's own channels of the same reference sensors
    bp_refs = head.channels_in(biteplate.layout, biteplate.source or "biteplate")
    occ = occlusal_from_biteplate(
        biteplate.frames,
        bp_channels,
        bp_refs,
        pose,
        ui_channel=bp_refs[0] if origin == "ui" else None,
        incisor_channel=bp_refs[0],
        mode=mode,
    )
    bp_names = tuple(biteplate.layout.names[c] for c in bp_channels)
    return SessionCalibration(pose, head.references, occ, bp_names)
