"""The software articulograph: determinism, clocks, sync pulses, rigid head, noise, truth."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from emacap.errors import UsageError
from emacap.model import ChannelRole, FrameBlock, FrameFlag, SensorLayout
from emacap.simulators import EmaSimulator, GroundTruth, SimConfig, simulate_trial
from emacap.simulators.head import rest_pose
from emacap.sync.pulses import detect_edges


def _pull(sim: EmaSimulator, sizes: list[int]) -> FrameBlock:
    return FrameBlock.concat([sim.next_frames(n) for n in sizes])


def _same_frames(a: FrameBlock, b: FrameBlock) -> bool:
    return all(
        np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True)
        for f in ("seq", "device_time_ns", "positions", "angles", "rms", "flags")
    )


def test_same_data_whatever_the_block_sizes() -> None:
    cfg = SimConfig(seed=5, rate_hz=300.0, clock_drift_ppm=80.0)
    one = EmaSimulator(cfg)
    many = EmaSimulator(cfg)
    assert _same_frames(one.next_frames(2500), _pull(many, [1, 99, 400, 1000, 1000]))
    a = one.next_audio(100_000).samples
    b = np.concatenate([many.next_audio(n).samples for n in (7, 48_000, 51_993)])
    assert np.array_equal(a, b)
    assert np.array_equal(one.truth.positions_head, many.truth.positions_head, equal_nan=True)


_SPLIT_CFG = SimConfig(seed=17, rate_hz=500.0)
_REFERENCE = EmaSimulator(_SPLIT_CFG).next_frames(3000)


@settings(max_examples=15, deadline=None)
@given(st.lists(st.integers(0, 1500), min_size=1, max_size=8))
def test_any_split_gives_the_same_frames(sizes: list[int]) -> None:
    sim = EmaSimulator(_SPLIT_CFG)
    got = _pull(sim, sizes)
    n = min(len(got), len(_REFERENCE))
    assert _same_frames(got[:n], _REFERENCE[:n])
    assert len(sim.truth) == sum(sizes)


def test_audio_does_not_depend_on_frames_pulled() -> None:
    cfg = SimConfig(seed=2)
    a = EmaSimulator(cfg)
    b = EmaSimulator(cfg)
    b.next_frames(3000)
    assert np.array_equal(a.next_audio(60_000).samples, b.next_audio(60_000).samples)


def test_seeds_differ() -> None:
    a = EmaSimulator(SimConfig(seed=1)).next_frames(500)
    b = EmaSimulator(SimConfig(seed=2)).next_frames(500)
    assert not np.allclose(a.positions, b.positions, equal_nan=True)


@pytest.mark.parametrize("rate", [100.0, 250.0, 1250.0])
def test_rates(rate: float) -> None:
    sim = EmaSimulator(SimConfig(rate_hz=rate, seed=1))
    block = sim.next_frames(int(rate * 2))
    assert len(block) == int(rate * 2)
    assert np.array_equal(block.seq, np.arange(len(block)))
    expected = np.round(np.arange(len(block)) * 1e9 / rate).astype(np.int64)
    assert np.array_equal(block.device_time_ns, expected)
    assert (block.host_time_ns == 0).all()
    # Speech moves the tongue tip by millimetres within 2 s.
    tt = block.positions[:, sim.layout.index("TT")]
    assert np.ptp(tt[:, 2]) > 2.0


@pytest.mark.parametrize("rate", [99.0, 1251.0, float("nan")])
def test_rate_out_of_range(rate: float) -> None:
    with pytest.raises(UsageError, match="rate_hz"):
        SimConfig(rate_hz=rate)


def test_clock_convention_and_sync_pulses() -> None:
    cfg = SimConfig(
        seed=3, rate_hz=250.0, clock_offset_s=0.0371, clock_drift_ppm=-180.0, pulse_period=50
    )
    sim = EmaSimulator(cfg)
    frames = sim.next_frames(2000)
    audio = sim.next_audio(8 * 48000)
    truth = sim.truth
    k = frames.seq
    expected = (0.0371 + k / 250.0 * (1 - 180e-6)) * 48000
    assert np.allclose(truth.audio_position, expected, rtol=0, atol=1e-6)
    assert np.array_equal(frames.flags & FrameFlag.SYNC > 0, k % 50 == 0)

    sync = audio.samples[:, 1].astype(np.float64)
    pulses = truth.audio_position[k % 50 == 0]
    # Band-limited edges: the plateau is the amplitude, the Gibbs overshoot about 9 %.
    mid = np.round(pulses + 24).astype(int)
    assert np.allclose(sync[mid], 0.8, atol=0.01)
    assert 0.8 < sync.max() < 0.8 * 1.1
    edges = detect_edges(sync, 48000.0)
    assert len(edges.positions) == len(pulses)
    assert np.abs(edges.positions - pulses).max() < 0.01  # half-level crossing = a_k
    assert np.allclose(edges.widths, 48.0 * (1 - 180e-6), atol=0.02)  # 1 ms high


def test_negative_offset_starts_mid_stream() -> None:
    cfg = SimConfig(seed=4, clock_offset_s=-0.5)
    sim = EmaSimulator(cfg)
    sim.next_frames(500)
    audio = sim.next_audio(48000).samples[:, 1].astype(np.float64)
    edges = detect_edges(audio, 48000.0).positions
    # Frame 0 (a pulse) was before the audio started; frame 250 is at audio 0.5 s.
    assert len(edges) == 1
    assert edges[0] == pytest.approx(0.5 * 48000 * 1.0, abs=0.01)
    assert sim.truth.audio_position[0] == pytest.approx(-0.5 * 48000)


def test_head_moves_rigidly_within_bounds() -> None:
    cfg = SimConfig(seed=7, noise_mm=0.0, head_max_deg=10.0, head_max_mm=10.0)
    sim = EmaSimulator(cfg)
    frames = sim.next_frames(250 * 40)
    truth = sim.truth
    refs = sim.layout.references
    dev = frames.positions[:, refs].astype(np.float64)
    head = truth.positions_head[:, refs].astype(np.float64)
    for i in range(3):
        for j in range(i + 1, 3):
            d_dev = np.linalg.norm(dev[:, i] - dev[:, j], axis=1)
            d_head = np.linalg.norm(head[:, i] - head[:, j], axis=1)
            assert np.allclose(d_dev, d_head, atol=1e-3)
            assert np.ptp(d_head) < 1e-4  # references are fixed to the skull
    assert np.allclose(truth.positions_device(), frames.positions, atol=1e-3, equal_nan=True)
    # It really moves (nods), and stays within the bounds.
    rel = np.einsum("ji,njk->nik", truth.rest_rotation, truth.head_rotation)
    angle = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    shift = np.linalg.norm(truth.head_translation - truth.rest_translation, axis=1)
    assert 2.0 < angle.max() <= 10.0
    assert 2.0 < shift.max() <= 10.0
    orth = np.einsum("nji,njk->nik", truth.head_rotation, truth.head_rotation)
    assert np.allclose(orth, np.eye(3), atol=1e-9)


def test_no_head_motion_keeps_rest_pose() -> None:
    sim = EmaSimulator(SimConfig(seed=7, head_motion=False))
    sim.next_frames(1000)
    t = sim.truth
    assert np.allclose(t.head_rotation, t.rest_rotation)
    assert np.allclose(t.head_translation, t.rest_translation)
    assert not np.allclose(t.rest_rotation, np.eye(3))  # correction is never trivial


def test_noise_level_and_rms() -> None:
    sim = EmaSimulator(SimConfig(seed=8, noise_mm=0.2))
    frames = sim.next_frames(5000)
    worn = sim.layout.articulators + sim.layout.references
    err = frames.positions[:, worn] - sim.truth.positions_device()[:, worn]
    assert np.std(err) == pytest.approx(0.2, rel=0.05)
    assert (frames.rms[:, worn] > 0).all()
    per_sensor = frames.rms[:, worn].mean(axis=0)
    assert np.ptp(per_sensor) > 1.0  # each sensor has its own rms level


def test_clean_rms_passes_qa_threshold() -> None:
    from emacap.calibration.qa import QaSettings

    limit = QaSettings().rms_threshold
    for seed in range(20):
        sim = EmaSimulator(SimConfig(seed=seed))
        worn = sim.layout.articulators + sim.layout.references
        rms = sim.next_frames(2000).rms[:, worn]
        assert (rms > 1.0).all() and (rms < limit).all(), seed


def test_unused_channels_untracked_unless_biteplate() -> None:
    layout = SensorLayout.builtin("medina2022")
    unused = layout.indices(ChannelRole.UNUSED)
    plain = EmaSimulator(SimConfig(seed=1)).next_frames(10)
    assert np.isnan(plain.positions[:, unused]).all()
    sim = EmaSimulator(SimConfig(seed=1, biteplate=True))
    frames = sim.next_frames(10)
    assert np.isfinite(frames.positions[:, unused]).all()
    bite = sim.truth.positions_head[:, unused]
    assert np.allclose(bite[..., 2], 0.0)  # in the occlusal plane of the head frame
    assert bite[0, 0, 0] > 0 and bite[0, 1, 1] > 0 > bite[0, 2, 1]  # front, left, right


def test_unknown_sensor_name_is_a_usage_error() -> None:
    layout = SensorLayout.generic(4)
    with pytest.raises(UsageError, match="layout: the simulator cannot place sensor 'Ch1'"):
        SimConfig(layout=layout)


def test_mview_names_are_accepted() -> None:
    layout = SensorLayout.from_dict(
        {"channels": [{"name": n} for n in ("TR", "TB", "TT", "UL", "LL", "ML", "JAW", "JAWL")]}
    )
    frames = EmaSimulator(SimConfig(layout=layout)).next_frames(100)
    assert np.isfinite(frames.positions).all()


def test_truth_round_trip(tmp_path) -> None:
    rec, truth = simulate_trial(SimConfig(seed=9, rate_hz=200.0), 2.0)
    assert len(rec.frames) == 400 == len(truth)
    assert rec.audio is not None and rec.audio.shape == (96000, 2)
    assert (rec.info.frame.value, rec.info.sync_channel) == ("device", 1)
    assert rec.info.provenance.sources == ("simulator",) and "simulator" not in rec.metadata
    (step,) = rec.info.provenance.steps
    assert step.name == "simulate" and step.params["rate_hz"] == 200.0
    assert SimConfig.from_dict(step.params) == SimConfig(seed=9, rate_hz=200.0)
    truth.save(tmp_path / "t.npz")
    back = GroundTruth.load(tmp_path / "t.npz")
    assert np.array_equal(back.positions_head, truth.positions_head, equal_nan=True)
    assert np.array_equal(back.audio_position, truth.audio_position)
    assert back.channel_names == truth.channel_names
    assert back.summary() == truth.summary()


def test_trial_in_progress_chunks_is_the_same_trial(monkeypatch) -> None:
    from emacap.simulators import engine

    cfg = SimConfig(seed=2, rate_hz=333.0)  # frames per chunk are not whole numbers
    whole, whole_truth = simulate_trial(cfg, 2.05)
    monkeypatch.setattr(engine, "PROGRESS_CHUNK_S", 0.7)
    steps: list[float] = []
    parts, parts_truth = simulate_trial(cfg, 2.05, on_progress=steps.append)
    assert steps == pytest.approx([0.7, 0.7, 0.65])
    assert len(parts.frames) == round(2.05 * 333.0) and _same_frames(parts.frames, whole.frames)
    assert parts.audio is not None and whole.audio is not None
    assert parts.audio.shape == (round(2.05 * 48000), 2)
    assert np.array_equal(parts.audio, whole.audio)
    assert np.array_equal(parts_truth.audio_position, whole_truth.audio_position)


@given(st.integers(0, 2**32 - 1))
@settings(max_examples=30, deadline=None)
def test_rest_pose_is_the_drawn_rotation_in_degrees(seed: int) -> None:
    """The rest rotation is scipy's rotation of the drawn ±15° vector (degrees, not radians)."""
    from scipy.spatial.transform import Rotation

    r0, _ = rest_pose(np.random.default_rng(seed))
    rv = np.random.default_rng(seed).uniform(-15.0, 15.0, 3)
    assert np.allclose(r0.T @ r0, np.eye(3)) and np.isclose(np.linalg.det(r0), 1.0)
    assert np.allclose(Rotation.from_matrix(r0).as_rotvec(degrees=True), rv)


def test_keep_truth_off() -> None:
    sim = EmaSimulator(SimConfig(keep_truth=False))
    sim.next_frames(10)
    with pytest.raises(UsageError, match="keep_truth"):
        _ = sim.truth
