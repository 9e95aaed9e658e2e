"""The occlusal (biteplate) coordinate frame.

While the participant bites on a biteplate carrying three sensors (front, left,
right; any of them may be a reference sensor, e.g. the upper incisor as the front
point), the plate's sensors mark the occlusal plane. Expressed in the reference
frame of :mod:`emacap.calibration.headcorr` they define a right-handed frame:

* ``x`` anterior, along the occlusal midline: from the midpoint of the left and
  right sensors towards the front sensor, projected into the plane;
* ``y`` to the subject's left (``z × x``; it agrees with left − right);
* ``z`` up, the normal of the biteplane;
* the midsagittal plane is x–z, the occlusal plane x–y.

:func:`calibrate_session` runs the whole calibration of a session (reference
pose, then occlusal frame) and returns a :class:`SessionCalibration` that the
session manager stores (``to_dict``) and applies to every trial (``correct``).

Origins (``mode``):

``"occlusal"`` (default)
    The upper-incisor reference projected onto the biteplane when its position
    is given, else the biteplate front sensor. ``z`` is then the height above the
    occlusal plane.
``"normpos"``
    Compatible with Carstens NormPos: the biteplane orientation is the x–y plane
    and the upper-incisor sensor itself is the origin (``z = 0`` runs through the
    incisor sensor, parallel to the biteplane). Needs the incisor position.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import CalibrationError, FormatError, UsageError
from ..model import FrameBlock, Recording
from .filters import FilterSettings
from .headcorr import (
    ReferencePose,
    RigidTransform,
    check_spread,
    correct_recording,
    head_correct,
    reference_pose,
)

__all__ = [
    "OcclusalFrame",
    "SessionCalibration",
    "calibrate_session",
    "occlusal_frame",
    "occlusal_from_biteplate",
    "robust_point",
    "read_json",
    "MODES",
]

MODES = ("occlusal", "normpos")


def read_json(path: str | os.PathLike[str], what: str) -> Any:
    """The parsed JSON of a calibration file; :class:`FormatError` names the file."""
    p = Path(path)
    try:
        return json.loads(p.read_text("utf-8"))
    except OSError as e:
        raise FormatError(f"cannot read {what}: {e.strerror}", p) from None
    except json.JSONDecodeError as e:
        raise FormatError(f"invalid JSON: {e.msg}", p, e.pos) from None
    except UnicodeDecodeError as e:
        raise FormatError(f"{what}: not UTF-8 text", p, e.start) from None


@dataclass(eq=False)
class OcclusalFrame:
    """An occlusal frame: where it came from and how to get into it.

    Attributes
    ----------
    transform : RigidTransform
        Reference frame → occlusal frame (``x_occ = R x_ref + t``, mm).
    mode : str
        ``"occlusal"`` or ``"normpos"`` (see the module docstring).
    points : dict of str to (3,) float64
        The defining points (``front``, ``left``, ``right``, ``ui`` if used), mm,
        in the *occlusal* frame: a record for the operator to check.
    """

    transform: RigidTransform
    mode: str = "occlusal"
    points: dict[str, np.ndarray] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "axes": "x anterior, y left, z up (midsagittal x-z, occlusal plane x-y)",
            **self.transform.to_dict(),
            "points_mm": {k: np.asarray(v).tolist() for k, v in self.points.items()},
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> OcclusalFrame:
        return cls(
            RigidTransform.from_dict(d),
            str(d.get("mode", "occlusal")),
            {k: np.asarray(v, np.float64) for k, v in d.get("points_mm", {}).items()},
        )


def occlusal_frame(
    front: np.ndarray,
    left: np.ndarray,
    right: np.ndarray,
    *,
    ui: np.ndarray | None = None,
    mode: str = "occlusal",
) -> OcclusalFrame:
    """The occlusal frame of three biteplate points.

    Parameters
    ----------
    front, left, right : (3,) float
        Biteplate sensor positions, mm, in the reference frame.
    ui : (3,) float, optional
        Upper-incisor reference position, mm, reference frame.
    mode : {"occlusal", "normpos"}
        Origin convention (module docstring).

    Returns
    -------
    OcclusalFrame
    """
    if mode not in MODES:
        raise UsageError(f"--mode: {mode!r} is not one of {', '.join(MODES)}")
    f, lft, rgt = (np.asarray(p, np.float64) for p in (front, left, right))
    check_spread(np.stack([f, lft, rgt]), "biteplate", names=("front", "left", "right"))
    lateral = lft - rgt
    anterior = f - 0.5 * (lft + rgt)
    z = np.cross(anterior, lateral)
    z /= np.linalg.norm(z)
    x = anterior - (anterior @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    rot = np.stack([x, y, z])  # rows: the new axes in reference-frame coordinates
    if mode == "normpos":
        if ui is None:
            raise UsageError("--mode normpos: the upper-incisor reference (its channel) is needed")
        origin = np.asarray(ui, np.float64)
    elif ui is not None:
        u = np.asarray(ui, np.float64)
        origin = u - ((u - f) @ z) * z  # the incisor dropped onto the biteplane
    else:
        origin = f
    tr = RigidTransform(rot, -rot @ origin)
    pts = {"front": tr.apply(f), "left": tr.apply(lft), "right": tr.apply(rgt)}
    if ui is not None:
        pts["ui"] = tr.apply(np.asarray(ui, np.float64))
    return OcclusalFrame(tr, mode, pts)


def robust_point(points: np.ndarray, what: str, min_points: int = 25, k: float = 3.5) -> np.ndarray:
    """Median of a cloud of repeated measurements of one point, outliers dropped.

    Parameters
    ----------
    points : (n, 3) float
        mm; NaN rows are ignored.
    what : str
        Names the point in errors.

    Returns
    -------
    (3,) float64
        mm.
    """
    p = np.asarray(points, np.float64)
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) < min_points:
        raise CalibrationError(f"{what}: tracked in only {len(p)} frames (need {min_points})")
    med = np.median(p, axis=0)
    d = np.linalg.norm(p - med, axis=1)
    cut = np.median(d) + max(k * 1.4826 * np.median(np.abs(d - np.median(d))), 0.1)
    return np.asarray(np.median(p[d <= cut], axis=0))


def occlusal_from_biteplate(
    frames: FrameBlock,
    bp_channels: Sequence[int],
    ref_channels: Sequence[int],
    reference_pose: ReferencePose,
    *,
    ui_channel: int | None = None,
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
    mode : {"occlusal", "normpos"}

    Returns
    -------
    OcclusalFrame
        Its transform maps the reference frame into the occlusal frame.
    """
    bp = list(bp_channels)
    if len(bp) != 3:
        raise UsageError(f"--bp: {len(bp)} channels given; need front,left,right")
    if len(set(bp)) != 3:
        raise UsageError(f"--bp: channels repeat ({', '.join(str(c + 1) for c in bp)})")
    for c in bp:
        if not 0 <= c < frames.n_channels:
            raise UsageError(
                f"--bp: channel {c + 1} out of range 1..{frames.n_channels} of the biteplate recording"
            )
    ui_index = None
    if ui_channel is not None:
        if ui_channel not in ref_channels:
            raise UsageError(
                f"--origin: channel {ui_channel + 1} is not one of the --refs channels"
            )
        ui_index = list(ref_channels).index(ui_channel)
    corrected = head_correct(frames, ref_channels, reference_pose, rotate_angles=False)
    names = ("front", "left", "right")
    pts = [
        robust_point(corrected.positions[:, c], f"biteplate {names[i]} sensor (channel {c + 1})")
        for i, c in enumerate(bp)
    ]
    ui = None if ui_index is None else reference_pose.positions[ui_index]
    return occlusal_frame(pts[0], pts[1], pts[2], ui=ui, mode=mode)


