"""synchronize(): pulses first, host time as fallback, QA flags, and the bad inputs of the issue."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from synthetic import AUDIO_RATE, RATE, Trial, delay_pulses, make_trial

from emacap.errors import FormatError, SyncError, UsageError
from emacap.model import FrameBlock, FrameFlag, Recording, SensorLayout
from emacap.sync import ClockModel, SyncResult, synchronize, synchronize_recording


def err_samples(tr: Trial, model: ClockModel) -> np.ndarray:
    return model.position(tr.frames.seq) - tr.truth


def run(tr: Trial, live: bool = False, **kw):
    audio = tr.blocks if live else tr.audio
    return synchronize(tr.frames, audio, frame_rate_hz=RATE, audio_rate_hz=AUDIO_RATE, **kw)


@pytest.mark.parametrize(("drift", "polarity"), [(200.0, 1), (-200.0, -1)])
def test_pulses_give_sample_accurate_alignment(drift, polarity):
    tr = make_trial(40.0, offset_s=0.23, drift_ppm=drift, polarity=polarity, dc=0.05, noise=0.02)
    r = run(tr)
    e = err_samples(tr, r.model)
    assert np.sqrt(np.mean(e**2)) <= 0.1 and np.abs(e).max() <= 0.5
    q = r.quality
    assert q.method == "pulses" and q.flags == ["sync: pulses"] and q.ok
    assert q.drift_ppm == pytest.approx(drift, abs=0.5)
    assert q.offset_s == pytest.approx(0.23, abs=1e-5)
    assert q.pulses_expected == q.pulses_used == 40 and q.pulses_rejected == 0
    assert q.residual_rms_us is not None and q.residual_rms_us < 5
    assert 0 < q.expected_rms_us < 1
    assert r.edges is not None and r.edges.polarity == polarity
    # the pulses the fit used, for plots: every second's frame, all within a few µs
    assert r.pulses is not None and r.pulses.used.all()
    np.testing.assert_array_equal(r.pulses.seq, np.arange(40) * 250)
    assert np.abs(r.pulses.residual_us(r.model)).max() < 10


def _results_of_every_method() -> list[SyncResult]:
    live = make_trial(10.0, drift_ppm=60.0, host_jitter_s=0.002)
    one = make_trial(3.0, offset_s=0.3, audio_s=1.6)
    one.audio[: int(0.75 * AUDIO_RATE), 1] = 0.0
    jump = make_trial(10.0)
    jump.frames.flags[1200] |= FrameFlag.CLOCK_JUMP
    return [
        run(live),
        run(live, live=True, sync_channel=None),
        run(one),
        synchronize(jump.frames, jump.audio, frame_rate_hz=RATE),
    ]


def test_model_and_quality_round_trip_through_json_and_hdf5(tmp_path):
    import h5py

    results = _results_of_every_method()
    methods = [r.quality.method for r in results]
    assert methods == ["pulses", "host-time", "nominal", "pulses"]
    assert len(results[-1].model.segments) == 2
    with h5py.File(tmp_path / "trials.h5", "w") as f:
        for i, r in enumerate(results):
            # strict JSON (no NaN), as the trial recorder stores it
            f.create_group(str(i)).attrs["sync"] = json.dumps(r.to_dict(), allow_nan=False)
    with h5py.File(tmp_path / "trials.h5", "r") as f:
        back = [SyncResult.from_dict(json.loads(f[str(i)].attrs["sync"])) for i in range(4)]
    for r, b in zip(results, back, strict=True):
        assert b.model == r.model and b.quality == r.quality and b.edges is None
        assert b.quality.flags == r.quality.flags and b.quality.notes == r.quality.notes


@pytest.mark.parametrize(
    "bad",
    [
        [],
        {"model": {}},
        {"model": {"frame_rate_hz": 250}, "quality": {}},
        {"model": "x", "quality": {}},
        {"quality": {"method": "pulses"}, "model": None},
    ],
)
def test_malformed_sync_metadata_is_a_format_error(bad):
    with pytest.raises(FormatError, match="0001.h5"):
        SyncResult.from_dict(bad, "0001.h5")


def test_malformed_quality_is_a_format_error():
    good = run(make_trial(4.0)).to_dict()
    del good["quality"]["drift_ppm"]
    with pytest.raises(FormatError, match="t.json.*drift_ppm"):
        SyncResult.from_dict(good, "t.json")
    good = run(make_trial(4.0)).to_dict()
    good["quality"]["flags"] = "sync: pulses"
    with pytest.raises(FormatError, match="flags"):
        SyncResult.from_dict(good, "t.json")
    good["quality"]["flags"] = ["sync: pulses"]
    good["quality"]["added_later"] = 1  # newer metadata still loads
    assert SyncResult.from_dict(good).quality.flags == ["sync: pulses"]


def test_recording_starts_mid_stream_with_host_alignment():
    # the device has been running for an hour; audio starts 0.7 s before the first frame
    tr = make_trial(30.0, first_seq=900_017, offset_s=0.7, drift_ppm=80.0, host_jitter_s=0.002)
    r = run(tr, live=True)
    assert r.quality.method == "pulses"
    assert np.abs(err_samples(tr, r.model)).max() < 0.5
    assert r.quality.pulses_used == r.quality.pulses_expected


def test_silent_sync_channel_falls_back_to_host_time_and_says_so():
    tr = make_trial(30.0, offset_s=0.2, drift_ppm=120.0, amplitude=0.0, host_jitter_s=0.002)
    r = run(tr, live=True)
    q = r.quality
    assert q.method == "host-time"
    assert q.flags[:2] == ["sync: host-time", "sync-channel-silent"]
    assert any("silent" in n for n in q.notes)
    e_s = err_samples(tr, r.model) / AUDIO_RATE
    assert np.sqrt(np.mean(e_s**2)) < 1e-3
    assert q.residual_rms_us is None
    # honest: the expected error includes an unobservable latency asymmetry ~ the jitter
    assert 1000 < q.expected_rms_us < 4000 and "expected-error>1ms" in q.flags
    assert any("latency asymmetry" in n for n in q.notes)
    measured = synchronize(
        tr.frames, tr.blocks, frame_rate_hz=RATE, sync_channel=None, latency_uncertainty_s=1e-4
    ).quality
    assert measured.expected_rms_us < 200 and "expected-error>1ms" not in measured.flags


def test_silent_sync_channel_in_a_file_is_an_error():
    tr = make_trial(5.0, amplitude=0.0)
    with pytest.raises(SyncError, match="silent.*no host time|no usable sync pulses.*silent"):
        run(tr)


def test_clipped_sync_channel_is_flagged():
    tr = make_trial(10.0, host_jitter_s=0.002)
    tr.audio[:, 1] = np.clip(tr.audio[:, 1] * 5 + 0.9, -1, 1)
    blocks = tr.blocks
    assert blocks is not None
    for b in blocks:
        b.samples[:, 1] = np.clip(b.samples[:, 1] * 5 + 0.9, -1, 1)
    r = run(tr, live=True)
    assert "sync-channel-clipped" in r.quality.flags and r.quality.method == "host-time"


def test_wrong_sync_channel_names_the_parameter():
    tr = make_trial(2.0)
    with pytest.raises(UsageError, match=r"^sync_channel=2: .*2 channel.*0\.\.1") as e:
        run(tr, sync_channel=2)
    assert "--" not in str(e.value)


def test_one_pulse_gives_offset_with_host_drift():
    tr = make_trial(3.0, offset_s=0.5, drift_ppm=300.0, host_jitter_s=0.001, audio_s=1.6)
    # the audio holds only the pulse of frame 250 (frame 0's is at 0.5 s but cut below)
    tr_audio = tr.blocks
    assert tr_audio is not None
    for b in tr_audio:
        if b.first_sample < int(0.75 * AUDIO_RATE):
            b.samples[:, 1] = 0.0
    r = run(tr, live=True)
    q = r.quality
    assert q.method == "pulse+host-time" and "single-pulse" in q.flags
    assert q.pulses_used == 1
    # exact at the pulse, within the host-time drift error elsewhere
    assert abs(r.model.position(250) - tr.truth[250]) < 0.05
    assert np.abs(err_samples(tr, r.model)).max() / AUDIO_RATE < 1e-3


def test_a_pulse_at_the_first_audio_sample_is_not_expected():
    # audio and EMA start together (the simulator's default): frame 0's pulse rises at
    # sample 0, with no resting level before it to measure the edge against
    tr = make_trial(10.0, offset_s=0.0)
    q = run(tr).quality
    assert q.flags == ["sync: pulses"]
    assert q.pulses_expected == q.pulses_used == 9 and q.pulses_rejected == 0
    # audio holding nothing but that pulse: no edge to use, and the error says so
    with pytest.raises(SyncError, match="no measurable pulse edge in 0.0125 s"):
        synchronize(tr.frames, tr.audio[:600], frame_rate_hz=RATE)


def test_missing_pulses_and_large_drift_are_flagged():
    tr = make_trial(20.0, drift_ppm=800.0, drop_pulses=(5, 6))
    r = run(tr)
    q = r.quality
    assert "missing-pulses" in q.flags and "drift>500ppm" in q.flags
    assert "pulse-count-mismatch" in q.flags
    assert q.segments[0].pulses_missing == 2
    assert np.abs(err_samples(tr, r.model)).max() < 0.5


def test_an_extra_pulse_is_a_count_mismatch_and_negative_drift_is_flagged():
    tr = make_trial(12.0, drift_ppm=-700.0)
    # one well-formed pulse halfway between two pulse frames (a stray trigger)
    from synthetic import pulse_train

    stray = pulse_train(len(tr.audio), np.array([tr.truth[5 * 250 + 125]]), 48.0)
    tr.audio[:, 1] += stray.astype(np.float32)
    r = run(tr)
    q = r.quality
    assert q.flags == ["sync: pulses", "drift>500ppm", "pulse-count-mismatch"]
    assert q.pulses_used == q.pulses_expected == 12 and q.pulses_rejected == 1
    assert np.abs(err_samples(tr, r.model)).max() < 0.5


def test_jittery_edges_raise_the_residual_flag():
    tr = make_trial(20.0)
    # shift every other pulse 0.15 ms late (a flaky trigger)
    rng = np.random.default_rng(0)
    delay_pulses(tr, {k * 250: 7 + int(rng.integers(0, 2)) for k in range(0, 20, 2)})
    r = run(tr)
    assert "residual>0.1ms" in r.quality.flags
    assert r.pulses is not None
    res = r.pulses.residual_us(r.model)
    assert np.abs(res[r.pulses.used]).max() == pytest.approx(r.quality.residual_max_us)


def test_sync_flags_that_disagree_with_the_period_are_a_mismatch():
    tr = make_trial(10.0, sync_flags=True)
    assert run(tr).quality.ok
    tr.frames.flags[np.flatnonzero(tr.frames.flags)[3]] = 0
    tr.frames.flags[1234] |= FrameFlag.SYNC
    q = run(tr).quality
    assert "pulse-count-mismatch" in q.flags
    assert any("flagged SYNC" in n for n in q.notes)


def _slipped(at: int, ms: float) -> tuple[Trial, np.ndarray]:
    """A 20 s trial whose EMA clock slips ``ms`` at frame ``at`` and keeps counting."""
    from synthetic import pulse_train

    a = make_trial(20.0, offset_s=0.1, drift_ppm=50.0)
    truth = a.truth.copy()
    truth[at:] += ms * 1e-3 * AUDIO_RATE
    rises = truth[a.frames.seq % 250 == 0]
    a.audio[:, 1] = pulse_train(len(a.audio), rises, 48.0, noise=0.01)
    return a, truth


def test_clock_jump_splits_the_model():
    a, truth = _slipped(2500, 37.3)
    frames = a.frames.copy()
    frames.flags[2500] |= FrameFlag.CLOCK_JUMP
    r = synchronize(frames, a.audio, frame_rate_hz=RATE)
    assert len(r.model.segments) == 2 and r.model.segments[1].seq_start == 2500
    assert np.abs(r.model.position(frames.seq) - truth).max() < 0.5
    assert r.quality.method == "pulses" and r.quality.flags == ["sync: pulses"]


@pytest.mark.parametrize("ms", [37.3, -12.0, 0.05])
def test_an_unflagged_clock_jump_splits_where_the_pulses_step(ms):
    # a .pos file flags nothing: the pulses alone show the slip, between two of them
    a, truth = _slipped(2600, ms)
    r = run(a)
    q = r.quality
    assert [s.seq_start for s in r.model.segments] == [0, 2625]
    assert q.flags == ["sync: pulses", "pulse-step"] + (
        ["expected-error>1ms"] if abs(ms) > 1 else []
    )
    (note,) = [n for n in q.notes if "between seq 2500 and 2750" in n]
    assert float(note.split("step by ")[1].split()[0]) == pytest.approx(ms, abs=0.01)
    # exact away from the two pulses around the slip; within the slip between them
    err = r.model.position(a.frames.seq) - truth
    near = (a.frames.seq > 2500) & (a.frames.seq < 2750)
    assert np.abs(err[~near]).max() < 0.5
    assert np.abs(err[near]).max() <= abs(ms) * 48 + 0.5
    assert q.expected_max_us == pytest.approx(abs(ms) * 1e3, rel=0.01)


def test_no_step_is_found_in_scattered_or_straight_edges():
    from emacap.sync.steps import find_step

    seq = np.arange(20) * 250
    line = 1000.0 + seq * 192.01
    assert find_step(seq, line + np.r_[np.zeros(10), np.full(10, 3.0)]).index == 10
    alternate = line + np.tile([0.0, 1.0], 10)  # a flaky trigger, not a step
    assert find_step(seq, alternate) is None
    outlier = line.copy()
    outlier[7] += 20.0
    assert find_step(seq, outlier) is None
    assert find_step(seq[:3], line[:3]) is None


def test_synchronize_recording_uses_attached_audio():
    tr = make_trial(5.0)
    rec = Recording(SensorLayout.generic(2), tr.frames, RATE, tr.audio, AUDIO_RATE)
    assert synchronize_recording(rec).quality.method == "pulses"
    bare = Recording(SensorLayout.generic(2), tr.frames, RATE)
    with pytest.raises(SyncError, match="no audio"):
        synchronize_recording(bare)


def test_synchronize_recording_takes_every_option_of_synchronize():
    import inspect

    whole = inspect.signature(synchronize).parameters
    rec_level = inspect.signature(synchronize_recording).parameters
    by_recording = {"frames", "audio", "frame_rate_hz", "audio_rate_hz"}
    assert set(rec_level) - {"rec"} == set(whole) - by_recording
    for name in set(whole) - by_recording - {"sync_channel"}:
        assert rec_level[name].default == whole[name].default, name
        assert rec_level[name].kind is inspect.Parameter.KEYWORD_ONLY


def test_synchronize_recording_passes_the_options_through():
    from emacap.recording_info import RecordingInfo

    # audio starts 2.6 s before the EMA: only coarse tells which pulse is which
    tr = make_trial(12.0, offset_s=2.6)
    rec = Recording(SensorLayout.generic(2), tr.frames, RATE, tr.audio, AUDIO_RATE)
    with pytest.raises(SyncError, match="give coarse"):
        synchronize_recording(rec)
    coarse = ClockModel.nominal(RATE, AUDIO_RATE, 0, 2.5 * AUDIO_RATE)
    r = synchronize_recording(rec, coarse=coarse, pulse_width_s=0.002)
    assert np.abs(err_samples(tr, r.model)).max() < 0.1
    # the recording's own sync channel, unless the call names one
    swapped = Recording(
        SensorLayout.generic(2), tr.frames, RATE, tr.audio[:, ::-1].copy(), AUDIO_RATE,
        info=RecordingInfo(sync_channel=0),
    )  # fmt: skip
    assert synchronize_recording(swapped, coarse=coarse).quality.method == "pulses"
    with pytest.raises(SyncError, match="sync_channel=1"):
        synchronize_recording(swapped, coarse=coarse, sync_channel=1)
    # host time: the stamps and the latency bound reach synchronize
    live = make_trial(4.0, host_jitter_s=0.0005)
    assert live.blocks is not None
    from emacap.sync import HostStamps

    stamps = HostStamps.from_audio_blocks(live.blocks)
    rec = Recording(SensorLayout.generic(2), live.frames, RATE, live.audio, AUDIO_RATE)
    wide, narrow = (
        synchronize_recording(
            rec, sync_channel=None, audio_stamps=stamps, latency_uncertainty_s=lat
        ).quality
        for lat in (1e-2, 1e-5)
    )
    assert wide.method == narrow.method == "host-time"
    assert wide.expected_rms_us > 9000 > narrow.expected_rms_us


def test_a_sync_result_is_stored_in_the_recordings_info():
    tr = make_trial(5.0)
    rec = Recording(SensorLayout.generic(2), tr.frames, RATE, tr.audio, AUDIO_RATE)
    assert SyncResult.from_recording(rec) is None
    r = synchronize_recording(rec)
    synced = r.attach_to(rec)
    assert rec.info.sync is None and "sync" not in synced.metadata
    assert synced.info.sync == json.loads(json.dumps(r.to_dict()))
    back = SyncResult.from_recording(synced)
    assert back is not None and back.model == r.model and back.quality.flags == r.quality.flags
    # a record that survives JSON (a session's sidecar) reads back the same
    from emacap.recording_info import RecordingInfo

    info = RecordingInfo.from_dict(json.loads(json.dumps(synced.info.to_dict())))
    again = SyncResult.from_recording(Recording(rec.layout, rec.frames, RATE, info=info))
    assert again is not None and again.model == r.model
    broken = Recording(rec.layout, rec.frames, RATE, info=RecordingInfo(sync={"model": {}}))
    with pytest.raises(FormatError):
        SyncResult.from_recording(broken)


def test_too_few_frames_and_bad_period():
    tr = make_trial(2.0)
    with pytest.raises(SyncError, match="at least 2 frames"):
        synchronize(tr.frames[0:1], tr.audio, frame_rate_hz=RATE)
    with pytest.raises(UsageError, match="^pulse_period=0: ") as e:
        run(tr, pulse_period=0)
    assert "--" not in str(e.value)
    frames = FrameBlock.from_pos_array(np.zeros((10, 1, 7), np.float32), RATE)
    frames.seq[5] = 3
    with pytest.raises(SyncError, match="strictly increasing"):
        synchronize(frames, tr.audio, frame_rate_hz=RATE)


def test_speech_on_the_sync_channel_is_not_taken_for_pulses():
    tr = make_trial(20.0, host_jitter_s=0.002)
    rng = np.random.default_rng(9)
    n = len(tr.audio)
    x = np.zeros(n)
    t = np.arange(int(0.03 * AUDIO_RATE)) / AUDIO_RATE
    for start in rng.integers(0, n - len(t), 300):  # 30 ms bursts of a 200 Hz "voice"
        x[start : start + len(t)] += 0.5 * np.sin(2 * np.pi * 200 * t)
    tr.audio[:, 1] = x
    with pytest.raises(SyncError, match="do not line up.*is sync_channel=1 the sync") as e:
        run(tr)
    assert "pulse_period=250" in str(e.value) and "--" not in str(e.value)
    assert tr.blocks is not None
    pos = 0
    for b in tr.blocks:
        b.samples[:, 1] = x[pos : pos + len(b)]
        pos += len(b)
    q = run(tr, live=True).quality
    assert q.method == "host-time" and "no-pulses" in q.flags


def test_simulator_trial_with_dropped_frames_and_a_clock_jump():
    from emacap.simulators.config import ClockJump, FaultConfig, SimConfig
    from emacap.simulators.engine import simulate_trial

    faults = FaultConfig(dropped_frame_rate=0.01, clock_jump=ClockJump(at_s=8.0, jump_ms=25.0))
    cfg = SimConfig(
        seed=7, clock_offset_s=0.2, clock_drift_ppm=150.0, sync_noise=0.02, faults=faults
    )
    rec, truth = simulate_trial(cfg, 16.0)
    r = synchronize_recording(rec)
    assert [s.seq_start for s in r.model.segments] == [int(truth.seq[0]), 2000]
    err = r.model.position(truth.seq) - truth.audio_position
    assert np.sqrt(np.mean(err**2)) < 0.1 and np.abs(err).max() < 0.5
    assert r.quality.method == "pulses"
    assert r.quality.drift_ppm == pytest.approx(150.0, abs=0.5)
    assert "pulse-count-mismatch" not in r.quality.flags


def test_one_pulse_in_a_file_assumes_nominal_rate_and_says_so():
    tr = make_trial(3.0, offset_s=0.3, drift_ppm=50.0, audio_s=1.6)
    tr.audio[: int(0.75 * AUDIO_RATE), 1] = 0.0  # only frame 250's pulse remains
    q = run(tr).quality
    assert q.method == "nominal" and "single-pulse" in q.flags
    assert any("nominal rates" in n for n in q.notes)
    # 100 ppm assumed over the 2 s from the pulse to the far end: ~200 µs
    assert 100 < q.expected_max_us < 300 and np.isfinite(q.expected_rms_us)


def _overflow_at(
    tr: Trial, block: int, lost: int, blocks: list | None = None, truth: np.ndarray | None = None
) -> tuple[list, np.ndarray]:
    """Blocks with an overflow flagged at ``block`` that lost ``lost`` samples there,
    and the frames' true positions in the stored (concatenated) audio."""
    from emacap.model import AudioBlock

    assert tr.blocks is not None
    blocks = list(tr.blocks if blocks is None else blocks)
    truth = tr.truth if truth is None else truth
    b = blocks[block]
    blocks[block] = AudioBlock(
        b.first_sample + lost,
        b.samples[lost:],
        AUDIO_RATE,
        host_time_ns=b.host_time_ns,
        overflow=True,
    )
    cut = b.first_sample
    return blocks, truth - lost * (tr.truth >= cut)


