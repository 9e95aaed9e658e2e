"""Synthetic rigid head motion for the calibration tests, and tests of it.

The head frame here is the simulator's and the occlusal frame's: origin at the
occlusal plane below the upper incisor, x anterior, y left, z up. Ground truth
is exact, so the tests can check corrections to floating-point precision.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from emacap.model import FrameBlock, Recording, SensorLayout

RATE = 250.0
REFS = [10, 11, 12]  # UI, LMA, RMA in medina2022 (0-based)
BP = [13, 14, 15]  # biteplate front, left, right on the spare channels

#: Head-frame rest positions of the medina2022 channels, mm.
HEAD_POINTS = np.array(
    [
        [-45.0, 0.0, 8.0],  # TD
        [-30.0, 0.0, 5.0],  # TB
        [-30.0, -12.0, 2.0],  # BR
        [-30.0, 12.0, 2.0],  # BL
        [-12.0, 0.0, 0.0],  # TT
        [12.0, 0.0, 14.0],  # UL
        [5.0, 24.0, 0.0],  # LC
        [12.0, 0.0, -16.0],  # LL
        [2.0, 0.0, -9.0],  # LI
        [-10.0, 16.0, -12.0],  # LJ
        [2.0, 0.0, 6.0],  # UI
        [-88.0, 55.0, 12.0],  # LMA
        [-88.0, -55.0, 12.0],  # RMA
        [9.0, 0.0, 0.0],  # biteplate front
        [-35.0, 23.0, 0.0],  # biteplate left
        [-35.0, -23.0, 0.0],  # biteplate right
    ]
)
ARTICULATORS = list(range(10))


@dataclass
class Synth:
    recording: Recording
    rotation: np.ndarray  # (n, 3, 3) head → device
    translation: np.ndarray  # (n, 3) mm; device = R @ head + t
    head: np.ndarray  # (n, 16, 3) noise-free head-frame positions, mm
    axes_head: np.ndarray  # (n, 16, 3) unit coil axes, head frame


def _smooth(rng: np.random.Generator, t: np.ndarray, amp: float, fmax: float) -> np.ndarray:
    """A sum of sinusoids below ``fmax`` Hz, bounded by ``amp``."""
    out = np.zeros_like(t)
    freqs = rng.uniform(0.05, fmax, 4)
    for f in freqs:
        out += np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    return amp * out / len(freqs)


def synth(
    seconds: float = 4.0,
    *,
    seed: int = 0,
    head_deg: float = 20.0,
    head_mm: float = 20.0,
    noise_mm: float = 0.0,
    articulate_mm: float = 4.0,
) -> Synth:
    """A medina2022 trial with rigid head motion and smooth articulation."""
    rng = np.random.default_rng(seed)
    n = int(seconds * RATE)
    t = np.arange(n) / RATE
    head = np.repeat(HEAD_POINTS[None], n, axis=0)
    for c in ARTICULATORS:
        for d in range(3):
            head[:, c, d] += _smooth(rng, t, articulate_mm, 6.0)
    rotvec = np.stack([_smooth(rng, t, head_deg, 1.0) for _ in range(3)], axis=1)
    base = Rotation.from_euler("z", 90, degrees=True)  # the subject faces the device's +y
    rot = (base * Rotation.from_rotvec(rotvec, degrees=True)).as_matrix()
    trans = np.array([0.0, 150.0, 20.0]) + np.stack(
        [_smooth(rng, t, head_mm, 1.0) for _ in range(3)], axis=1
    )
    dev = np.einsum("nab,ncb->nca", rot, head) + trans[:, None]
    dev += rng.normal(0.0, noise_mm, dev.shape) if noise_mm else 0.0
    axes = rng.normal(size=(16, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    axes_head = np.repeat(axes[None], n, axis=0)
    axes_dev = np.einsum("nab,ncb->nca", rot, axes_head)
    data = np.zeros((n, 16, 7), np.float32)
    data[:, :, :3] = dev
    data[:, :, 3] = np.rad2deg(np.arctan2(axes_dev[..., 1], axes_dev[..., 0]))
    data[:, :, 4] = np.rad2deg(np.arcsin(axes_dev[..., 2]))
    data[:, :, 5] = 5.0
    rec = Recording(
        SensorLayout.builtin("medina2022"),
        FrameBlock.from_pos_array(data, RATE),
        RATE,
        metadata={"frame": "device"},
        source="synthetic",
    )
    return Synth(rec, rot, trans, head, axes_head)


def axes_from_angles(angles: np.ndarray) -> np.ndarray:
    """(…, 2) phi/theta degrees → (…, 3) unit vectors (the convention of headcorr)."""
    phi, theta = np.deg2rad(angles[..., 0]), np.deg2rad(angles[..., 1])
    return np.stack(
        [np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi), np.sin(theta)], axis=-1
    )


def test_synth_references_are_rigid_and_motion_is_large() -> None:
    s = synth(2.0, head_deg=25, head_mm=25)
    pos = s.recording.frames.positions
    d = np.linalg.norm(pos[:, 11] - pos[:, 12], axis=1)
    assert np.ptp(d) < 1e-3
    angle = Rotation.from_matrix(s.rotation[0].T @ s.rotation).magnitude()
    assert np.degrees(angle).max() > 5.0


def test_synth_angles_encode_the_axes() -> None:
    s = synth(0.5)
    dev_axes = np.einsum("nab,ncb->nca", s.rotation, s.axes_head)
    assert np.allclose(axes_from_angles(s.recording.frames.angles), dev_axes, atol=1e-5)