@dataclass(eq=False)
class SessionCalibration:
    """What a session's calibration recordings yield, to apply to every trial.

    Attributes
    ----------
    reference_pose : ReferencePose
        Defines the head (reference) frame.
    ref_channels : tuple of int
        0-based reference channels of the trials, in the order of the pose.
    occlusal : OcclusalFrame or None
        Output in this occlusal frame; ``None``: the head frame.
    """

    reference_pose: ReferencePose
    ref_channels: tuple[int, ...]
    occlusal: OcclusalFrame | None = None

    def correct(
        self, recording: Recording, filters: FilterSettings | None = None, **options: Any
    ) -> Recording:
        """Filter and head-correct one trial.

        ``options`` (``max_residual_mm``, ``rotate_angles``) go to
        :func:`~.headcorr.correct_recording`.
        """
        return correct_recording(
            recording,
            self.ref_channels,
            self.reference_pose,
            occlusal=self.occlusal,
            filters=filters,
            **options,
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "ref_channels": [c + 1 for c in self.ref_channels],
            "reference_pose": self.reference_pose.to_dict(),
            "occlusal": None if self.occlusal is None else self.occlusal.to_dict(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "<dict>") -> SessionCalibration:
        """Also reads the ``calibration`` record of a corrected trial (the same keys)."""
        try:
            occ = d.get("occlusal")
            return cls(
                ReferencePose.from_dict(d["reference_pose"]),
                tuple(int(c) - 1 for c in d["ref_channels"]),
                None if occ is None else OcclusalFrame.from_dict(occ),
            )
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            if isinstance(e, UsageError):
                raise
            msg = f"not a calibration record ({type(e).__name__}: {e})"
            raise FormatError(msg, source) from None

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write as JSON."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n", "utf-8")

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> SessionCalibration:
        """Read :meth:`save` output, or the ``OUT.calibration.json`` of ``emacap headcorrect``."""
        return cls.from_dict(read_json(path, "calibration"), str(path))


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
        0-based reference channels; the first is the upper incisor.
    biteplate : Recording, optional
        Biteplate recording for the occlusal frame (may be ``reference`` itself).
    bp_channels : sequence of 3 int, optional
        0-based front, left, right biteplate channels; required with ``biteplate``.
    mode : {"occlusal", "normpos"}
    origin : {"ui", "front"}
        Occlusal-mode origin: the upper incisor (first reference) or the biteplate front.
    start_s, duration_s : float
        Reference segment (:func:`~.headcorr.reference_pose`).
    """
    if (biteplate is None) != (bp_channels is None):
        raise UsageError("--biteplate and --bp go together: give both or neither")
    if origin not in ("ui", "front"):
        raise UsageError(f"--origin: {origin!r} is not one of ui, front")
    if mode == "normpos" and origin == "front":
        raise UsageError("--origin front: NormPos mode always puts the upper incisor at the origin")
    refs = list(ref_channels)
    pose = reference_pose(
        reference.frames,
        refs,
        reference.rate_hz,
        start_s=start_s,
        duration_s=duration_s,
        source=reference.source,
    )
    occ = None
    if biteplate is not None and bp_channels is not None:
        ui = refs[0] if origin == "ui" else None
        occ = occlusal_from_biteplate(
            biteplate.frames, bp_channels, refs, pose, ui_channel=ui, mode=mode
        )
    return SessionCalibration(pose, tuple(refs), occ)
