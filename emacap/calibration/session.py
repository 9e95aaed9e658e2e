"""Session calibration: calibrate once from a session's calibration recordings, correct every trial.

:func:`calibrate_session` takes the reference pose from a biteplate or rest
recording (:func:`~emacap.calibration.headcorr.reference_pose`) and, with a
biteplate recording, the occlusal frame (:func:`occlusal_from_biteplate`,
axes in :mod:`emacap.calibration.occlusal`). The :class:`SessionCalibration` it
returns is what the session manager stores (``to_dict``, ``save``) and applies
to every trial (``correct``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import FormatError, UsageError
from ..model import FrameBlock, Recording
from .filters import FilterSettings
from .headcorr import ReferencePose, correct_recording, head_correct, reference_pose
from .occlusal import OcclusalFrame, occlusal_frame, read_json, robust_point

__all__ = ["SessionCalibration", "calibrate_session", "occlusal_from_biteplate"]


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
