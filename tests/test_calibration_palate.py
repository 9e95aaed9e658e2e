"""Palate trace: head-corrected point cloud and midsagittal contour."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic import REFS, synth

from emacap.calibration import PalateTrace, ReferencePose, RigidTransform, trace_palate
from emacap.calibration.palate import midsagittal_contour
from emacap.errors import CalibrationError, FormatError, UsageError

ORIGIN = np.array([2.0, 0.0, 0.0])  # occlusal origin in the synthetic head frame


def palate_height(x: np.ndarray) -> np.ndarray:
    """A palate vault: 4 mm behind the incisors, 15 mm at its highest (occlusal frame, mm)."""
    return 4.0 + 11.0 * np.sin(np.pi * np.clip((x + 50.0) / 55.0, 0, 1))


def _tracing(seconds: float = 8.0, lapses: float = 0.2):
    """A sensor swept along the palate of a moving head; returns trial, pose, occlusal."""
    s = synth(seconds, head_deg=20, head_mm=20, seed=2)
    n = len(s.recording.frames)
    t = np.arange(n) / 250.0
    rng = np.random.default_rng(0)
    x = -22.5 + 22.5 * np.sin(2 * np.pi * 0.4 * t)  # back and forth, -45..0 mm
    y = 14.0 * np.sin(2 * np.pi * 0.13 * t) ** 3  # mostly near the midline, some sweeps out
    z = palate_height(x) - 0.03 * y**2
    z -= np.where(rng.random(n) < lapses, rng.uniform(0.5, 4.0, n), 0.0)  # lost contact
    occ_pts = np.column_stack([x, y, z])
    head = occ_pts + ORIGIN
    fb = s.recording.frames.copy()
    fb.positions[:, 4] = np.einsum("nab,nb->na", s.rotation, head) + s.translation
    pose = ReferencePose(fb.positions[0, REFS].astype(float), tuple(REFS))
    r0, t0 = s.rotation[0], s.translation[0]
    occlusal = RigidTransform(r0.T, -r0.T @ t0 - ORIGIN)
    return fb, pose, occlusal, occ_pts


def test_contour_follows_the_palate_and_cloud_is_head_corrected() -> None:
    fb, pose, occlusal, truth = _tracing()
    tr = trace_palate(fb, 4, REFS, pose, occlusal)
    assert np.abs(tr.points - truth).max() < 5e-3  # the motion was removed
    x, z = tr.contour[:, 0], tr.contour[:, 1]
    assert np.all(np.diff(x) > 0)
    inner = (x > -42) & (x < -3)
    assert np.abs(z[inner] - palate_height(x[inner])).max() < 0.8
    assert x.min() < -40 and x.max() > -3


def test_trace_round_trips_through_json(tmp_path) -> None:
    fb, pose, occlusal, _ = _tracing(3.0)
    tr = trace_palate(fb, 4, REFS, pose, occlusal, smooth_mm=3.0)
    path = tmp_path / "palate.json"
    tr.save(path)
    back = PalateTrace.load(path)
    assert np.allclose(back.points, tr.points, atol=1e-4)
    assert np.allclose(back.contour, tr.contour, atol=1e-4)
    assert back.channel == 4 and back.params == {"smooth_mm": 3.0}


def test_bad_trace_files_are_format_errors(tmp_path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text('{"points_mm": [[1, 2]', "utf-8")
    with pytest.raises(FormatError, match="not valid JSON"):
        PalateTrace.load(bad)
    bad.write_text('{"contour": []}', "utf-8")
    with pytest.raises(FormatError, match="not a palate trace"):
        PalateTrace.load(bad)


def test_too_few_points_are_calibration_errors() -> None:
    fb, pose, occlusal, _ = _tracing(1.0)
    fb.positions[20:, 4] = np.nan
    with pytest.raises(CalibrationError, match="only 20 head-corrected points"):
        trace_palate(fb, 4, REFS, pose, occlusal)
    lateral = np.column_stack([np.linspace(-40, 0, 100), np.full(100, 12.0), np.zeros(100)])
    with pytest.raises(CalibrationError, match="midsagittal"):
        midsagittal_contour(lateral)


def test_channel_out_of_range_is_a_usage_error() -> None:
    fb, pose, occlusal, _ = _tracing(1.0)
    with pytest.raises(UsageError, match="^channel: 17 out of range"):
        trace_palate(fb, 16, REFS, pose, occlusal)
