"""Head correction: rigid fits, reference pose, applying the correction, whole recordings."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation
from synthetic import REFS, axes_from_angles, synth

from emacap.calibration import (
    FilterSettings,
    ReferencePose,
    RigidTransform,
    correct_recording,
    fit_rigid,
    head_correct,
    kabsch_svd,
    occlusal_frame,
    reference_pose,
)
from emacap.calibration.headcorr import DEFAULT_MIN_SPREAD_MM
from emacap.calibration.motion import rotate_angles as _rotate_angles
from emacap.errors import CalibrationError, UsageError
from emacap.model import Channel, ChannelRole, FrameBlock, FrameFlag, SensorLayout
from emacap.recording_info import CoordinateFrame

#: Front, left and right biteplate points (mm, reference frame).
TRIANGLE_BP = (np.array([10.0, 0, 0]), np.array([-30.0, 20, 0]), np.array([-30.0, -20, 0]))
TRIANGLE = np.array([[2.0, 0.0, 6.0], [-88.0, 55.0, 12.0], [-88.0, -55.0, 12.0]])


def _pose_of(s, a: int = 0) -> ReferencePose:
    """The exact device-frame reference pose at frame ``a`` of a synthetic trial."""
    return ReferencePose(s.recording.frames.positions[a, REFS].astype(np.float64), tuple(REFS))


def _head_to_pose_frame(s, a: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The truth's head frame → the output frame of a pose taken at frame ``a``."""
    return s.rotation[a], s.translation[a]


# ---------------------------------------------------------------- rigid fits


@settings(max_examples=150, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    k=st.integers(3, 6),
    noise=st.sampled_from([0.0, 0.05, 2.0]),
    drop=st.booleans(),
)
@example(seed=16052, k=4, noise=0.0, drop=True)  # a tracked subset 0.04 mm off a line
def test_fit_matches_svd_reference(seed: int, k: int, noise: float, drop: bool) -> None:
    rng = np.random.default_rng(seed)
    n = 50
    dst = rng.normal(0, 40, (k, 3))
    rot = Rotation.random(n, random_state=seed % 1000).as_matrix()
    trans = rng.uniform(-100, 100, (n, 3))
    src = np.einsum("nab,kb->nka", rot, dst) + trans[:, None] + rng.normal(0, noise, (n, k, 3))
    if drop and k > 3:
        src[rng.random((n, k)) < 0.2] = np.nan
    w = np.isfinite(src).all(axis=2)
    # Which frames must be fitted: >= 3 tracked points, at least 2 mm off their common line.
    expect_ok = np.zeros(n, bool)
    for i in np.flatnonzero(w.sum(axis=1) >= 3):
        sv = np.linalg.svd(dst[w[i]] - dst[w[i]].mean(axis=0), compute_uv=False)
        expect_ok[i] = np.sqrt(np.sum(sv[1:] ** 2) / w[i].sum()) >= DEFAULT_MIN_SPREAD_MM
    assume(expect_ok.any() and expect_ok[w.all(axis=1)].all())  # the full pose is valid
    fit = fit_rigid(src, dst, max_residual_mm=None)
    assert np.array_equal(fit.ok, expect_ok)
    r_ref, t_ref = kabsch_svd(np.nan_to_num(src[expect_ok]), dst, w[expect_ok].astype(float))
    assert np.allclose(fit.rotation[expect_ok], r_ref, atol=1e-8)
    assert np.allclose(fit.translation[expect_ok], t_ref, atol=1e-6)
    assert np.allclose(np.linalg.det(fit.rotation), 1.0)


