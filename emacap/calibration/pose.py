"""The reference pose: where a session's reference sensors sit, relative to each
other and to the device, taken from a biteplate or rest recording; the target
every frame's references are fitted onto (:mod:`emacap.calibration.headcorr`).
Positions in mm, in the device frame of the reference recording."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import CalibrationError, UsageError
from ..lazy_scipy import median_abs_deviation
from ..model import FrameBlock
from .rigid import check_spread, fit_rigid

__all__ = ["ReferencePose", "reference_pose", "channel_names"]


def channel_names(channels: Sequence[int]) -> list[str]:
    """``Ch1``-style names of 0-based channels, for messages."""
    return [f"Ch{int(c) + 1}" for c in channels]


@dataclass(eq=False)
class ReferencePose:
    """Where the reference sensors sit relative to each other and to the device.

    Attributes
    ----------
    positions : (k, 3) float64
        Reference sensor positions, mm, in the device frame of the reference
        recording. Must be finite and span a plane (checked on construction).
    channels : tuple of int
        0-based channels of the references in the reference recording, in the
        order of ``positions``.
    n_used, n_dropped : int
        Frames of the segment that went into the median / were dropped as outliers.
    residual_mm : float
        Median rigid-fit residual of the used frames, mm: how rigid the references were.
    segment_s : (float, float)
        Start and end of the segment in the reference recording, seconds.
    source : str or None
        The reference recording's file, if known.
    """

    positions: np.ndarray
    channels: tuple[int, ...]
    n_used: int = 0
    n_dropped: int = 0
    residual_mm: float = 0.0
    segment_s: tuple[float, float] = (0.0, 0.0)
    source: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        p = np.asarray(self.positions, np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise UsageError(f"ReferencePose.positions: shape {p.shape}, expected (k, 3)")
        if len(self.channels) != len(p):
            raise UsageError(f"ReferencePose: {len(self.channels)} channels for {len(p)} positions")
        if not np.isfinite(p).all():
            bad = sorted(
                {int(self.channels[i]) + 1 for i in np.flatnonzero(~np.isfinite(p).all(1))}
            )
            raise CalibrationError(
                f"reference pose has NaN positions (channels {', '.join(map(str, bad))}): "
                "a reference sensor was not tracked in the reference segment"
            )
        check_spread(p, "reference pose", names=channel_names(self.channels))
        self.positions = p
        self.channels = tuple(int(c) for c in self.channels)

    def to_dict(self) -> dict[str, Any]:
        return {
            "positions_mm": self.positions.tolist(),
            "channels": [c + 1 for c in self.channels],  # 1-based, as AG501 Ch numbers
            "n_used": self.n_used,
            "n_dropped": self.n_dropped,
            "residual_mm": self.residual_mm,
            "segment_s": list(self.segment_s),
            "source": self.source,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ReferencePose:
        return cls(
            np.array(d["positions_mm"], np.float64),
            tuple(int(c) - 1 for c in d["channels"]),
            int(d.get("n_used", 0)),
            int(d.get("n_dropped", 0)),
            float(d.get("residual_mm", 0.0)),
            tuple(d.get("segment_s", (0.0, 0.0))),  # type: ignore[arg-type]
            d.get("source"),
        )


def _segment(n: int, rate_hz: float, start_s: float | None, duration_s: float) -> tuple[int, int]:
    if duration_s <= 0:
        raise UsageError(f"duration_s: must be positive, got {duration_s} s")
    length = min(n, max(1, int(round(duration_s * rate_hz))))
    if start_s is None:
        # The middle of the recording: operators start and stop recordings while still moving.
        a = (n - length) // 2
    else:
        a = int(round(start_s * rate_hz))
        if not 0 <= a < n:
            raise UsageError(
                f"start_s: {start_s} s is outside the reference recording (0..{n / rate_hz:.3f} s)"
            )
    return a, min(n, a + length)


def _robust_upper(x: np.ndarray, k: float, floor: float) -> float:
    """median + k·(scaled MAD), at least median + floor: the outlier cut-off."""
    mad = float(median_abs_deviation(x, scale="normal"))
    return float(np.median(x)) + max(k * mad, floor)


def reference_pose(
    frames: FrameBlock,
    ref_channels: Sequence[int],
    rate_hz: float,
    *,
    start_s: float | None = None,
    duration_s: float = 10.0,
    min_frames: int = 25,
    outlier_k: float = 3.5,
    source: str | None = None,
) -> ReferencePose:
    """Robust median pose of the reference sensors over a segment of a recording.

    Every frame of the segment with all references tracked is rigidly aligned to
    a first per-coordinate median, frames whose references do not fit rigidly
    (residual above ``median + outlier_k`` scaled MADs, at least 0.1 mm above
    the median) are dropped, and the pose is the median of the aligned kept
    frames; this is done twice. Aligning first means a slowly drifting head does
    not blur the pose.

    Parameters
    ----------
    frames : FrameBlock
        The reference recording (a biteplate or rest trial), device frame.
    ref_channels : sequence of int
        0-based reference channels.
    rate_hz : float
        Frame rate, Hz.
    start_s : float, optional
        Segment start, s. Default: the segment is centred in the recording.
    duration_s : float
        Segment length, s (the whole recording if shorter).
    min_frames : int
        Fewest usable frames, else :class:`CalibrationError`.
    outlier_k : float
        Outlier cut-off in scaled MADs of the fit residual.
    source : str, optional
        Recorded in the pose.

    Returns
    -------
    ReferencePose
        Positions in the device frame of this recording.
    """
    refs = list(ref_channels)
    if len(refs) < 3:
        raise UsageError(f"ref_channels: {len(refs)} reference channels given, at least 3 needed")
    if len(set(refs)) != len(refs):
        raise UsageError(f"ref_channels: channels repeat ({', '.join(str(c + 1) for c in refs)})")
    for c in refs:
        if not 0 <= c < frames.n_channels:
            raise UsageError(f"ref_channels: channel {c + 1} out of range 1..{frames.n_channels}")
    if len(frames) == 0:
        raise CalibrationError("the reference recording has no frames")
    a, b = _segment(len(frames), rate_hz, start_s, duration_s)
    q = np.asarray(frames.positions[a:b, refs], np.float64)
    seen = np.asarray(np.isfinite(q).all(axis=2))
    q = q[seen.all(axis=1)]
    where = f"reference segment {a / rate_hz:.2f}-{b / rate_hz:.2f} s"
    if len(q):  # degenerate geometry is the more basic fault: report it first
        check_spread(np.median(q, axis=0), f"{where}: references", names=channel_names(refs))
    if len(q) < min_frames:
        counts = seen.sum(axis=0)
        worst = int(np.argmin(counts))
        raise CalibrationError(
            f"{where}: only {len(q)} frames with all references tracked (need {min_frames}); "
            f"Ch{refs[worst] + 1} is tracked in {int(counts[worst])} of {b - a}"
        )
    pose = np.median(q, axis=0)
    keep = np.ones(len(q), bool)
    resid = np.zeros(len(q))
    for _ in range(2):
        fit = fit_rigid(q, pose, max_residual_mm=None)
        resid = fit.residual_mm
        keep = fit.ok & (resid <= _robust_upper(resid[fit.ok], outlier_k, 0.1))
        if keep.sum() < min_frames:
            raise CalibrationError(
                f"{where}: only {int(keep.sum())} frames with rigid references (need {min_frames})"
            )
        aligned = np.matmul(q[keep], fit.rotation[keep].transpose(0, 2, 1))
        pose = np.median(aligned + fit.translation[keep, None], axis=0)
    return ReferencePose(
        pose,
        tuple(refs),
        n_used=int(keep.sum()),
        n_dropped=int((~keep).sum()),
        residual_mm=float(np.median(resid[keep])),
        segment_s=(a / rate_hz, b / rate_hz),
        source=source,
    )
