"""Palate trace: the hard palate's shape from a sensor swept along it.

In a calibration trial the operator (or the participant's tongue tip) moves a
sensor along the roof of the mouth. Head-corrected and expressed in the occlusal
frame (x anterior, y left, z up; see :mod:`emacap.calibration.occlusal`), the
sensor's positions form a point cloud on the palate surface. The midsagittal
contour is the upper envelope of the points near ``y = 0``: a high percentile of
``z`` in 1 mm bins of ``x``, bridged across empty bins and smoothed with a
Gaussian kernel. The viewer draws it behind the tongue and the corpus export
stores it with every speaker.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.ndimage import gaussian_filter1d

from ..errors import CalibrationError, FormatError, UsageError
from ..formats.sidecar import read_json, write_json
from ..model import FrameBlock
from .headcorr import head_correct
from .pose import ReferencePose
from .rigid import RigidTransform

__all__ = ["PalateTrace", "midsagittal_contour", "trace_palate"]


@dataclass(eq=False)
class PalateTrace:
    """A traced palate.

    Attributes
    ----------
    points : (n, 3) float64
        Head-corrected sensor positions on the palate, mm, occlusal frame.
    contour : (m, 2) float64
        Smoothed midsagittal contour ``(x, z)``, mm, x increasing (posterior → anterior).
    channel : int
        0-based channel that was traced.
    params : dict
        How the contour was made (band, bin, percentile, smoothing).
    """

    points: np.ndarray
    contour: np.ndarray
    channel: int = -1
    params: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "frame": "occlusal (x anterior, y left, z up), mm",
            "channel": self.channel + 1,
            "points_mm": np.round(self.points, 4).tolist(),
            "contour_xz_mm": np.round(self.contour, 4).tolist(),
            "params": self.params,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "<dict>") -> PalateTrace:
        try:
            pts = np.asarray(d["points_mm"], np.float64).reshape(-1, 3)
            con = np.asarray(d["contour_xz_mm"], np.float64).reshape(-1, 2)
            return cls(pts, con, int(d.get("channel", 0)) - 1, dict(d.get("params", {})))
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise FormatError(f"not a palate trace ({type(e).__name__}: {e})", source) from None

    def save(self, path: str | os.PathLike[str], *, overwrite: bool = True) -> None:
        """Write as JSON, atomically (:func:`emacap.formats.sidecar.write_json`)."""
        write_json(path, self.to_dict(), overwrite=overwrite)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> PalateTrace:
        return cls.from_dict(read_json(path), str(path))


def midsagittal_contour(
    points: np.ndarray,
    *,
    band_mm: float = 4.0,
    bin_mm: float = 1.0,
    percentile: float = 90.0,
    smooth_mm: float = 2.0,
    min_points_per_bin: int = 3,
) -> np.ndarray:
    """Smoothed upper envelope of palate points near the midsagittal plane.

    Parameters
    ----------
    points : (n, 3) float
        mm, occlusal frame (the midsagittal plane is ``y = 0``).
    band_mm : float
        Points with ``|y| <= band_mm`` count as midsagittal.
    bin_mm : float
        Bin width along x, mm.
    percentile : float
        Percentile of z per bin: a high one follows the surface the sensor
        touched rather than the tracing's lapses away from it.
    smooth_mm : float
        Standard deviation of the Gaussian smoothing along x, mm (0: none).
    min_points_per_bin : int
        Bins with fewer points are bridged by linear interpolation.

    Returns
    -------
    (m, 2) float64
        ``(x, z)`` at bin centres, mm, x increasing.
    """
    if band_mm <= 0 or bin_mm <= 0:
        raise UsageError("palate: band_mm and bin_mm must be positive")
    p = np.asarray(points, np.float64)
    p = p[np.isfinite(p).all(axis=1)]
    mid = p[np.abs(p[:, 1]) <= band_mm]
    if len(mid) < 2 * min_points_per_bin:
        raise CalibrationError(
            f"palate trace: only {len(mid)} points within {band_mm} mm of the midsagittal plane"
        )
    lo = np.floor(mid[:, 0].min() / bin_mm) * bin_mm
    idx = ((mid[:, 0] - lo) / bin_mm).astype(np.int64)
    nbins = int(idx.max()) + 1
    order = np.argsort(idx, kind="stable")
    counts = np.bincount(idx, minlength=nbins)
    starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
    z_sorted = mid[order, 2]
    zb = np.full(nbins, np.nan)
    for b in np.flatnonzero(counts >= min_points_per_bin):
        zb[b] = np.percentile(z_sorted[starts[b] : starts[b] + counts[b]], percentile)
    have = np.flatnonzero(np.isfinite(zb))
    if len(have) < 2:
        raise CalibrationError("palate trace: fewer than two populated bins along x")
    centres = lo + (np.arange(nbins) + 0.5) * bin_mm
    span = slice(have[0], have[-1] + 1)
    x = centres[span]
    z = np.interp(x, centres[have], zb[have])
    if smooth_mm > 0:
        z = gaussian_filter1d(z, smooth_mm / bin_mm, mode="nearest")
    return np.column_stack([x, z])


def trace_palate(
    frames: FrameBlock,
    channel: int,
    ref_channels: list[int],
    reference_pose: ReferencePose,
    occlusal: RigidTransform,
    *,
    min_points: int = 50,
    **contour_options: Any,
) -> PalateTrace:
    """Head-correct a palate-tracing trial and extract the palate contour.

    Parameters
    ----------
    frames : FrameBlock
        The palate trial, device frame.
    channel : int
        0-based channel of the tracing sensor.
    ref_channels : list of int
        0-based reference channels (order of ``reference_pose``).
    reference_pose : ReferencePose
    occlusal : RigidTransform
        Reference frame → occlusal frame (``OcclusalFrame.transform``).
    min_points : int
        Fewest head-corrected points, else :class:`CalibrationError`.
    **contour_options
        Passed to :func:`midsagittal_contour`.

    Returns
    -------
    PalateTrace
    """
    if not 0 <= channel < frames.n_channels:
        raise UsageError(f"channel: {channel + 1} out of range 1..{frames.n_channels}")
    corrected = head_correct(
        frames, ref_channels, reference_pose, output_transform=occlusal, rotate_angles=False
    )
    pts = np.asarray(corrected.positions[:, channel], np.float64)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) < min_points:
        raise CalibrationError(
            f"palate trace: channel {channel + 1} has only {len(pts)} head-corrected points "
            f"(need {min_points})"
        )
    contour = midsagittal_contour(pts, **contour_options)
    return PalateTrace(pts, contour, channel, dict(contour_options))
