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

:func:`~emacap.calibration.session.occlusal_from_biteplate` measures the three
points in a biteplate recording; :func:`~emacap.calibration.session.calibrate_session`
runs the whole calibration of a session (reference pose, then occlusal frame).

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

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import CalibrationError, UsageError
from ..lazy_scipy import median_abs_deviation
from .rigid import RigidTransform, check_spread

__all__ = [
    "OcclusalFrame",
    "occlusal_frame",
    "robust_point",
    "MODES",
]

MODES = ("occlusal", "normpos")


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
        raise UsageError(f"mode: {mode!r} is not one of {', '.join(MODES)}")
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
            raise UsageError("mode: 'normpos' puts the upper-incisor reference at the origin; give ui")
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
    cut = np.median(d) + max(k * median_abs_deviation(d, scale="normal"), 0.1)
    return np.asarray(np.median(p[d <= cut], axis=0))