def test_fit_handles_half_turns() -> None:
    # Rotations by ~180° have a zero scalar quaternion part (and half turns about a
    # coordinate axis two more zero parts): the eigenvector must come from another
    # column of the adjugate. An occlusal frame can put any such turn into the fit.
    rng = np.random.default_rng(5)
    axes = np.concatenate([np.eye(3), rng.normal(size=(20, 3))])
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([np.full(len(axes), np.pi), np.full(len(axes), np.pi - 1e-3)])
    rot = Rotation.from_rotvec(np.tile(axes, (2, 1)) * angles[:, None]).as_matrix()
    dst = rng.normal(0, 40, (4, 3))
    src = np.einsum("nab,kb->nka", rot.transpose(0, 2, 1), dst)
    fit = fit_rigid(src, dst, max_residual_mm=None)
    assert fit.ok.all()
    assert np.allclose(fit.rotation, rot, atol=1e-8)
    assert fit.residual_mm.max() < 1e-5


def test_fit_never_reflects() -> None:
    # A mirror image has no rigid fit; SVD without the fix would return det = -1.
    dst = np.array([[0.0, 0, 0], [50, 0, 0], [0, 40, 0], [0, 0, 30]])
    src = (dst * [1, 1, -1])[None]
    fit = fit_rigid(src, dst, max_residual_mm=None)
    r_ref, _ = kabsch_svd(src, dst)
    assert np.linalg.det(fit.rotation[0]) == pytest.approx(1.0)
    assert np.allclose(fit.rotation, r_ref, atol=1e-9)
    assert fit.residual_mm[0] > 5


def test_fewer_than_three_references_give_nan_and_flag() -> None:
    s = synth(0.4)
    fb = s.recording.frames.copy()
    fb.positions[10:20, REFS[1]] = np.nan
    out = head_correct(fb, REFS, _pose_of(s))
    bad = (out.flags & FrameFlag.HEAD_INVALID) != 0
    assert bad[10:20].all() and bad.sum() == 10
    assert np.isnan(out.positions[10:20]).all()
    assert np.isfinite(out.positions[~bad]).all()


def test_collinear_references_in_a_frame_are_invalid_not_wild() -> None:
    s = synth(0.4)
    fb = s.recording.frames.copy()
    p = fb.positions
    p[5, REFS[1]] = 0.5 * (p[5, REFS[0]] + p[5, REFS[2]])  # collapse the triangle
    p[6, REFS[1]] = p[6, REFS[0]]  # coincident sensors
    out = head_correct(fb, REFS, _pose_of(s))
    assert (out.flags[5:7] & FrameFlag.HEAD_INVALID).all()
    assert np.isnan(out.positions[5:7]).all()


@pytest.mark.parametrize(
    "points, word",
    [
        (np.array([[0.0, 0, 0], [40, 0, 0], [80, 0.1, 0]]), "collinear"),
        (np.array([[1.0, 2, 3], [1.0, 2, 3.2], [1.1, 2, 3]]), "coincident"),
        (np.array([[0.0, 0, 0], [90, 50, 6], [0.3, 0, 0]]), r"Ch11 and Ch13 coincide \(0.3 mm"),
    ],
)
def test_degenerate_reference_pose_is_an_error(points: np.ndarray, word: str) -> None:
    with pytest.raises(CalibrationError, match=word):
        ReferencePose(points, (10, 11, 12))


def test_reference_pose_with_nan_is_an_error() -> None:
    pts = TRIANGLE.copy()
    pts[1, 2] = np.nan
    with pytest.raises(CalibrationError, match=r"NaN.*channels 12"):
        ReferencePose(pts, (10, 11, 12))


def test_reference_pose_is_robust_to_outlier_frames() -> None:
    s = synth(8.0, head_deg=3, head_mm=3, noise_mm=0.1)
    fb = s.recording.frames.copy()
    rng = np.random.default_rng(1)
    bad = rng.random(len(fb)) < 0.1
    fb.positions[bad, REFS[2]] += np.float32(8.0)  # mistracked frames
    pose = reference_pose(fb, REFS, 250.0)
    assert pose.n_dropped >= 0.9 * bad.sum()
    # The pose's shape must be the true triangle's: compare all pairwise distances.
    true_pose = s.head[0, REFS]
    d = lambda p: np.linalg.norm(p[:, None] - p[None], axis=2)  # noqa: E731
    assert np.abs(d(pose.positions) - d(true_pose)).max() < 0.05
    assert pose.residual_mm < 0.2


