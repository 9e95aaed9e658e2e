"""The live QA monitor on simulated trials with injected faults: the right
warnings at the right time, and none on clean data."""

from __future__ import annotations

import itertools
import threading

import numpy as np
import pytest

from emacap.acquisition.monitor import MonitorSettings, QaMonitor, WarningKind
from emacap.errors import UsageError
from emacap.model import AudioBlock, Recording
from emacap.simulators import FaultConfig, LooseSensor, SimConfig, simulate_trial

RATE = 250.0


def _trial(seconds: float = 5.0, **config) -> Recording:
    rec, _ = simulate_trial(SimConfig(seed=config.pop("seed", 4), **config), seconds)
    return rec


def _monitor(rec: Recording, frames=None, audio=None, **kw) -> QaMonitor:
    """Feed a trial the way the recorder does: 5-frame blocks, 1024-sample audio blocks."""
    mon = QaMonitor(rec.layout, rec.rate_hz, max_blocks=100_000, **kw)
    fb = rec.frames if frames is None else frames
    sound = rec.audio if audio is None else audio
    a = 0
    for i in range(0, len(fb), 5):
        assert mon.put_frames(fb[i:i + 5])
        while a < len(sound) and a / rec.audio_rate_hz < (i + 5) / rec.rate_hz:
            assert mon.put_audio(AudioBlock(a, sound[a:a + 1024], rec.audio_rate_hz))
            a += 1024
    while a < len(sound):
        assert mon.put_audio(AudioBlock(a, sound[a:a + 1024], rec.audio_rate_hz))
        a += 1024
    mon.close()
    assert mon.errors == 0, mon.last_error
    return mon


def test_clean_data_raises_nothing_and_the_snapshot_matches_the_data():
    rec = _trial(pulse_amplitude=1.0)  # full-scale sync pulses are not clipping
    mon = _monitor(rec)
    assert mon.warnings() == []
    snap = mon.snapshot()
    assert snap.frames == len(rec.frames) and snap.time_s == (len(rec.frames) - 1) / RATE
    assert snap.loose_sensor is None and not snap.clipping and snap.active == ()
    assert [s.name for s in snap.sensors] == [c.name for c in rec.layout if c.role.value != "unused"]
    last = rec.frames[len(rec.frames) - round(2.0 * RATE):]  # stats_window_s = 2 s
    for s in snap.sensors:
        assert s.dropout_pct == 0.0 and not s.lost and not s.rms_high
        assert s.rms_median == pytest.approx(float(np.median(last.rms[:, s.channel])))
    assert {(p.a, p.b) for p in snap.rigidity} == {("UI", "LMA"), ("UI", "RMA"), ("LMA", "RMA")}
    assert all(not p.flagged and p.std_mm < 0.5 for p in snap.rigidity)
    speech_tail = rec.audio[-round(2.0 * rec.audio_rate_hz) - 1024:, 0]
    assert abs(speech_tail).max() >= snap.audio_peak >= abs(rec.audio[-96000:, 0]).max()


def test_a_sensor_lost_longer_than_lost_ms_is_raised_at_that_frame_and_cleared():
    rec = _trial()
    fb = rec.frames.copy()
    tt, tb = rec.layout.index("TT"), rec.layout.index("TB")
    fb.positions[500:600, tt] = np.nan  # 400 ms
    fb.positions[700:740, tb] = np.nan  # 160 ms: shorter than lost_ms, not a loss
    mon = _monitor(rec, frames=fb)
    got = [(w.kind, w.sensor, w.seq, w.cleared) for w in mon.warnings()]
    # lost once untracked for more than 200 ms = 50 frames: at the 51st frame, 550
    assert got == [(WarningKind.SENSOR_LOST, "TT", 550, False),
                   (WarningKind.SENSOR_LOST, "TT", 600, True)]
    assert mon.warnings()[0].time_s == 550 / RATE and mon.warnings()[0].channel == tt


def test_simulated_dropout_bursts_raise_exactly_the_long_ones():
    rec = _trial(faults=FaultConfig(dropout_rate=0.002, dropout_mean_frames=60))
    mon = _monitor(rec)
    judged = [i for i, c in enumerate(rec.layout) if c.role.value != "unused"]
    expected = set()
    for c in judged:
        i = 0
        for untracked, run in itertools.groupby(~rec.frames.valid()[:, c]):
            n = len(list(run))
            if untracked and n > 50:
                expected.add((rec.layout.channels[c].name, int(rec.frames.seq[i + 50])))
            i += n
    assert expected, "the simulation made no long dropout"
    onsets = {(w.sensor, w.seq) for w in mon.warnings() if not w.cleared}
    assert onsets == expected
    assert {w.kind for w in mon.warnings()} == {WarningKind.SENSOR_LOST}