def test_an_overflow_that_lost_nothing_does_not_split_the_pulse_fit():
    # PortAudio flags overflows that dropped nothing (seen with JACK): the pulses show it
    tr = make_trial(20.0, drift_ppm=90.0, host_jitter_s=0.002)
    blocks, truth = _overflow_at(tr, 1000, 0)
    r = synchronize(tr.frames, blocks, frame_rate_hz=RATE)
    assert len(r.model.segments) == 1 and r.quality.flags == ["sync: pulses"]
    assert any("lost no samples" in n for n in r.quality.notes)
    assert np.abs(r.model.position(tr.frames.seq) - truth).max() < 0.5


@pytest.mark.parametrize("lost", [1, 480])
def test_an_overflow_that_lost_samples_splits_the_pulse_fit(lost):
    tr = make_trial(20.0, drift_ppm=90.0, host_jitter_s=0.002)
    blocks, truth = _overflow_at(tr, 1000, lost)
    r = synchronize(tr.frames, blocks, frame_rate_hz=RATE)
    assert len(r.model.segments) == 2 and r.quality.method == "pulses"
    # the cut sits where the pulse line reaches the overflow's (exact) stored position,
    # not where host time put it: every frame with audio maps exactly
    heard = ~((tr.truth >= 1000 * 480) & (tr.truth < 1000 * 480 + lost))
    err = r.model.position(tr.frames.seq) - truth
    assert np.abs(err[heard]).max() < 0.5