def test_reference_pose_needs_enough_tracked_frames() -> None:
    s = synth(1.0)
    fb = s.recording.frames.copy()
    fb.positions[:, REFS[0]] = np.nan
    with pytest.raises(CalibrationError, match="only 0 frames.*Ch11 is tracked in 0 of 250"):
        reference_pose(fb, REFS, 250.0)
    with pytest.raises(CalibrationError, match="reference recording has no frames"):
        reference_pose(fb[:0], REFS, 250.0)


@pytest.mark.parametrize(
    "refs, match",
    [([10, 11], "at least 3"), ([10, 11, 11], "repeat"), ([10, 11, 16], "out of range 1..16")],
)
def test_reference_channels_are_checked(refs: list[int], match: str) -> None:
    s = synth(0.2)
    with pytest.raises(UsageError, match=match):
        reference_pose(s.recording.frames, refs, 250.0)


def test_reference_pose_round_trips_through_dict() -> None:
    pose = ReferencePose(TRIANGLE, (10, 11, 12), 5, 1, 0.1, (0.0, 2.0), "x.pos")
    back = ReferencePose.from_dict(pose.to_dict())
    assert np.array_equal(back.positions, pose.positions) and back.channels == (10, 11, 12)


# ---------------------------------------------------------------- correction


def test_head_correct_recovers_head_frame_motion_exactly() -> None:
    s = synth(2.0, head_deg=30, head_mm=30)
    out = head_correct(s.recording.frames, REFS, _pose_of(s))
    r0, t0 = _head_to_pose_frame(s)
    expected = s.head @ r0.T + t0
    assert not (out.flags & FrameFlag.HEAD_INVALID).any()
    assert np.abs(out.positions - expected).max() < 2e-3  # float32 positions
    # Coil axes follow the head too.
    got = axes_from_angles(out.angles.astype(np.float64))
    assert np.abs(got - s.axes_head @ r0.T).max() < 1e-4


def _rotate_angles_numpy(angles: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """The straightforward rotation (np.arctan2 / np.arcsin), in float64."""
    v = axes_from_angles(angles.astype(np.float64)) @ rot.astype(np.float64).transpose(0, 2, 1)
    v /= np.linalg.norm(v, axis=-1, keepdims=True)  # float32 rotations are not exactly orthogonal
    phi = np.degrees(np.arctan2(v[..., 1], v[..., 0]))
    return np.stack([phi, np.degrees(np.arcsin(np.clip(v[..., 2], -1, 1)))], axis=-1)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 4200),  # crosses the 2048-frame blocks
    nan_frac=st.sampled_from([0.0, 0.1]),
    pole=st.booleans(),
)
def test_rotated_coil_angles_match_the_plain_numpy_rotation(
    seed: int, n: int, nan_frac: float, pole: bool
) -> None:
    rng = np.random.default_rng(seed)
    rot = Rotation.random(n, random_state=seed).as_matrix().astype(np.float32)
    phi = rng.uniform(-400, 400, (n, 5))
    theta = rng.uniform(-90, 90, (n, 5))
    if pole:  # coil axes at and right next to the poles, and exact zeros
        theta[:, :3] = [90.0, -89.999, 0.0]
        phi[:, 2] = 0.0
    angles = np.stack([phi, theta], axis=-1).astype(np.float32)
    angles[rng.random((n, 5, 2)) < nan_frac] = np.nan
    out = np.empty_like(angles)
    _rotate_angles(angles, rot, out)
    want = _rotate_angles_numpy(angles, rot)
    # NaN in either angle of a coil makes both rotated angles NaN, and nothing else.
    nan = np.isnan(angles).any(axis=-1)
    np.testing.assert_array_equal(np.isnan(out), np.repeat(nan[..., None], 2, axis=-1))
    # Compare directions (phi is meaningless at the poles), well below 0.01°.
    got_axes, want_axes = axes_from_angles(out[~nan]), axes_from_angles(want[~nan])
    sep = np.linalg.norm(np.cross(got_axes, want_axes), axis=-1)
    assert np.degrees(np.arcsin(np.minimum(sep, 1.0))).max(initial=0.0) < 1e-4
    assert np.abs(out[~nan][:, 1] - want[~nan][:, 1]).max(initial=0.0) < 1e-4
    assert (np.abs(out[~nan][:, 0]) <= 180).all()