def test_a_loose_reference_is_named_soon_after_it_moves_and_nothing_else_is_raised():
    rec = _trial(6.0, faults=FaultConfig(loose_sensor=LooseSensor("RMA", at_s=3.0, shift_mm=3.0)))
    mon = _monitor(rec)
    (w,) = mon.warnings()
    assert w.kind is WarningKind.REFERENCE_LOOSE and not w.cleared
    assert w.sensor == "RMA" and w.channel == rec.layout.index("RMA")
    # it moves over 0.2 s from 3.0 s; the latest window is 1 s, judged every 0.25 s
    assert 3.0 < w.time_s <= 3.0 + 0.2 + 1.0 + 0.25
    snap = mon.snapshot()
    assert snap.loose_sensor == "RMA"
    assert {(p.a, p.b) for p in snap.rigidity if p.flagged} == {("UI", "RMA"), ("LMA", "RMA")}


def test_a_reference_loose_by_less_than_the_tolerance_is_not_raised():
    rec = _trial(6.0, faults=FaultConfig(loose_sensor=LooseSensor("LMA", at_s=2.0, shift_mm=0.3)))
    assert _monitor(rec).warnings() == []


def test_rms_too_high_for_longer_than_rms_high_ms():
    rec = _trial()
    fb = rec.frames.copy()
    ll = rec.layout.index("LL")
    fb.rms[300:400, ll] = 40.0
    fb.rms[800:830, ll] = 40.0  # 120 ms: a short glitch
    mon = _monitor(rec, frames=fb)
    got = [(w.kind, w.sensor, w.seq, w.cleared) for w in mon.warnings()]
    assert got == [(WarningKind.RMS_HIGH, "LL", 350, False), (WarningKind.RMS_HIGH, "LL", 400, True)]


def test_clipped_speech_is_raised_at_its_first_clipped_sample_and_cleared_after_the_hold():
    rec = _trial()
    audio = rec.audio.copy()
    loud = slice(96000, 120000)  # 2.0 .. 2.5 s
    audio[loud, 0] = np.clip(audio[loud, 0] * 20, -1, 1)
    clipped = np.flatnonzero(np.abs(audio[:, 0]) >= 0.99)
    assert len(clipped) and clipped[0] >= 96000
    mon = _monitor(rec, audio=audio)
    onset, end = mon.warnings()
    assert onset.kind is WarningKind.AUDIO_CLIPPING and onset.channel == 0 and not onset.cleared
    assert onset.time_s == clipped[0] / 48000
    assert end.cleared and end.time_s == (clipped[-1] + 48000) / 48000  # clip_hold_s = 1 s


def test_clipping_on_the_sync_channel_counts_when_there_is_no_sync_channel():
    rec = _trial(2.0, pulse_amplitude=1.0)
    (w,) = _monitor(rec, sync_channel=None).warnings()
    assert w.kind is WarningKind.AUDIO_CLIPPING and w.channel == 1


def test_snapshot_from_another_thread_while_frames_arrive():
    rec = _trial(3.0, faults=FaultConfig(dropout_rate=0.01))
    seen, stop = [], threading.Event()

    def status_line() -> None:  # a status line redraws often, but not in a busy loop
        while not stop.wait(0.0005):
            seen.append(mon.snapshot().frames)

    mon = QaMonitor(rec.layout, rec.rate_hz, max_blocks=100_000, on_warning=lambda w: None)
    t = threading.Thread(target=status_line)
    t.start()
    for i in range(0, len(rec.frames), 5):
        mon.put_frames(rec.frames[i:i + 5])
    mon.close(timeout=None)  # on a loaded machine the worker may need longer than the default
    stop.set()
    t.join()
    assert mon.errors == 0 and seen == sorted(seen) and mon.snapshot().frames == len(rec.frames)


def test_settings_are_checked():
    with pytest.raises(UsageError, match="lost_ms"):
        MonitorSettings(lost_ms=0)
    with pytest.raises(UsageError, match="clip_level"):
        MonitorSettings(clip_level=1.5)
    with pytest.raises(UsageError, match="ref_channels"):
        QaMonitor(_trial(0.1).layout, 250.0, ref_channels=[0, 1, 99])


def test_a_failing_on_warning_is_counted_and_does_not_repeat_or_lose_records():
    rec = _trial(3.0)
    fb = rec.frames.copy()
    fb.positions[100:200, rec.layout.index("TT")] = np.nan

    def broken(w):
        raise RuntimeError("status line gone")

    mon = QaMonitor(rec.layout, rec.rate_hz, max_blocks=100_000, on_warning=broken)
    for i in range(0, len(fb), 5):
        mon.put_frames(fb[i:i + 5])
    mon.close()
    assert [(w.seq, w.cleared) for w in mon.warnings()] == [(150, False), (200, True)]
    assert mon.errors == 2 and "status line gone" in str(mon.last_error)