@pytest.mark.parametrize("lost", [0, 2])
def test_overflows_around_a_stretch_without_pulses(lost):
    # a stalled callback flags two overflows 80 ms apart, between two pulses (seen with
    # JACK); pulses on both sides tell whether any sample was lost in between
    tr = make_trial(20.0, drift_ppm=-60.0, host_jitter_s=0.002)
    blocks, truth = _overflow_at(tr, 1020, lost)
    blocks, truth = _overflow_at(tr, 1028, 0, blocks, truth)
    r = synchronize(tr.frames, blocks, frame_rate_hz=RATE)
    far = np.min(np.abs(tr.truth[:, None] - np.array([1020, 1028]) * 480), axis=1) > 480
    err = r.model.position(tr.frames.seq) - truth
    if lost:
        # the pulses show a loss but not at which overflow; host time (2 ms jitter) puts
        # one within its error of none: the stretch joins that side, and the expected
        # error says how far that can be off
        assert len(r.model.segments) == 2 and r.quality.method == "pulses"
        assert "expected-error>1ms" in r.quality.flags
        assert any("taken as none" in n for n in r.quality.notes)
        assert not any("line up" in n for n in r.quality.notes), r.quality.notes
        pulsed = far & ((tr.truth < 1020 * 480) | (tr.truth > 1028 * 480))
        assert np.abs(err[pulsed]).max() < 0.5
        assert np.abs(err[far]).max() <= lost + 0.5
    else:
        assert len(r.model.segments) == 1 and r.quality.flags == ["sync: pulses"]
        assert any("2 audio overflow(s) lost no samples" in n for n in r.quality.notes)
        assert np.abs(err).max() < 0.5