def test_output_transform_is_applied_in_the_same_pass() -> None:
    s = synth(0.5)
    r0, t0 = _head_to_pose_frame(s)
    to_head = RigidTransform(r0, t0).inverse()  # reference frame → truth head frame
    out = head_correct(s.recording.frames, REFS, _pose_of(s), output_transform=to_head)
    assert np.abs(out.positions - s.head).max() < 2e-3


def test_four_references_tolerate_one_missing() -> None:
    s = synth(0.5)
    refs = REFS + [13]  # the biteplate front sensor as a fourth rigid point
    pose = ReferencePose(s.recording.frames.positions[0, refs].astype(float), tuple(refs))
    fb = s.recording.frames.copy()
    fb.positions[::3, 13] = np.nan
    out = head_correct(fb, refs, pose)
    r0, t0 = _head_to_pose_frame(s)
    ok = np.arange(len(fb)) % 3 != 0
    assert not (out.flags & FrameFlag.HEAD_INVALID).any()
    assert np.abs(out.positions[ok, :10] - (s.head[ok, :10] @ r0.T + t0)).max() < 2e-3


def test_loose_reference_beyond_residual_limit_is_flagged() -> None:
    s = synth(0.5)
    fb = s.recording.frames.copy()
    fb.positions[50:, REFS[2]] += np.float32(6.0)
    out = head_correct(fb, REFS, _pose_of(s), max_residual_mm=1.5)
    assert (out.flags[50:] & FrameFlag.HEAD_INVALID).all()
    assert not (out.flags[:50] & FrameFlag.HEAD_INVALID).any()


def test_head_correct_checks_its_arguments() -> None:
    s = synth(0.2)
    with pytest.raises(UsageError, match="3 references"):
        head_correct(s.recording.frames, REFS[:2], _pose_of(s))
    with pytest.raises(UsageError, match="out of range"):
        head_correct(s.recording.frames, [10, 11, 20], _pose_of(s))


def test_empty_block() -> None:
    out = head_correct(FrameBlock.empty(16), REFS, ReferencePose(TRIANGLE, tuple(REFS)))
    assert len(out) == 0


# ---------------------------------------------------------------- whole recordings


def test_correct_recording_filters_and_records_metadata() -> None:
    s = synth(4.0, head_deg=30, head_mm=30, noise_mm=0.1)
    rest = synth(4.0, head_deg=0, head_mm=0, noise_mm=0.1, seed=5)
    pose = reference_pose(rest.recording.frames, REFS, 250.0)
    out = correct_recording(s.recording, REFS, pose)
    r0, t0 = rest.rotation[0], rest.translation[0]
    err = np.linalg.norm(out.frames.positions[:, :10] - (s.head[:, :10] @ r0.T + t0), axis=2)
    inner = slice(50, -50)  # filter start-up transients at the ends
    assert np.sqrt(np.mean(err[inner] ** 2)) < 0.2
    cal = out.info.calibration
    assert cal is not None
    assert out.info.frame is CoordinateFrame.HEAD and cal["frame"] == "head"
    assert cal["filters"]["articulator_cutoff_hz"] == 20.0
    assert cal["filters"]["reference_cutoff_hz"] == 5.0
    assert cal["ref_channels"] == [11, 12, 13]
    assert cal["corrected_fraction"] == 1.0 and cal["head_invalid_cause"] is None
    assert "frame" not in out.metadata and "calibration" not in out.metadata
    assert s.recording.info.frame is CoordinateFrame.DEVICE  # the input is untouched


