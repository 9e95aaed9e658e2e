"""The occlusal frame from a biteplate recording."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation
from synthetic import BP, HEAD_POINTS, REFS, synth

from emacap.calibration import (
    OcclusalFrame,
    head_correct,
    occlusal_frame,
    occlusal_from_biteplate,
    reference_pose,
)
from emacap.calibration.session import check_biteplate_order
from emacap.errors import CalibrationError, UsageError
from emacap.recording_info import CoordinateFrame

UI_HEAD = HEAD_POINTS[10]


def _session(noise: float = 0.0):
    """Reference pose from a rest trial, and a biteplate trial with head motion."""
    rest = synth(6.0, head_deg=2, head_mm=2, noise_mm=noise, seed=3)
    bite = synth(6.0, head_deg=15, head_mm=15, noise_mm=noise, seed=4)
    pose = reference_pose(rest.recording.frames, REFS, 250.0)
    return pose, bite


@pytest.mark.parametrize(
    "mode, ui, origin_head",
    [
        ("occlusal", True, [UI_HEAD[0], 0.0, 0.0]),  # the incisor dropped onto the biteplane
        ("occlusal", False, HEAD_POINTS[13]),  # the biteplate front sensor
        ("normpos", True, UI_HEAD),  # the incisor sensor itself
    ],
)
def test_biteplate_frame_matches_the_head_frame(mode: str, ui: bool, origin_head) -> None:
    pose, bite = _session()
    occ = occlusal_from_biteplate(
        bite.recording.frames, BP, REFS, pose, ui_channel=REFS[0] if ui else None, mode=mode
    )
    trial = synth(2.0, head_deg=30, head_mm=30, seed=9)
    out = head_correct(trial.recording.frames, REFS, pose, output_transform=occ.transform)
    # The synthetic head frame has its biteplane at z = 0 and x along the midline.
    expected = trial.head - np.asarray(origin_head)
    assert np.abs(out.positions - expected).max() < 5e-3
    assert occ.mode == mode
    assert np.allclose(occ.points["left"][1], -occ.points["right"][1], atol=1e-3)  # y left


def test_noisy_biteplate_frame_is_accurate() -> None:
    pose, bite = _session(noise=0.15)
    occ = occlusal_from_biteplate(bite.recording.frames, BP, REFS, pose, ui_channel=REFS[0])
    assert np.abs(occ.points["front"] - (HEAD_POINTS[13] - [UI_HEAD[0], 0, 0])).max() < 0.1
    z_axis_head = occ.transform.rotation[2]
    assert np.isfinite(z_axis_head).all()


def test_frame_axes_and_dict_round_trip() -> None:
    occ = occlusal_frame([10.0, 0, 0], [-30.0, 20, 0], [-30.0, -20, 0])
    assert np.allclose(occ.transform.rotation, np.eye(3))
    assert np.allclose(occ.points["front"], 0)
    # Swapping left and right flips the frame upside down (still right-handed), never mirrors it.
    flipped = occlusal_frame([10.0, 0, 0], [-30.0, -20, 0], [-30.0, 20, 0])
    assert np.linalg.det(flipped.transform.rotation) == pytest.approx(1.0)
    back = OcclusalFrame.from_dict(occ.to_dict())
    assert np.allclose(back.transform.rotation, occ.transform.rotation) and back.mode == "occlusal"


def test_collinear_biteplate_is_an_error() -> None:
    with pytest.raises(CalibrationError, match="biteplate: sensors are collinear"):
        occlusal_frame([10.0, 0, 0], [0.0, 0, 0], [-10.0, 0, 0])


def test_normpos_needs_the_incisor() -> None:
    with pytest.raises(UsageError, match="normpos"):
        occlusal_frame([10.0, 0, 0], [-30.0, 20, 0], [-30.0, -20, 0], mode="normpos")
    with pytest.raises(UsageError, match="^mode: 'frankfort' is not one of"):
        occlusal_frame([10.0, 0, 0], [-30.0, 20, 0], [-30.0, -20, 0], mode="frankfort")


def test_biteplate_without_the_named_channels_is_an_error() -> None:
    pose, bite = _session()
    fb = bite.recording.frames.copy()
    fb.positions[:, BP[1]] = np.nan  # the left biteplate sensor was never plugged in
    with pytest.raises(CalibrationError, match=r"left sensor \(channel 15\).*0 frames"):
        occlusal_from_biteplate(fb, BP, REFS, pose)


@pytest.mark.parametrize(
    "bp, ui, match",
    [
        ([13, 14, 16], None, "^bp_channels: channel 17 out of range 1..16"),
        ([13, 14], None, "^bp_channels: 2 channels"),
        ([13, 13, 14], None, "^bp_channels: channels repeat"),
        (BP, 4, "^ui_channel: channel 5 is not one of ref_channels"),
    ],
)
def test_biteplate_channel_options_are_checked(bp: list[int], ui, match: str) -> None:
    pose, bite = _session()
    with pytest.raises(UsageError, match=match):
        occlusal_from_biteplate(bite.recording.frames, bp, REFS, pose, ui_channel=ui)


def test_session_calibration_round_trips_and_corrects(tmp_path) -> None:
    import json

    from emacap.calibration import SessionCalibration, calibrate_session

    rest = synth(6.0, head_deg=2, head_mm=2, seed=3)
    bite = synth(6.0, head_deg=15, head_mm=15, seed=4)
    calib = calibrate_session(rest.recording, REFS, biteplate=bite.recording, bp_channels=BP)
    back = SessionCalibration.from_dict(json.loads(json.dumps(calib.to_dict())))
    assert back.references == ("UI", "LMA", "RMA") and back.occlusal is not None
    assert back.channels_in(bite.recording.layout) == REFS
    assert back.biteplate == tuple(bite.recording.layout.names[c] for c in BP)
    trial = synth(2.0, head_deg=30, head_mm=30, seed=9)
    out = back.correct(trial.recording)
    assert out.info.frame is CoordinateFrame.OCCLUSAL
    expected = trial.head - [UI_HEAD[0], 0.0, 0.0]
    assert np.abs(out.frames.positions[75:-75] - expected[75:-75]).max() < 0.05
    head_only = calibrate_session(rest.recording, REFS)
    assert (
        head_only.occlusal is None
        and head_only.correct(trial.recording).info.frame is CoordinateFrame.HEAD
    )


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"bp_channels": BP}, "^biteplate and bp_channels go together"),
        ({"biteplate": "BITE", "bp_channels": BP, "origin": "nose"}, "^origin: 'nose'"),
        (
            {"biteplate": "BITE", "bp_channels": BP, "mode": "normpos", "origin": "front"},
            "^origin: 'front' does not go with mode 'normpos'",
        ),
    ],
)
def test_session_calibration_options_are_checked(kwargs: dict, match: str) -> None:
    from emacap.calibration import calibrate_session

    rest = synth(1.0)
    kwargs = {k: rest.recording if v == "BITE" else v for k, v in kwargs.items()}
    with pytest.raises(UsageError, match=match):
        calibrate_session(rest.recording, REFS, **kwargs)


@pytest.mark.parametrize(
    "order, match",
    [
        ((0, 2, 1), "biteplate sensors 15 and 16 look swapped"),
        ((1, 0, 2), "biteplate sensors 14 and 15 look swapped"),
        ((2, 1, 0), "biteplate sensors 14 and 16 look swapped"),
        ((1, 2, 0), "the biteplate sensors are out of order"),
    ],
)
def test_biteplate_in_the_wrong_order_is_refused(order: tuple[int, ...], match: str) -> None:
    pose, bite = _session()
    bp = [BP[i] for i in order]
    with pytest.raises(UsageError, match=f"^bp_channels: {match}: .*right that fits is 14, 15, 16$"):
        occlusal_from_biteplate(bite.recording.frames, bp, REFS, pose, ui_channel=REFS[0])
    # The incisor alone (origin at the front sensor) is enough to check the order.
    with pytest.raises(UsageError, match=match):
        occlusal_from_biteplate(bite.recording.frames, bp, REFS, pose, incisor_channel=REFS[0])


def test_left_right_swap_names_the_incisor_below_the_plane() -> None:
    pose, bite = _session()
    with pytest.raises(UsageError) as e:
        occlusal_from_biteplate(bite.recording.frames, [13, 15, 14], REFS, pose, ui_channel=REFS[0])
    height = HEAD_POINTS[10][2]  # the synthetic incisor's height above the biteplane, mm
    assert f"reference 11 lies {height:.1f} mm below the biteplane" in str(e.value)


@given(
    rot=st.builds(lambda q: Rotation.from_quat(q).as_matrix(), st.lists(
        st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: sum(x * x for x in q) > 0.1)),
    perm=st.permutations([0, 1, 2]),
    height=st.floats(3.0, 20.0),
)
@settings(max_examples=60, deadline=None)
def test_biteplate_order_is_judged_the_same_in_any_device_orientation(rot, perm, height) -> None:
    # Device axes are arbitrary: only the incisor's side of the plane and nearness count.
    plate = np.array([[10.0, 0, 0], [-30.0, 20, 0], [-30.0, -20, 0]]) @ rot.T
    ui = np.array([-2.0, 0, height]) @ rot.T
    given_order = [plate[i] for i in perm]
    channels = [13 + i for i in perm]
    if list(perm) == [0, 1, 2]:
        check_biteplate_order(given_order, ui, channels, 10)
    else:
        with pytest.raises(UsageError, match="fits is 14, 15, 16"):
            check_biteplate_order(given_order, ui, channels, 10)


def test_an_incisor_on_the_plane_leaves_the_order_unjudged() -> None:
    plate = [np.array([10.0, 0, 0]), np.array([-30.0, -20, 0]), np.array([-30.0, 20, 0])]
    check_biteplate_order(plate, np.array([-2.0, 0, 0.5]), [13, 15, 14], 10)


def test_session_calibration_is_saved_through_the_sidecar_writer(tmp_path) -> None:
    from emacap.calibration import SessionCalibration, calibrate_session

    rest = synth(1.0, seed=3)
    calib = calibrate_session(rest.recording, REFS)
    path = tmp_path / "cal.json"
    calib.save(path)
    with pytest.raises(UsageError, match="exists"):
        calib.save(path, overwrite=False)
    assert path.read_text("utf-8").startswith('{\n  "references": [\n    "UI",')  # indented, strict
    assert SessionCalibration.load(path).references == ("UI", "LMA", "RMA")
    assert [p.name for p in tmp_path.iterdir()] == ["cal.json"]  # no temporary left behind