def test_host_time_across_a_stall_keeps_the_sound_cards_rate():
    # without pulses, 80 ms of audio between two overflows has 8 stamps of 2 ms jitter:
    # alone they would give a rate off by percent; the longest piece's rate serves all
    tr = make_trial(20.0, drift_ppm=-60.0, host_jitter_s=0.002)
    blocks, truth = _overflow_at(tr, 1020, 0)
    blocks, truth = _overflow_at(tr, 1028, 0, blocks, truth)
    r = synchronize(tr.frames, blocks, frame_rate_hz=RATE, sync_channel=None)
    q = r.quality
    assert len(q.segments) == 3 and "drift>500ppm" not in q.flags
    assert all(abs(s.drift_ppm + 60.0) < 50 for s in q.segments)
    err_s = (r.model.position(tr.frames.seq) - truth) / AUDIO_RATE
    assert np.sqrt(np.mean(err_s**2)) < 1e-3


def test_an_outlying_edge_is_rejected_and_marked_unused():
    tr = make_trial(12.0, drift_ppm=40.0)
    delay_pulses(tr, {1000: 20})  # 0.42 ms late
    r = run(tr)
    q = r.quality
    assert q.pulses_used == 11 and q.pulses_rejected == 1 and q.flags == ["sync: pulses"]
    assert r.pulses is not None
    assert r.pulses.seq[~r.pulses.used].tolist() == [1000]
    assert r.pulses.residual_us(r.model)[~r.pulses.used] == pytest.approx([20 / 0.048], rel=0.01)
    assert np.abs(err_samples(tr, r.model)).max() < 0.1


