"""Rigid head motion: a rest pose in the device, slow drift and occasional nods.

A head-frame point ``p`` (see :mod:`emacap.simulators.articulation`) is at
device position ``R @ p + t`` with ``R = R0 @ Rm`` and ``t = t0 + tm``:
``(R0, t0)`` is the rest pose (seeded, a few tens of degrees and millimetres
away from identity, so head correction is never trivial) and ``(Rm, tm)`` the
motion, a rotation about the head-frame origin (the upper incisors) and a
translation. The motion is drift (low-pass filtered noise, ~1.5 s time
constant) plus nods (raised-cosine bumps 0.6–1.6 s long, mostly pitch, on
average every 6 s), softly saturated so that the rotation angle of ``Rm`` stays
below ``head_max_deg`` and ``|tm|`` below ``head_max_mm``.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import lfilter
from scipy.spatial.transform import Rotation

__all__ = ["rotation_matrices", "rest_pose", "HeadMotion"]

_DRIFT_TAU_S = 1.5
_DRIFT_SHARE = 0.25  # drift std as a share of the bounds; nods make up the rest
_NOD_MEAN_GAP_S = 6.0


def rotation_matrices(rotvec_deg: np.ndarray) -> np.ndarray:
    """Rotation matrices (n, 3, 3) from rotation vectors (n, 3) or (3,) in degrees."""
    return Rotation.from_rotvec(np.atleast_2d(rotvec_deg), degrees=True).as_matrix()


def rest_pose(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A seeded rest pose: ``R0`` (3, 3) and ``t0`` (3,) mm."""
    rv = rng.uniform(-15.0, 15.0, 3)
    t0 = np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(-10, 30)])
    return rotation_matrices(rv)[0], t0


def _soft_clip(v: np.ndarray, bound: float) -> np.ndarray:
    """Scale row vectors (n, 3) so that their norm is ``bound * tanh(|v| / bound)``."""
    if bound <= 0:
        return np.zeros_like(v)
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    scale = np.where(norm > 1e-12, bound * np.tanh(norm / bound) / np.maximum(norm, 1e-12), 1.0)
    return v * scale


class HeadMotion:
    """Head motion on a control grid, rendered in consecutive chunks.

    Parameters
    ----------
    seed:
        Root seed; chunk ``c`` draws its drift noise from ``(seed, 20, c)``,
        the nod schedule from ``(seed, 21)``.
    rate_hz:
        Control-grid rate, Hz.
    t_origin:
        Time (s, audio clock) of grid point 0.
    max_deg, max_mm:
        Bounds of the motion.
    enabled:
        False: no motion (``Rm = I``, ``tm = 0``).
    """

    def __init__(
        self,
        seed: int,
        rate_hz: float,
        t_origin: float,
        max_deg: float,
        max_mm: float,
        enabled: bool = True,
    ) -> None:
        self.seed = seed
        self.rate_hz = rate_hz
        self.t_origin = t_origin
        self.max_deg = max_deg
        self.max_mm = max_mm
        self.enabled = enabled
        a = np.exp(-1.0 / (_DRIFT_TAU_S * rate_hz))
        self._b = [(1 - a) ** 2]
        self._a = [1.0, -2 * a, a * a]
        # White noise through two one-pole sections has this output variance.
        gain = (1 - a) ** 4 * (1 + a * a) / (1 - a * a) ** 3
        self._noise_scale = 1.0 / np.sqrt(gain)
        self._zi = np.zeros((2, 6))
        self._nod_rng = np.random.default_rng([seed, 21])
        self._nods: list[tuple[float, float, np.ndarray]] = []  # (start s, duration s, amp (6,))
        self._next_nod_s = t_origin + self._nod_rng.exponential(_NOD_MEAN_GAP_S / 2)

    def render(self, chunk: int, n: int) -> np.ndarray:
        """Motion (n, 6): rotation vector (degrees, 3) and translation (mm, 3) at grid points
        ``chunk * n … chunk * n + n - 1``. Chunks must be rendered in order."""
        if not self.enabled:
            return np.zeros((n, 6))
        rng = np.random.default_rng([self.seed, 20, chunk])
        white = rng.standard_normal((n, 6)) * self._noise_scale
        drift, self._zi = lfilter(self._b, self._a, white, axis=0, zi=self._zi)
        drift[:, :3] *= _DRIFT_SHARE * self.max_deg
        drift[:, 3:] *= _DRIFT_SHARE * self.max_mm
        t = self.t_origin + (chunk * n + np.arange(n)) / self.rate_hz
        motion = drift + self._nod_sum(t)
        out = np.empty_like(motion)
        out[:, :3] = _soft_clip(motion[:, :3], self.max_deg)
        out[:, 3:] = _soft_clip(motion[:, 3:], self.max_mm)
        return out

    def _nod_sum(self, t: np.ndarray) -> np.ndarray:
        rng = self._nod_rng
        while self._next_nod_s < t[-1]:
            dur = rng.uniform(0.6, 1.6)
            amp = np.zeros(6)
            amp[1] = rng.choice([-1.0, 1.0]) * rng.uniform(0.3, 1.0) * self.max_deg  # pitch
            amp[0], amp[2] = rng.normal(0.0, 0.15 * self.max_deg, 2)
            direction = rng.normal(size=3)
            amp[3:] = direction / np.linalg.norm(direction) * rng.uniform(0.2, 1.0) * self.max_mm
            self._nods.append((self._next_nod_s, dur, amp))
            self._next_nod_s += dur + rng.exponential(_NOD_MEAN_GAP_S)
        self._nods = [nd for nd in self._nods if nd[0] + nd[1] > t[0]]
        out = np.zeros((len(t), 6))
        for start, dur, amp in self._nods:
            u = (t - start) / dur
            inside = (u > 0) & (u < 1)
            if inside.any():
                out[inside] += np.outer(0.5 * (1 - np.cos(2 * np.pi * u[inside])), amp)
        return out