def _faulty_trial() -> tuple[Recording, np.ndarray]:
    """6 s: RMA loose from 3 s, TT untracked 400 ms from frame 500, TB lost from frame
    1300 to the end, LL's rms high for 400 ms from frame 300, speech clipped 2.0-2.5 s."""
    rec = _trial(6.0, faults=FaultConfig(loose_sensor=LooseSensor("RMA", at_s=3.0, shift_mm=3.0)))
    fb = rec.frames.copy()
    fb.positions[500:600, rec.layout.index("TT")] = np.nan
    fb.positions[1300:, rec.layout.index("TB")] = np.nan
    fb.rms[300:400, rec.layout.index("LL")] = 40.0
    audio = rec.audio.copy()
    audio[96000:120000, 0] = np.clip(audio[96000:120000, 0] * 20, -1, 1)
    return Recording(rec.layout, fb, rec.rate_hz, audio, rec.audio_rate_hz), audio


def _records(mon: QaMonitor) -> list[tuple]:
    """The records, the EMA ones first, each stream's in order (frames and audio are
    judged apart: their records interleave as the blocks came)."""
    got = [(w.kind, w.sensor, w.seq, w.cleared, w.time_s) for w in mon.warnings()]
    return sorted(got, key=lambda r: r[0] is WarningKind.AUDIO_CLIPPING)


def _fed_in(rec: Recording, frames_per_block: int, samples_per_block: int) -> QaMonitor:
    mon = QaMonitor(rec.layout, rec.rate_hz, max_blocks=100_000)
    for i in range(0, len(rec.frames), frames_per_block):
        assert mon.put_frames(rec.frames[i:i + frames_per_block])
    for a in range(0, len(rec.audio), samples_per_block):
        assert mon.put_audio(AudioBlock(a, rec.audio[a:a + samples_per_block], rec.audio_rate_hz))
    mon.close(timeout=None)
    assert mon.errors == 0, mon.last_error
    return mon


def test_the_records_do_not_depend_on_how_the_blocks_are_cut():
    # the monitor judges what came in each wakeup as one block: a second of frames
    # or the whole trial at once must give the records 5-frame blocks give
    rec, _ = _faulty_trial()
    small = _records(_monitor(rec, batch_s=0.0))
    kinds = {(k, s, cleared) for k, s, _, cleared, _ in small}
    assert kinds == {(WarningKind.SENSOR_LOST, "TT", False), (WarningKind.SENSOR_LOST, "TT", True),
                     (WarningKind.SENSOR_LOST, "TB", False), (WarningKind.RMS_HIGH, "LL", False),
                     (WarningKind.RMS_HIGH, "LL", True), (WarningKind.REFERENCE_LOOSE, "RMA", False),
                     (WarningKind.AUDIO_CLIPPING, None, False),
                     (WarningKind.AUDIO_CLIPPING, None, True)}
    assert _records(_fed_in(rec, 250, 48000)) == small
    assert _records(_fed_in(rec, len(rec.frames), len(rec.audio))) == small


def test_each_fault_is_reported_without_waiting_for_more_data():
    # fed the way the recorder feeds it, up to the frame (or sample) that makes each
    # fault, and no further: the batching monitor reports it by itself, with the time
    # of that frame (docs/live.md: within batch_s of the frame being handed over)
    rec, audio = _faulty_trial()
    ref = {(w.kind, w.sensor, w.cleared): w for w in _monitor(rec, batch_s=0.0).warnings()}
    got, arrived = [], threading.Event()

    def on_warning(w):
        got.append(w)
        arrived.set()

    mon = QaMonitor(rec.layout, rec.rate_hz, max_blocks=100_000, on_warning=on_warning)
    assert mon.batch_s > 0
    fed_frames = fed_audio = 0
    for key in [(WarningKind.RMS_HIGH, "LL", False), (WarningKind.SENSOR_LOST, "TT", False),
                (WarningKind.AUDIO_CLIPPING, None, False), (WarningKind.REFERENCE_LOOSE, "RMA", False),
                (WarningKind.SENSOR_LOST, "TB", False)]:
        w = ref[key]
        if key[0] is WarningKind.AUDIO_CLIPPING:
            upto = round(w.time_s * rec.audio_rate_hz) + 1
            mon.put_audio(AudioBlock(fed_audio, audio[fed_audio:upto], rec.audio_rate_hz))
            fed_audio = upto
        else:
            upto = w.seq - int(rec.frames.seq[0]) + 1
            for i in range(fed_frames, upto, 5):
                mon.put_frames(rec.frames[i:min(i + 5, upto)])
            fed_frames = upto
        deadline = 30.0  # a deadline for a loaded machine, not a timing: batch_s is 0.1 s
        while not any((g.kind, g.sensor, g.cleared) == key for g in got):
            arrived.clear()
            assert arrived.wait(deadline), f"{key} not reported after frame {w.seq}"
        (g,) = [g for g in got if (g.kind, g.sensor, g.cleared) == key]
        assert (g.seq, g.time_s) == (w.seq, w.time_s)
    mon.close()
    assert mon.errors == 0, mon.last_error
