"""The frame the head views draw in (issue 17, item 3): without a biteplate, the
anatomical head frame of UI and the mastoids, not the tilted device frame; a frame
whose references do not fit keeps the last good head pose instead of vanishing."""

from __future__ import annotations

import numpy as np
import pytest

from emacap.calibration.headcorr import correct_recording
from emacap.calibration.pose import reference_pose
from emacap.model import Channel, FrameBlock, Recording, SensorLayout
from emacap.simulators import SimConfig, simulate_trial
from emacap.viewer.headframe import ANATOMICAL, view_frame


@pytest.fixture(scope="module")
def trial() -> Recording:
    rec, _ = simulate_trial(SimConfig(seed=3), 3.0)  # the simulated head is tilted and nods
    return rec


def _median(rec: Recording, name: str) -> np.ndarray:
    return np.nanmedian(rec.frames.positions[:, rec.layout.index(name)], axis=0)


def test_without_a_biteplate_the_view_is_the_anatomical_head_frame(trial):
    refs = trial.layout.references
    tilted = correct_recording(trial, refs, reference_pose(trial.frames, refs, trial.rate_hz))
    # what head correction alone gives: the device's axes, the head rolled in them
    assert abs(_median(tilted, "LMA")[2] - _median(tilted, "RMA")[2]) > 5.0
    vf = view_frame(trial)
    assert vf.name == ANATOMICAL and vf.anatomical and ANATOMICAL in vf.note
    rec = vf.recording
    ui, lma, rma = (_median(rec, n) for n in ("UI", "LMA", "RMA"))
    np.testing.assert_allclose(ui, 0.0, atol=0.3)  # the origin at the upper incisor
    assert abs(lma[2] - rma[2]) < 0.3 and abs(lma[0] - rma[0]) < 0.3  # level, side by side
    assert lma[1] > 40 and abs(lma[1] + rma[1]) < 0.3  # y to the left, symmetric
    assert lma[0] < -80  # the mastoids behind the incisors: x anterior
    # the axes' words hold for the articulators too
    assert _median(rec, "TT")[0] > _median(rec, "TD")[0]
    assert _median(rec, "UL")[2] > _median(rec, "LL")[2]
    assert _median(rec, "BL")[1] > 0 > _median(rec, "BR")[1]


def test_the_device_frame_only_when_asked(trial):
    vf = view_frame(trial, device=True)
    assert not vf.anatomical and vf.name == "device frame"
    np.testing.assert_array_equal(vf.recording.frames.positions, trial.frames.positions)


def test_a_lost_reference_keeps_the_last_good_head_pose(trial):
    lma = trial.layout.index("LMA")
    pos = trial.frames.positions.copy()
    pos[300:340, lma] = np.nan  # 160 ms without the left mastoid: 2 of 3 references
    lost = Recording(trial.layout, FrameBlock.from_pos_array(np.concatenate(
        [pos, trial.frames.angles, trial.frames.rms[..., None], trial.frames.extra[..., None]], axis=2)),
        trial.rate_hz)  # fmt: skip
    full = view_frame(trial)
    vf = view_frame(lost)
    assert vf.held[300:340].all() and vf.held.sum() == 40
    assert "40 frames with the last good head pose" in vf.note
    assert vf.held_note(320) == "head pose held (last good pose): LMA not tracked"
    assert vf.held_note(100) is None
    drawn = [
        c for c in range(trial.layout.n_channels) if c != lma and np.isfinite(pos[320, c]).all()
    ]
    got = vf.recording.frames.positions[300:340][:, drawn]
    assert np.isfinite(got).all()  # every tracked sensor still drawn
    # the head barely moves in 160 ms: the held pose puts them within a millimetre or two
    want = full.recording.frames.positions[300:340][:, drawn]
    assert np.nanmax(np.linalg.norm(got - want, axis=2)) < 2.0


def test_without_three_references_the_device_frame_says_why():
    layout = SensorLayout("lab", tuple(Channel(n) for n in ("TT", "TB", "UL")))
    pos = np.random.default_rng(1).normal(0, 10, (50, 3, 7)).astype(np.float32)
    vf = view_frame(Recording(layout, FrameBlock.from_pos_array(pos), 250.0))
    assert vf.name == "device frame" and not vf.anatomical
    assert "0 reference sensors, 3 needed" in vf.note and not vf.held.any()


def test_a_session_calibration_without_a_biteplate_becomes_anatomical(trial):
    from emacap.calibration.session import SessionCalibration
    from emacap.viewer.headframe import anatomical_calibration, is_anatomical

    refs = trial.layout.references
    names = tuple(trial.layout.names[c] for c in refs)
    cal = SessionCalibration(reference_pose(trial.frames, refs, trial.rate_hz), names)
    # as the session's palate is traced: in the calibration's own frame, named for what it is
    plain = view_frame(trial, cal)
    assert plain.name == "head frame (device axes)" and not plain.anatomical
    anat = anatomical_calibration(cal)
    assert is_anatomical(anat.occlusal) and set(anat.occlusal.points) == {"UI", "LMA", "RMA"}
    vf = view_frame(trial, anat)
    assert vf.name == ANATOMICAL and vf.anatomical and "session calibration" in vf.note
    lma, rma = _median(vf.recording, "LMA"), _median(vf.recording, "RMA")
    assert abs(lma[2] - rma[2]) < 0.3 and lma[1] > 40 > -40 > rma[1]
    assert anatomical_calibration(anat) is anat  # one with a frame is left as it is
