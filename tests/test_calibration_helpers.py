"""Checks of the synthetic head-motion generator (tests/synthetic.py)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation
from synthetic import axes_from_angles, synth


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