def test_one_sample_lost_in_a_recorded_file_is_a_pulse_step():
    tr = make_trial(20.0, drift_ppm=-30.0, noise=0.02)
    cut = int(10.3 * AUDIO_RATE)
    audio = np.delete(tr.audio, cut, axis=0)
    stored = tr.truth - (tr.truth >= cut)
    r = synchronize(tr.frames, audio, frame_rate_hz=RATE)
    assert "pulse-step" in r.quality.flags and len(r.model.segments) == 2
    err = r.model.position(tr.frames.seq) - stored
    near = (tr.frames.seq > 2500) & (tr.frames.seq < 2750)
    assert np.abs(err[~near]).max() < 0.1 and np.abs(err[near]).max() < 1.1


@pytest.mark.parametrize("lost", [0, 480])
def test_an_overflow_after_the_last_pulse_is_judged_by_host_time(lost):
    # the e2e JACK failure: a late callback 0.4 s after the last pulse in the EMA span
    tr = make_trial(20.0, drift_ppm=70.0, host_jitter_s=0.002)
    blocks, truth = _overflow_at(tr, 1950, lost)
    r = synchronize(tr.frames, blocks, frame_rate_hz=RATE)
    methods = [s.method for s in r.model.segments]
    err = r.model.position(tr.frames.seq) - truth
    far = np.abs(tr.truth - 1950 * 480) > 480
    if lost:
        # 10 ms is far outside host time's error: the pulse line is carried on, shifted by
        # the loss host time sees; as that could be a grown latency instead, it is flagged
        assert methods == ["pulses", "pulse+host-time"]
        assert r.quality.flags[0] == "sync: pulse+host-time"
        assert "expected-error>1ms" in r.quality.flags
        assert any("no pulse; the pulse line before it, shifted by" in n for n in r.quality.notes)
        assert np.abs(err[far & (tr.truth < 1950 * 480)]).max() < 0.5
        assert np.abs(err[far]).max() / AUDIO_RATE < 2e-3
    else:
        assert methods == ["pulses"] and r.quality.method == "pulses"
        (note,) = [n for n in r.quality.notes if "taken as none" in n]
        assert "overflow at seq 4850" in note or "overflow at seq 4851" in note
        assert np.abs(err).max() < 0.5


