"""ClockModel: the seq ↔ audio-sample map, its inverse, segments and serialization."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from emacap.clock_model import ClockModel, ClockSegment
from emacap.errors import FormatError, SyncError
from emacap.model import FrameFlag
from emacap.sync.clock import segment_ranges, split_points
from emacap.sync.robust import huber_line, huber_offset


def two_segments() -> ClockModel:
    a = ClockSegment(0, 1000, 4800.0, 192.01, "pulses")
    b = ClockSegment(1000, 3000, 4800.0 + 1000 * 192.01 + 2400.0, 191.98, "host-time")
    return ClockModel((a, b), 250.0, 48000.0)


@given(
    offset=st.floats(-1e6, 1e7),
    drift=st.floats(-1000, 1000),
    seqs=st.lists(st.integers(-(10**6), 10**7), min_size=1, max_size=20),
)
def test_linear_map_and_inverse_round_trip(offset, drift, seqs):
    m = ClockModel.linear(offset, 192.0 * (1 + drift * 1e-6), 250.0, 48000.0)
    s = np.array(seqs, dtype=np.int64)
    back = m.seq_at(m.position(s))
    np.testing.assert_allclose(back, s, rtol=0, atol=1e-6 * max(1.0, np.abs(s).max() * 1e-6))
    assert m.drift_ppm() == pytest.approx(drift, abs=1e-6)


def test_piecewise_position_uses_each_segments_line():
    m = two_segments()
    assert m.position(0) == pytest.approx(4800.0)
    assert m.position(999) == pytest.approx(4800.0 + 999 * 192.01)
    # the jump at seq 1000: 2400 samples (50 ms) later than the first line predicts
    assert m.position(1000) == pytest.approx(4800.0 + 1000 * 192.01 + 2400.0)
    assert m.position(1500) == pytest.approx(m.segments[1].offset + 500 * 191.98)
    # outside: extrapolated from the nearest segment
    assert m.position(-10) == pytest.approx(4800.0 - 10 * 192.01)
    assert m.position(5000) == pytest.approx(m.segments[1].offset + 4000 * 191.98)
    s = np.array([-5, 0, 10, 999, 1000, 2999, 4000])
    np.testing.assert_allclose(m.seq_at(m.position(s)), s, atol=1e-9)
    assert m.method == "host-time"
    assert m.drift_ppm(1) == pytest.approx((191.98 / 192 - 1) * 1e6)


def test_audio_in_a_forward_jump_belongs_to_no_frame():
    m = two_segments()
    end0 = m.segments[0].end_position
    got = m.seq_at(np.array([end0 - 1.0, end0 + 1000.0, m.segments[1].offset]))
    assert got[0] == pytest.approx(1000 - 1 / 192.01)
    assert np.isnan(got[1])  # inside the 2400-sample jump
    assert got[2] == 1000


def test_serialization_round_trip_through_json():
    m = two_segments()
    d = json.loads(json.dumps(m.to_dict()))
    assert d["method"] == "host-time" and len(d["segments"]) == 2
    m2 = ClockModel.from_dict(d)
    assert m2 == m


@pytest.mark.parametrize(
    "bad",
    [
        {},
        {"frame_rate_hz": 250, "audio_rate_hz": 48000, "segments": [{"seq_start": 0}]},
        {"frame_rate_hz": 250, "audio_rate_hz": 48000, "segments": []},
        {"version": 9, "frame_rate_hz": 250, "audio_rate_hz": 48000, "segments": []},
        {
            "frame_rate_hz": 250,
            "audio_rate_hz": 48000,
            "segments": [{"seq_start": 5, "seq_end": 1, "offset_samples": 0, "ratio": 192}],
        },
    ],
)
def test_malformed_metadata_is_a_format_error(bad):
    with pytest.raises(FormatError, match="trial.json"):
        ClockModel.from_dict(bad, "trial.json")


def test_segments_must_tile_and_advance():
    a = ClockSegment(0, 10, 0.0, 192.0)
    with pytest.raises(SyncError, match="contiguous"):
        ClockModel((a, ClockSegment(11, 20, 5000.0, 192.0)), 250, 48000)
    with pytest.raises(SyncError, match="not after"):
        ClockModel((a, ClockSegment(10, 20, -5.0, 192.0)), 250, 48000)
    with pytest.raises(SyncError, match="ratio"):
        ClockSegment(0, 10, 0.0, -1.0)


def test_with_audio_rate_scales_positions():
    m = two_segments()
    m16 = m.with_audio_rate(16000.0)
    s = np.array([0, 500, 1500, 2999])
    np.testing.assert_allclose(m16.position(s), m.position(s) / 3.0)
    assert m16.drift_ppm(0) == pytest.approx(m.drift_ppm(0))


def test_split_points_at_flagged_frames():
    seq = np.array([10, 11, 12, 20, 21, 22, 23])
    flags = np.array([0, 0, 0, FrameFlag.GAP_BEFORE, 0, FrameFlag.CLOCK_JUMP, 0], np.uint16)
    starts = split_points(seq, flags, FrameFlag.GAP_BEFORE | FrameFlag.CLOCK_JUMP)
    assert starts == [0, 3, 5]
    assert segment_ranges(seq, starts) == [(10, 20), (20, 22), (22, 24)]
    assert split_points(seq, flags, FrameFlag.CLOCK_JUMP) == [0, 5]
    with pytest.raises(SyncError, match="strictly increasing at frame 2"):
        split_points(np.array([1, 2, 2]), None, 0)


def test_huber_line_ignores_gross_outliers():
    rng = np.random.default_rng(3)
    x = np.arange(200.0)
    y = 7.0 + 0.5 * x + rng.normal(0, 0.01, 200)
    y[::10] += rng.uniform(5, 50, 20)  # 10 % outliers, all on one side
    f = huber_line(x, y)
    assert f.slope == pytest.approx(0.5, abs=1e-4)
    assert f(0.0) == pytest.approx(7.0, abs=5e-3)
    assert (~f.inliers).sum() == 20
    assert f.sigma == pytest.approx(0.01, rel=0.3)
    with pytest.raises(SyncError, match="two distinct"):
        huber_line(np.ones(5), np.arange(5.0))


def test_huber_offset_keeps_the_given_slope_and_ignores_outliers():
    rng = np.random.default_rng(4)
    x = np.arange(400.0)
    long = huber_line(x, 2.0 + 0.25 * x + rng.normal(0, 0.01, 400))
    xs = np.arange(1000.0, 1006.0)
    ys = -3.0 + 0.25 * xs + rng.normal(0, 0.01, 6)
    ys[2] += 40.0  # a stalled stamp
    f = huber_offset(xs, ys, long)
    assert f.slope == long.slope and f.se_slope == long.se_slope
    assert f(1003.0) == pytest.approx(-3.0 + 0.25 * 1003, abs=0.03)
    assert f.inliers.tolist() == [True, True, False, True, True, True]
    one = huber_offset(xs[:1], ys[:1], long)
    assert one.sigma == long.sigma and one(1000.0) == pytest.approx(ys[0])