@pytest.mark.parametrize("rotate", [False, True])
def test_correct_recording_of_some_channels_is_those_channels_of_the_whole(rotate: bool) -> None:
    s = synth(3.0, head_deg=20, head_mm=20, noise_mm=0.1)
    fb = s.recording.frames.copy()
    fb.positions[100:108, 4] = np.nan  # a short hole, filled, in a kept channel
    fb.positions[200:206, REFS[1]] = np.nan  # and in a reference (not kept)
    rec = dataclasses.replace(s.recording, frames=fb)
    pose = _pose_of(s)
    keep = [4, 0, 2, 7]  # any order; the references are not among them
    whole = correct_recording(rec, REFS, pose, rotate_angles=rotate)
    some = correct_recording(rec, REFS, pose, rotate_angles=rotate, channels=keep)
    kept = sorted(keep)
    assert np.array_equal(some.frames.positions[:, kept], whole.frames.positions[:, kept])
    if rotate:
        assert np.array_equal(some.frames.angles[:, kept], whole.frames.angles[:, kept],
                              equal_nan=True)  # fmt: skip
    rest = [c for c in range(fb.n_channels) if c not in kept]
    assert np.isnan(some.frames.positions[:, rest]).all()
    assert some.info.provenance.steps[-1].params["channels"] == [c + 1 for c in kept]
    assert "channels" not in whole.info.provenance.steps[-1].params
    assert (some.frames.flags[100:108] & FrameFlag.INTERPOLATED).all()
    with pytest.raises(UsageError, match=r"^channels: channel 40 out of range 1\.\.16"):
        correct_recording(rec, REFS, pose, channels=[39])


def test_correct_recording_fills_short_gaps_and_keeps_long_ones() -> None:
    s = synth(3.0)
    fb = s.recording.frames.copy()
    fb.positions[100:110, 4] = np.nan  # 40 ms: filled
    fb.positions[300:340, 4] = np.nan  # 160 ms: stays NaN
    fb.positions[500:505, REFS[0]] = np.nan  # 20 ms in a reference: filled before the fit
    rec = dataclasses.replace(s.recording, frames=fb)
    out = correct_recording(rec, REFS, _pose_of(s))
    pos, flags = out.frames.positions, out.frames.flags
    assert np.isfinite(pos[100:110, 4]).all()
    assert np.isnan(pos[300:340, 4]).all()
    assert (flags[100:110] & FrameFlag.INTERPOLATED).all()
    assert (flags[500:505] & FrameFlag.INTERPOLATED).all()
    assert not (flags & FrameFlag.HEAD_INVALID).any()
    r0, t0 = _head_to_pose_frame(s)
    assert np.abs(pos[100:110, 4] - (s.head[100:110, 4] @ r0.T + t0)).max() < 0.3


def test_correct_recording_without_filters_and_with_invalid_frames() -> None:
    s = synth(1.0)
    fb = s.recording.frames.copy()
    fb.positions[40:60, REFS] = np.nan  # 80 ms: too long to fill, frames stay invalid
    rec = dataclasses.replace(s.recording, frames=fb)
    out = correct_recording(rec, REFS, _pose_of(s), filters=FilterSettings(max_gap_s=0.05))
    assert np.isnan(out.frames.positions[40:60]).all()
    assert out.info.calibration is not None
    assert out.info.calibration["head_invalid_frames"] == 20
    raw = correct_recording(rec, REFS, _pose_of(s), filters=FilterSettings.none())
    r0, t0 = _head_to_pose_frame(s)
    ok = np.ones(len(fb), bool)
    ok[40:60] = False
    assert np.abs(raw.frames.positions[ok] - (s.head[ok] @ r0.T + t0)).max() < 2e-3


def test_correct_recording_with_wrong_references_is_an_error() -> None:
    s = synth(0.5)
    with pytest.raises(CalibrationError, match="no frame could be head-corrected"):
        correct_recording(s.recording, [0, 1, 2], _pose_of(s))  # tongue sensors as refs