def test_an_overflow_before_the_first_pulse_anchors_to_the_pulses_after_it():
    # audio starts 0.9 s before the first pulse; 10 ms are lost 0.3 s into the EMA
    tr = make_trial(8.0, offset_s=0.05, first_seq=100, drift_ppm=-90.0, host_jitter_s=0.002)
    blocks, truth = _overflow_at(tr, 35, 480)
    r = synchronize(tr.frames, blocks, frame_rate_hz=RATE)
    assert [s.method for s in r.model.segments] == ["pulse+host-time", "pulses"]
    assert any("the pulse line after it, shifted by" in n for n in r.quality.notes)
    assert not any("by host time: statistical error" in n for n in r.quality.notes)
    err = r.model.position(tr.frames.seq) - truth
    far = np.abs(tr.truth - 35 * 480) > 480
    assert np.abs(err[far & (tr.truth > 35 * 480)]).max() < 0.5
    assert np.abs(err[far]).max() / AUDIO_RATE < 2e-3


@pytest.mark.parametrize(
    ("block", "lost", "drift"),
    [
        (1000, 480, 90.0),  # 10 ms lost between two pulses
        (1008, 240, -50.0),  # 5 ms lost 20 ms before frame 2500's pulse
    ],
)
def test_a_lossy_overflow_is_cut_where_the_audio_broke_not_where_host_time_says(block, lost, drift):
    from emacap.model import AudioBlock

    tr = make_trial(20.0, drift_ppm=drift, host_jitter_s=0.002)
    blocks, truth = _overflow_at(tr, block, lost)
    # the stall that lost the samples also left a 30 ms backlog: host time alone would
    # cut about 7 frames late (after the next pulse, in the second case)
    blocks[block:] = [
        AudioBlock(b.first_sample, b.samples, AUDIO_RATE, host_time_ns=b.host_time_ns + 30_000_000)
        for b in blocks[block:]
    ]
    blocks[block].overflow = True
    r = synchronize(tr.frames, blocks, frame_rate_hz=RATE)
    assert [s.method for s in r.model.segments] == ["pulses", "pulses"]
    heard = ~((tr.truth >= block * 480) & (tr.truth < block * 480 + lost))
    err = r.model.position(tr.frames.seq) - truth
    assert np.abs(err[heard]).max() < 0.5


def test_losses_at_every_pulse_are_not_taken_for_drift():
    # 10 ms lost between every two pulses: one line fits all pulses perfectly, at a
    # rate 1 % off; the pulses on either side of each overflow alone say otherwise
    tr = make_trial(12.0, drift_ppm=40.0, host_jitter_s=0.002)
    blocks, truth = list(tr.blocks or []), tr.truth
    for k in range(2, 11):
        blocks, truth = _overflow_at(tr, 100 * k + 60, 480, blocks, truth)
    r = synchronize(tr.frames, blocks, frame_rate_hz=RATE)
    q = r.quality
    assert len(r.model.segments) >= 9 and "drift>500ppm" not in q.flags
    assert all(abs(s.drift_ppm - 40.0) < 1 for s in q.segments)  # the first fit's rate
    assert q.flags == ["sync: pulses"]
    lost = np.zeros(len(truth), bool)
    for k in range(2, 11):
        lost |= (tr.truth >= (100 * k + 60) * 480) & (tr.truth < (100 * k + 60) * 480 + 480)
    err = r.model.position(tr.frames.seq) - truth
    assert np.abs(err[~lost]).max() < 0.5


