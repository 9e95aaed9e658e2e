"""Frame counters that lie: the base rule every backend goes through (devices/base.py).

A tiny in-memory Device (test_devices_base's ListDevice) gives blocks whose seq, host time and flags the tests
choose; the NDI Wave tests run the simulated Wave whose counter is always 0
(ematoblender's server) over loopback TCP.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_devices_base import ListDevice

from emacap.devices import open_device
from emacap.devices.base import ARRIVAL_PAUSE_S, counter_step
from emacap.model import FrameBlock, FrameFlag
from emacap.protocols.ema1 import Ema1Decoder, encode_frames
from emacap.simulators.rtc3d_server import Rtc3dFaults, Rtc3dServer

RATE = 100.0
PERIOD_NS = int(1e9 / RATE)
GAP, JUMP = FrameFlag.GAP_BEFORE, FrameFlag.CLOCK_JUMP


def _block(seq, host_ns=None, flags=None) -> FrameBlock:
    n = len(seq)
    fb = FrameBlock.from_pos_array(np.zeros((n, 2, 7), np.float32))
    fb.seq = np.asarray(seq, np.int64)
    if host_ns is not None:
        fb.host_time_ns = np.asarray(host_ns, np.int64)
    if flags is not None:
        fb.flags = np.asarray(flags, np.uint16)
    return fb


def _on_time(first: int, n: int, seq=None) -> FrameBlock:
    """``n`` frames at the nominal rate from frame ``first``; seq = ``seq`` (default: the truth)."""
    t = 10**12 + (first + np.arange(n)) * PERIOD_NS
    return _block(np.arange(first, first + n) if seq is None else seq, t)


def _run(blocks, rate_hz=RATE):
    dev = ListDevice(blocks)  # delivers the blocks it is given, one per read
    dev._info.rate_hz = rate_hz
    with dev:
        out = list(dev)
    return dev, FrameBlock.concat(out)


def _warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records
            if r.levelno == logging.WARNING and "frame counter" in r.getMessage()]


def test_a_rising_counter_is_kept_as_it_is(caplog):
    dev, fb = _run([_on_time(0, 5), _on_time(5, 3, [5, 7, 8])])
    np.testing.assert_array_equal(fb.seq, [0, 1, 2, 3, 4, 5, 7, 8])
    assert dev.stats.seq_source == "device" and dev.stats.counter_faults == 0
    assert dev.stats.gaps == 1 and not _warnings(caplog)
    assert counter_step(dev.stats) is None


def test_a_counter_that_stands_still_becomes_arrival_order(caplog):
    dev, fb = _run([_on_time(0, 4, [0] * 4), _on_time(4, 6, [0] * 6), _on_time(10, 5, [0] * 5)])
    np.testing.assert_array_equal(fb.seq, np.arange(15))
    assert not (fb.flags & GAP).any()
    assert dev.stats.seq_source == "arrival" and dev.stats.counter_faults == 1
    assert dev.stats.gaps == 0 and dev.stats.frames == 15
    assert len(_warnings(caplog)) == 1  # one warning, not one per frame
    assert "stood still" in _warnings(caplog)[0]
    step = counter_step(dev.stats)
    assert step is not None and step["seq_source"] == "arrival" and step["counter_faults"] == 1


def test_a_counter_that_repeats_values_becomes_arrival_order(caplog):
    dev, fb = _run([_on_time(0, 8, [0, 1, 2, 0, 1, 2, 0, 1])])
    np.testing.assert_array_equal(fb.seq, np.arange(8))
    assert dev.stats.seq_source == "arrival"
    assert dev.stats.counter_restarts == 1  # the first step back looked like a restart
    assert len(_warnings(caplog)) == 2


def test_a_single_backwards_jump_is_a_restart_that_continues_upwards(caplog):
    dev, fb = _run([_on_time(0, 200), _on_time(200, 150, np.arange(3, 153))])
    np.testing.assert_array_equal(fb.seq, np.arange(350))  # no collapse, no repeat
    assert fb.flags[200] & JUMP and not (fb.flags[201:] & JUMP).any()
    assert dev.stats.seq_source == "device" and dev.stats.counter_restarts == 1
    assert dev.stats.counter_faults == 1 and dev.stats.gaps == 0
    assert "went back from 199 to 3" in _warnings(caplog)[0]
    step = counter_step(dev.stats)
    assert step is not None and step["seq_source"] == "device" and step["counter_restarts"] == 1


def test_a_restart_after_a_pause_leaves_a_gap_as_long_as_the_pause():
    # frames 0..199, nothing for 2 s (200 frames), then the device restarts its counter at 0
    after = _on_time(400, 100, np.arange(100))
    dev, fb = _run([_on_time(0, 200), after])
    assert fb.seq[200] == 400 and fb.flags[200] & JUMP and fb.flags[200] & GAP
    assert dev.stats.frames_lost == 200 and (np.diff(fb.seq[200:]) == 1).all()


def test_a_restart_whose_late_frames_come_at_once_makes_no_gap():
    # the restarted device's first second arrives in one burst: nothing was lost
    late = _block(np.arange(100), np.full(100, 10**12 + 300 * PERIOD_NS))
    dev, fb = _run([_on_time(0, 200), late])
    np.testing.assert_array_equal(fb.seq, np.arange(300))
    assert fb.flags[200] & JUMP and dev.stats.gaps == 0


def test_a_restart_inside_a_block_and_the_counting_after_it():
    blk = _on_time(0, 300, np.r_[np.arange(1000, 1150), np.arange(5, 155)])
    dev, fb = _run([blk, _on_time(300, 10, np.arange(155, 165))])
    np.testing.assert_array_equal(fb.seq, np.arange(1000, 1310))
    assert dev.stats.counter_restarts == 1 and dev.stats.seq_source == "device"


def test_two_backwards_jumps_within_a_second_give_up_on_the_counter():
    seq = np.r_[np.arange(100, 150), np.arange(0, 30), np.arange(10, 40)]
    dev, fb = _run([_on_time(0, len(seq), seq)])
    np.testing.assert_array_equal(fb.seq, np.arange(100, 100 + len(seq)))
    assert dev.stats.seq_source == "arrival" and dev.stats.counter_faults == 2


def test_restarts_a_while_apart_are_each_a_restart():
    seq = np.r_[np.arange(0, 150), np.arange(0, 150), np.arange(0, 150)]
    dev, fb = _run([_on_time(0, len(seq), seq)])
    np.testing.assert_array_equal(fb.seq, np.arange(450))
    assert dev.stats.counter_restarts == 2 and dev.stats.seq_source == "device"


def test_a_backwards_jump_the_backend_flags_is_its_own():
    # follow:// starts the next file at seq 0 with CLOCK_JUMP | GAP_BEFORE, on purpose
    flags = np.zeros(5, np.uint16)
    flags[0] = JUMP | GAP
    dev, fb = _run([_on_time(0, 50), _block(np.arange(5), 10**12 + np.arange(50, 55) * PERIOD_NS,
                                            flags)])
    np.testing.assert_array_equal(fb.seq, np.r_[np.arange(50), np.arange(5)])
    assert dev.stats.counter_faults == 0 and dev.stats.seq_source == "device"


def test_a_legitimate_u32_wrap_is_not_backwards():
    # EMA1 sends seq mod 2**32; the decoder unwraps it, so the base sees it rise
    truth = np.arange(2**32 - 5, 2**32 + 5, dtype=np.int64)
    fb = FrameBlock.from_pos_array(np.zeros((len(truth), 2, 7), np.float32))
    fb.seq = truth
    fb.host_time_ns = 10**12 + np.arange(len(truth)) * PERIOD_NS
    dec = Ema1Decoder()
    decoded = [b for chunk in (encode_frames(fb[:5]), encode_frames(fb[5:]))
               for b in dec.feed(chunk).frames]
    assert [len(b) for b in decoded] == [5, 5]
    for b, host in zip(decoded, (fb.host_time_ns[:5], fb.host_time_ns[5:]), strict=True):
        b.host_time_ns = host
    dev, got = _run(decoded)
    np.testing.assert_array_equal(got.seq, truth)
    assert dev.stats.counter_faults == 0 and dev.stats.seq_source == "device"


def test_arrival_order_makes_a_gap_after_a_long_pause():
    # the counter is stuck at 0; 1.5 s (150 frames) arrive nowhere, then frames go on
    blocks = [_on_time(0, 100, [0] * 100), _on_time(250, 100, [0] * 100)]
    dev, fb = _run(blocks)
    assert fb.seq[99] == 99 and fb.flags[100] & GAP
    assert abs(int(fb.seq[100]) - 250) <= 1 and (np.diff(fb.seq[100:]) == 1).all()
    assert dev.stats.gaps == 1 and abs(dev.stats.frames_lost - 150) <= 1


def test_arrival_order_makes_no_gap_when_a_late_burst_catches_up():
    # a 1 s stall, then everything it held arrives at once (TCP catching up): nothing was lost
    host = np.r_[10**12 + np.arange(100) * PERIOD_NS, np.full(100, 10**12 + 200 * PERIOD_NS)]
    dev, fb = _run([_block([0] * 100, host[:100]), _block([0] * 100, host[100:])])
    np.testing.assert_array_equal(fb.seq, np.arange(200))
    assert dev.stats.gaps == 0


def test_arrival_order_without_a_nominal_rate_only_counts():
    dev, fb = _run([_on_time(0, 3, [7, 7, 7]), _on_time(500, 3, [7, 7, 7])], rate_hz=0.0)
    np.testing.assert_array_equal(fb.seq, [7, 8, 9, 10, 11, 12])
    assert dev.stats.gaps == 0


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(20, 600),
    latency=st.lists(st.floats(0, 0.9 * ARRIVAL_PAUSE_S), min_size=1, max_size=40),
    block_sizes=st.lists(st.integers(1, 50), min_size=1, max_size=30),
    stuck=st.booleans(),
)
def test_bursty_arrival_never_makes_a_false_gap(n, latency, block_sizes, stuck):
    """Frames made at the nominal rate, each delivered late by less than the pause
    threshold, in blocks of any size, each block's frames stamped when its last
    frame arrives (so blocks far apart are pauses that their frames make up)."""
    made = 10**12 + np.arange(n) * PERIOD_NS
    lat = np.resize(np.asarray(latency) * 1e9, n).astype(np.int64)
    arrive = np.maximum.accumulate(made + lat)
    blocks, i, k = [], 0, 0
    while i < n:
        size = block_sizes[k % len(block_sizes)]
        j = min(n, i + size)
        # stuck at 0, or a counter that cycles 0, 1, 2 (a restart, then arrival order)
        seq = np.zeros(j - i, np.int64) if stuck else np.arange(i, j) % 3
        blocks.append(_block(seq, np.full(j - i, arrive[j - 1])))  # stamped at the block's arrival
        i, k = j, k + 1
    dev, fb = _run(blocks)
    np.testing.assert_array_equal(fb.seq, np.arange(n))
    assert dev.stats.gaps == 0 and not (fb.flags & GAP).any()
    assert dev.stats.seq_source == "arrival"


@settings(max_examples=40, deadline=None)
@given(
    before=st.integers(5, 300),
    lost_s=st.floats(2.5 * ARRIVAL_PAUSE_S, 5.0),
    after=st.integers(5, 300),
    latency_s=st.floats(0, 0.5 * ARRIVAL_PAUSE_S),
)
def test_a_real_outage_in_arrival_order_is_a_gap_of_about_its_length(before, lost_s, after,
                                                                    latency_s):
    lost = round(lost_s * RATE)
    made = 10**12 + np.r_[np.arange(before), np.arange(before + lost, before + lost + after)] \
        * PERIOD_NS
    arrive = made + int(latency_s * 1e9) * (np.arange(len(made)) % 2)  # jittery
    arrive = np.maximum.accumulate(arrive)
    blocks = [_block(np.zeros(before, np.int64), arrive[:before]),
              _block(np.zeros(after, np.int64), arrive[before:])]
    dev, fb = _run(blocks)
    assert (np.diff(fb.seq) >= 1).all() and dev.stats.gaps == 1 and fb.flags[before] & GAP
    slack = latency_s * RATE + 1
    assert abs(dev.stats.frames_lost - lost) <= slack


# --- the simulated NDI Wave whose frame counter is always 0 ---------------------------
def _read(dev, n: int) -> FrameBlock:
    blocks = []
    while sum(len(b) for b in blocks) < n:
        b = dev.read(timeout=5.0)
        assert b is not None, "the server stopped streaming"
        blocks.append(b)
    return FrameBlock.concat(blocks)


def test_the_wave_with_frame_number_zero_streams_in_arrival_order(caplog):
    faults = Rtc3dFaults(counter_zero=True)
    with Rtc3dServer.from_simulator(seed=2, rate_hz=100, faults=faults, speed=3) as srv:
        with caplog.at_level(logging.WARNING), open_device(srv.url) as dev:
            fb = _read(dev, 120)
            stats = dev.stats
    assert (np.diff(fb.seq) >= 1).all() and fb.seq[0] == 0
    assert stats.seq_source == "arrival" and stats.counter_faults == 1
    assert len(_warnings(caplog)) == 1 and "stood still" in _warnings(caplog)[0]
    assert (np.diff(fb.device_time_ns) > 0).all()  # the Wave's timestamps still run


def test_the_wave_restarted_mid_stream_continues_upwards(caplog):
    faults = Rtc3dFaults(counter_restart_after=60)
    with Rtc3dServer.from_simulator(seed=2, rate_hz=100, faults=faults, speed=3) as srv:
        with caplog.at_level(logging.WARNING), open_device(srv.url) as dev:
            fb = _read(dev, 120)
            stats = dev.stats
    assert (np.diff(fb.seq) >= 1).all()
    jumps = np.flatnonzero(fb.flags & JUMP)
    assert len(jumps) == 1 and stats.counter_restarts == 1 and stats.seq_source == "device"
    assert fb.device_time_ns[jumps[0]] < fb.device_time_ns[jumps[0] - 1]  # its clock restarted


@pytest.mark.parametrize("option", ["counter_zero=1", "counter_restart_after=20"])
def test_the_wave_counter_faults_are_serve_options(option):
    from emacap.simulators import EmaSimulator, SimConfig
    from emacap.simulators.servers import wave_server

    srv = wave_server(f"ndiwave://127.0.0.1:0?{option}", EmaSimulator(SimConfig(seed=1)))
    try:
        assert srv.faults.counter_zero or srv.faults.counter_restart_after == 20
    finally:
        srv.stop()


def test_a_recorded_trial_says_in_its_provenance_that_seq_came_from_arrival(tmp_path):
    from emacap.acquisition.recorder import Recorder, record_trial
    from emacap.acquisition.session import Session
    from emacap.acquisition.storage import read_trial_file
    from emacap.formats.pos import read_pos
    from emacap.model import SensorLayout

    faults = Rtc3dFaults(counter_zero=True)
    with Rtc3dServer.from_simulator(seed=4, rate_hz=100, faults=faults, speed=2) as srv, \
            open_device(srv.url) as dev, \
            Session.create(tmp_path / "s", subject="S01", rate_hz=100,
                           layout=SensorLayout.generic(dev.info.n_channels)) as session:
        with Recorder(dev, None, preroll_s=0.0, postroll_s=0.0) as rec:
            trial = record_trial(session, rec, "a prompt", seconds=0.3)
        h5 = session.directory / trial.h5
    assert any("arrival order" in n for n in trial.notes)
    for info in (read_trial_file(h5).info, read_pos(h5.with_suffix(".pos")).info):
        steps = {s.name: s.params for s in info.provenance.steps}
        assert steps["device_seq"]["seq_source"] == "arrival", info.provenance
        # the counter stands still from its first frames: before or just after begin()
        assert steps["device_seq"]["counter_faults"] in (0, 1)