def test_simulated_trial_is_corrected_to_its_ground_truth() -> None:
    from emacap.simulators.config import SimConfig
    from emacap.simulators.engine import simulate_trial

    rest, rest_truth = simulate_trial(SimConfig(seed=7, head_motion=False, noise_mm=0.1), 6.0)
    refs = rest.layout.references
    pose = reference_pose(rest.frames, refs, rest.rate_hz)
    cfg = SimConfig(seed=8, head_max_deg=30.0, head_max_mm=30.0, noise_mm=0.1)
    rec, truth = simulate_trial(cfg, 6.0)
    out = correct_recording(rec, refs, pose)
    r0, t0 = rest_truth.head_rotation[0], rest_truth.head_translation[0]
    arts = rec.layout.articulators
    expected = truth.positions_head[:, arts] @ r0.T + t0
    err = np.linalg.norm(out.frames.positions[125:-125, arts] - expected[125:-125], axis=2)
    assert np.sqrt(np.mean(err**2)) < 0.15


def test_correct_recording_keeps_names_and_roles_and_records_the_step() -> None:
    s = synth(1.0)
    names = [f"S{i}" for i in range(s.recording.frames.n_channels)]
    roles = [ChannelRole.REFERENCE if i in REFS else ChannelRole.ARTICULATOR for i in range(16)]
    layout = SensorLayout("mine", tuple(Channel(n, r) for n, r in zip(names, roles, strict=True)))
    rec = dataclasses.replace(
        s.recording, layout=layout, metadata={"frame": "device", "pos_header": {"A": "1"}}
    )
    occ = occlusal_frame(*TRIANGLE_BP, mode="occlusal")
    out = correct_recording(rec, REFS, _pose_of(s), occlusal=occ, max_residual_mm=2.0)
    assert out.layout.names == names and [c.role for c in out.layout] == roles
    assert out.frame is CoordinateFrame.OCCLUSAL
    assert (
        out.info.calibration is not None and out.info.calibration["occlusal"]["mode"] == "occlusal"
    )
    assert out.metadata == {"pos_header": {"A": "1"}}  # the stale frame key is gone
    (step,) = out.info.provenance.steps
    assert step.name == "head_correct" and step.tool.startswith("emacap ")
    assert step.params["ref_channels"] == [c + 1 for c in REFS]
    assert step.params["frame"] == "occlusal" and step.params["max_residual_mm"] == 2.0
    with pytest.raises(CalibrationError, match="already in the occlusal frame"):
        correct_recording(out, REFS, _pose_of(s))


@pytest.mark.parametrize(
    ("lost", "cause"),
    [
        ("untracked", r"fewer than 3 references tracked: Ch12 untracked in 75\.0% of frames"),
        (
            "loose",
            r"references Ch11, Ch12, Ch13 are not rigid with the reference pose: median "
            r"fit residual \d+(\.\d+)? mm > max_residual_mm 1\.5 mm",
        ),
    ],
)
def test_correct_recording_names_why_frames_were_not_corrected(lost: str, cause: str) -> None:
    s = synth(2.0)
    fb = s.recording.frames.copy()
    bad = slice(125, 500)  # the last 75% of the frames
    if lost == "untracked":
        fb.positions[bad, REFS[1]] = np.nan
    else:
        fb.positions[bad, REFS[1]] += np.float32(14.0)  # a reference came loose
    rec = dataclasses.replace(s.recording, frames=fb)
    out = correct_recording(rec, REFS, _pose_of(s), filters=FilterSettings.none())
    cal = out.info.calibration
    assert cal is not None
    assert cal["corrected_fraction"] == pytest.approx(0.25)
    assert re.fullmatch(cause, cal["head_invalid_cause"])
    fb.positions[: bad.start] = fb.positions[bad.start]  # now no frame can be corrected
    with pytest.raises(CalibrationError, match="no frame could be head-corrected: "):
        correct_recording(dataclasses.replace(rec, frames=fb), REFS, _pose_of(s))