@pytest.mark.parametrize("seed", [0, 1, 2, 13, 25, 39])
def test_random_stalls_and_losses_never_give_silent_garbage(seed):
    # 2-30 overflows in 8 s, a quarter losing 10 ms; odd seeds add a 38 ms backlog that
    # host time cannot tell from a loss (seeds that once broke the fit)
    from emacap.model import AudioBlock

    rng = np.random.default_rng(seed)
    tr = make_trial(8.0, offset_s=0.05, drift_ppm=-150.0, host_jitter_s=0.002, seed=seed)
    assert tr.blocks is not None
    blocks, truth = list(tr.blocks), tr.truth
    unheard = np.zeros(len(truth), bool)
    for b in sorted(rng.choice(np.arange(5, len(blocks) - 2), rng.integers(2, 30), False)):
        lost = int(rng.choice([0, 0, 0, 480]))
        unheard |= (tr.truth >= b * 480) & (tr.truth < b * 480 + lost)
        blocks, truth = _overflow_at(tr, int(b), lost, blocks, truth)
    if seed % 2:
        k0 = int(rng.integers(100, len(blocks) - 20))
        late = [b.host_time_ns + 38_000_000 for b in blocks[k0:]]
        blocks[k0:] = [
            AudioBlock(b.first_sample, b.samples, AUDIO_RATE, host_time_ns=t, overflow=b.overflow)
            for b, t in zip(blocks[k0:], late, strict=True)
        ]
        blocks[k0].overflow = True
    r = synchronize(tr.frames, blocks, frame_rate_hz=RATE)
    err = np.abs(r.model.position(tr.frames.seq) - truth)
    for seg in r.model.segments:
        inside = (tr.frames.seq >= seg.seq_start) & (tr.frames.seq < seg.seq_end) & ~unheard
        if seg.method == "pulses" and inside.any():
            assert err[inside].max() < 0.5, (seg, r.quality.notes)
    assert not (r.quality.ok and err[~unheard].max() > 0.5)


def test_a_host_time_line_that_starts_too_early_is_replaced_and_flagged():
    from emacap.clock_model import ClockSegment
    from emacap.sync.quality import SegmentQuality
    from emacap.sync.segments import untangle as _untangle

    good = ClockSegment(0, 100, 1000.0, 192.0, "pulses")
    # a backlog put this host-time line 30 ms before the pulse line's end
    early = ClockSegment(100, 110, 1000.0 + 100 * 192.0 - 1440.0 - 20000.0, 192.1, "host-time")
    segs = [good, early]
    quals = [
        SegmentQuality(0, 100, "pulses", 0, 1, 1),
        SegmentQuality(100, 110, "host-time", 0, 1, 2),
    ]
    (note,) = _untangle(segs, quals, 48000.0)
    assert segs[0] == good and segs[1].offset == pytest.approx(good.position(100))
    assert segs[1].ratio == good.ratio and segs[1].method == "host-time"
    assert quals[1].expected_max_us == pytest.approx(21440 / 0.048)
    assert "seq 100..110" in note and "446.7 ms off" in note
    ClockModel(tuple(segs), 250.0, 48000.0)  # a valid model now


@given(st.lists(st.tuples(st.sampled_from(["pulses", "pulse+host-time", "host-time"]),
                          st.floats(-30000.0, 30000.0)), min_size=2, max_size=8))  # fmt: skip
def test_untangled_segments_always_advance_even_when_a_fix_breaks_the_pair_before(specs):
    # many overflows under load: carrying a stronger line back over a weaker segment
    # can put that segment's start before its own predecessor's (seen as a SyncError
    # "segment at seq N starts at audio position A, not after the previous one")
    from emacap.clock_model import ClockSegment
    from emacap.sync.quality import SegmentQuality
    from emacap.sync.segments import untangle as _untangle

    segs, quals = [], []
    for i, (method, jitter) in enumerate(specs):
        lo, hi = 100 * i, 100 * (i + 1)
        segs.append(ClockSegment(lo, hi, lo * 192.0 + jitter, 192.0, method))
        quals.append(SegmentQuality(lo, hi, method, 0, 1, 1))
    _untangle(segs, quals, 48000.0)
    assert all(b.offset > a.offset for a, b in zip(segs, segs[1:], strict=False))
    ClockModel(tuple(segs), 250.0, 48000.0)


def test_a_weak_segment_between_two_strong_ones_is_untangled_both_ways():
    from emacap.clock_model import ClockSegment
    from emacap.sync.quality import SegmentQuality
    from emacap.sync.segments import untangle as _untangle

    segs = [ClockSegment(0, 100, 0.0, 192.0, "pulses"),
            ClockSegment(100, 200, 19200.0 + 9000, 192.0, "host-time"),
            ClockSegment(200, 300, 10000.0, 192.0, "pulses")]  # fmt: skip
    quals = [SegmentQuality(s.seq_start, s.seq_end, s.method, 0, 1, 1) for s in segs]
    _untangle(segs, quals, 48000.0)
    ClockModel(tuple(segs), 250.0, 48000.0)


def test_synchronize_says_how_much_of_the_ema_the_audio_covers():
    # every caller of synchronize (finishing a trial, the export), not only sync check
    tr = make_trial(20.0, audio_s=8.0)
    r = synchronize(tr.frames, tr.audio, frame_rate_hz=RATE)
    assert r.quality.audio_coverage == pytest.approx(8.0 / 20.0, abs=0.02)
    assert "audio-coverage<90%" in r.quality.flags and not r.quality.ok
    full = synchronize(make_trial(5.0).frames, make_trial(5.0).audio, frame_rate_hz=RATE)
    assert full.quality.audio_coverage == pytest.approx(1.0, abs=0.01)
    assert not [f for f in full.quality.flags if "coverage" in f]


