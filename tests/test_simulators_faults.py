"""Injected faults: dropouts, loose sensor, dropped frames, clock jumps, corrupted bytes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from emacap.errors import UsageError
from emacap.model import FrameBlock
from emacap.simulators import (
    ClockJump,
    EmaSimulator,
    FaultConfig,
    LooseSensor,
    SimConfig,
    corrupt_bytes,
)
from emacap.simulators.faults import dropout_mask


def _sim(**faults) -> EmaSimulator:
    return EmaSimulator(SimConfig(seed=11, faults=FaultConfig(**faults)))


def test_nan_dropouts_match_truth_events() -> None:
    sim = _sim(dropout_rate=0.002, dropout_mean_frames=10)
    frames = sim.next_frames(5000)
    worn = sim.layout.articulators + sim.layout.references
    out = ~frames.valid()[:, worn]
    assert 0.005 < out.mean() < 0.06
    events = [e for e in sim.truth.events if e.kind == "dropout"]
    assert events
    for e in events:
        c = sim.layout.index(e.channel)
        i = int(np.searchsorted(frames.seq, e.seq))
        stop = min(i + e.details["frames"], len(frames))
        assert np.isnan(frames.positions[i:stop, c]).all()
    # The truth keeps the real positions under a dropout.
    assert np.isfinite(sim.truth.positions_head[:, worn]).all()


def test_rms_dropouts_are_tracked_badly() -> None:
    sim = _sim(dropout_rate=0.002, dropout_mode="rms")
    frames = sim.next_frames(5000)
    worn = sim.layout.articulators + sim.layout.references
    assert frames.valid()[:, worn].all()
    bad = frames.rms[:, worn] > 100
    assert bad.any()
    err = np.linalg.norm(frames.positions - sim.truth.positions_device(), axis=2)[:, worn]
    assert err[bad].mean() > 3.0 > err[~bad].mean()


def test_dropout_bursts_continue_across_blocks() -> None:
    rng = np.random.default_rng(0)
    mask, carry, _ = dropout_mask(rng, 10, 2, 0.0, 5.0, np.array([3, 0]))
    assert mask[:3, 0].all() and not mask[3:, 0].any() and not mask[:, 1].any()
    assert (carry == 0).all()
    mask, carry, starts = dropout_mask(np.random.default_rng(1), 50, 3, 0.05, 30.0, np.zeros(3))
    for i, c, length in starts:
        assert mask[i : i + length, c].all()
    assert (carry >= 0).all()


def test_dropped_frames_leave_seq_gaps() -> None:
    sim = _sim(dropped_frame_rate=0.02)
    frames = sim.next_frames(4000)
    lost = {e.seq for e in sim.truth.events if e.kind == "dropped_frame"}
    assert lost
    assert len(frames) == 4000
    assert not lost & set(frames.seq.tolist())
    assert set(range(int(frames.seq[-1]) + 1)) == lost | set(frames.seq.tolist())
    assert len(frames.gaps()) > 0
    assert np.array_equal(sim.truth.seq, frames.seq)


def test_loose_reference_changes_its_distances() -> None:
    loose = FaultConfig(loose_sensor=LooseSensor("LMA", 2.0, 4.0))
    sim = EmaSimulator(SimConfig(seed=12, noise_mm=0.0, faults=loose))
    frames = sim.next_frames(250 * 4)
    lma, rma, ui = (sim.layout.index(n) for n in ("LMA", "RMA", "UI"))
    p = frames.positions.astype(np.float64)
    d = np.linalg.norm(p[:, lma] - p[:, rma], axis=1)
    before, after = d[: 250 * 2].mean(), d[-250:].mean()
    assert np.ptp(d[: 250 * 2]) < 1e-3
    assert 2.5 < after - before <= 4.0 + 1e-3
    d_ui = np.linalg.norm(p[:, lma] - p[:, ui], axis=1)
    assert np.ptp(d_ui[-250:]) < 1e-3 and abs(d_ui[-1] - d_ui[0]) > 2.0
    (event,) = sim.truth.events
    assert (event.kind, event.seq, event.channel) == ("loose_sensor", 500, "LMA")


def test_clock_jump_shifts_sampling_and_device_clock() -> None:
    sim = EmaSimulator(SimConfig(seed=13, faults=FaultConfig(clock_jump=ClockJump(1.0, 3.5))))
    frames = sim.next_frames(500)
    audio = sim.next_audio(48000 * 2).samples[:, 1].astype(np.float64)
    step = np.diff(frames.device_time_ns)
    assert step[249] == 4_000_000 + 3_500_000
    assert (np.delete(step, 249) == 4_000_000).all()
    pos = sim.truth.audio_position
    assert pos[250] - pos[249] == pytest.approx(192 + 168)
    i = np.flatnonzero((audio[:-1] < 0.4) & (audio[1:] >= 0.4))
    edges = i + (0.4 - audio[i]) / (audio[i + 1] - audio[i])
    # Pulse 0 rises at sample 0 (no edge inside the audio); pulse 250 moved by 3.5 ms.
    assert np.allclose(edges, [48000 + 168], atol=1e-3)
    assert [e.kind for e in sim.truth.events] == ["clock_jump"]


def test_faults_do_not_change_clean_channels_noise() -> None:
    clean = EmaSimulator(SimConfig(seed=3)).next_frames(1000)
    f = EmaSimulator(SimConfig(seed=3, faults=FaultConfig(dropout_rate=0.001))).next_frames(1000)
    ok = np.isfinite(f.positions)
    assert np.array_equal(clean.positions[ok], f.positions[ok])


def test_bad_fault_options() -> None:
    with pytest.raises(UsageError, match="dropout_mode"):
        FaultConfig(dropout_mode="zero")
    with pytest.raises(UsageError, match="dropped_frame_rate"):
        FaultConfig(dropped_frame_rate=1.5)
    with pytest.raises(UsageError, match="loose_sensor.channel"):
        SimConfig(faults=FaultConfig(loose_sensor=LooseSensor("XX", 1.0, 2.0)))
    with pytest.raises(UsageError, match="clock_jump.jump_ms"):
        SimConfig(faults=FaultConfig(clock_jump=ClockJump(1.0, -5.0)))


def test_fault_config_round_trip() -> None:
    fc = FaultConfig(
        dropout_rate=0.01,
        loose_sensor=LooseSensor("UI", 1.0, 2.0),
        clock_jump=ClockJump(2.0, 1.5),
        disconnect_every_s=3.0,
    )
    cfg = SimConfig(seed=4, faults=fc)
    assert SimConfig.from_dict(cfg.to_dict()) == cfg


def test_corrupt_bytes_rates() -> None:
    data = bytes(range(256)) * 40
    assert corrupt_bytes(data, 0.0, np.random.default_rng(0)) == data
    assert corrupt_bytes(b"", 0.5, np.random.default_rng(0)) == b""
    a = corrupt_bytes(data, 0.01, np.random.default_rng(1))
    b = corrupt_bytes(data, 0.01, np.random.default_rng(1))
    assert a == b != data
    heavy = corrupt_bytes(data, 1.0, np.random.default_rng(2))
    # A third each of flips, insertions and deletions: the length stays about the same.
    assert abs(len(heavy) - len(data)) < 0.05 * len(data)
    assert sum(x != y for x, y in zip(heavy, data, strict=False)) > 0.5 * len(data)


@settings(max_examples=60, deadline=None)
@given(st.binary(min_size=1, max_size=300), st.floats(0.0, 1.0), st.integers(0, 2**32))
def test_corrupt_bytes_properties(data: bytes, rate: float, seed: int) -> None:
    out = corrupt_bytes(data, rate, np.random.default_rng(seed))
    assert isinstance(out, bytes)
    assert len(out) <= 2 * len(data)
    if rate == 0.0:
        assert out == data


def test_faulty_stream_is_deterministic_whatever_the_block_sizes() -> None:
    cfg = SimConfig(seed=21, faults=FaultConfig(dropped_frame_rate=0.05, dropout_rate=0.001))
    a = EmaSimulator(cfg).next_frames(3000)
    sim = EmaSimulator(cfg)
    b = FrameBlock.concat([sim.next_frames(n) for n in (1000, 1, 1999)])
    assert np.array_equal(a.seq, b.seq)
    assert np.array_equal(a.positions, b.positions, equal_nan=True)