def _lose_frames(tr: Trial, lo: int, hi: int) -> FrameBlock:
    """``tr``'s frames without seq ``lo..hi-1``, the next flagged GAP_BEFORE."""
    import dataclasses

    keep = np.flatnonzero((tr.frames.seq < lo) | (tr.frames.seq >= hi))
    fields = ("seq", "positions", "angles", "rms", "extra", "flags", "device_time_ns", "host_time_ns")
    out = dataclasses.replace(tr.frames, **{k: getattr(tr.frames, k)[keep].copy() for k in fields
                                            if getattr(tr.frames, k) is not None})  # fmt: skip
    out.flags[np.searchsorted(out.seq, hi)] |= np.uint16(FrameFlag.GAP_BEFORE)
    return out


@pytest.mark.parametrize("live", [False, True])
def test_lost_frames_do_not_break_the_pulse_line(live):
    # a dropped frame near a 3 s trial's end used to split off a segment with one
    # pulse or none: pulse+host-time or host-time, for a clock that never broke
    from emacap.gaps import GapFiller

    tr = make_trial(3.0, host_jitter_s=0.001 if live else None)
    for frames in (_lose_frames(tr, 640, 641), GapFiller()(_lose_frames(tr, 640, 650))):
        r = synchronize(frames, tr.blocks if live else tr.audio, frame_rate_hz=RATE)
        assert [s.method for s in r.model.segments] == ["pulses"], r.quality.notes
        err = r.model.position(frames.seq) - np.interp(frames.seq, tr.frames.seq, tr.truth)
        assert np.abs(err).max() < 0.5 and r.quality.ok, r.quality.notes


def test_a_clock_step_at_a_gap_is_split_at_the_gap_exactly():
    # the device restarted during an outage and no backend flagged it: the pulses step,
    # and the frames lost between the two pulses say where
    tr = make_trial(12.0)
    gap_lo, gap_hi, shift = 1500, 1560, 100  # seq 1500..1559 lost; the clock stepped there
    frames = _lose_frames(tr, gap_lo, gap_hi)
    at = int(round(tr.truth[gap_lo + 10]))
    audio = np.concatenate([tr.audio[:at], np.zeros((shift, 2), tr.audio.dtype), tr.audio[at:]])
    truth = np.interp(frames.seq, tr.frames.seq, tr.truth) + np.where(frames.seq >= gap_hi, shift, 0)
    r = synchronize(frames, audio, frame_rate_hz=RATE)
    assert [s.seq_start for s in r.model.segments] == [0, gap_hi], r.quality.notes
    assert np.abs(r.model.position(frames.seq) - truth).max() < 0.5
    assert any(f"lost before seq {gap_hi}" in n for n in r.quality.notes), r.quality.notes


def test_after_a_restart_numbered_on_the_pulses_follow_the_frames_flagged_sync():
    # a device that restarts mid-trial starts its counter again; the host numbers on
    # (seq keeps rising, CLOCK_JUMP), so its pulse frames are no longer multiples of P:
    # the frames flagged SYNC say which they are (found by the soak: no trial after a
    # restart was synchronized by pulses)
    tr = make_trial(12.0, sync_flags=True, host_jitter_s=0.001)  # live: host stamps
    k, m, shift = 1630, 300, -113  # restarting for 1.2 s; then numbered on, 113 short
    frames = _lose_frames(tr, k, k + m)
    after = frames.seq >= k + m
    frames.seq[after] += shift
    frames.flags[np.argmax(after)] |= np.uint16(FrameFlag.CLOCK_JUMP)
    blocks = [dataclasses.replace(b, samples=b.samples.copy()) for b in tr.blocks]
    quiet = (int(tr.truth[k]), int(tr.truth[k + m]))  # no pulses while it restarts
    at = 0
    for b in blocks:
        lo, hi = max(quiet[0] - at, 0), min(quiet[1] - at, len(b.samples))
        if lo < hi:
            b.samples[lo:hi, 1] = 0.0
        at += len(b.samples)
    r = synchronize(frames, blocks, frame_rate_hz=RATE)
    assert [s.method for s in r.model.segments] == ["pulses", "pulses"], r.quality.notes
    truth = np.interp(np.where(after, frames.seq - shift, frames.seq), tr.frames.seq, tr.truth)
    assert np.abs(r.model.position(frames.seq) - truth).max() < 0.5
    assert r.quality.ok, (r.quality.flags, r.quality.notes)


def test_filled_frames_whose_device_time_stands_still_are_no_clock_jumps():
    # a recorder's trial held an outage's NaN rows with the device time of the frame
    # after them: each row was taken for a clock jump, a segment of its own, and the
    # trial got no sync at all (found by the soak)
    from emacap.gaps import GapFiller

    tr = make_trial(6.0, host_jitter_s=0.001)
    filled = GapFiller()(_lose_frames(tr, 700, 800))
    rows = (filled.seq >= 700) & (filled.seq < 800)
    filled.device_time_ns[rows] = filled.device_time_ns[np.argmax(filled.seq >= 800)]
    r = synchronize(filled, tr.blocks, frame_rate_hz=RATE)
    assert [s.method for s in r.model.segments] == ["pulses"], r.quality.notes[:3]
