"""Resampling EMA onto audio-aligned grids (gaps stay NaN) and audio 48 → 16 kHz."""

from __future__ import annotations

import numpy as np
import pytest

from emacap.errors import UsageError
from emacap.sync import ClockModel
from emacap.sync.resample import frame_grid, resample_audio, resample_frames

FR, AR = 250.0, 48000.0
DRIFT = 1 + 150e-6
MODEL = ClockModel.linear(0.0123 * AR, AR / FR * DRIFT, FR, AR)


def seconds_of(seq: np.ndarray) -> np.ndarray:
    """Audio time of each frame (what a value sampled at that frame is a function of)."""
    return MODEL.time_s(seq)


def test_frame_grid_is_aligned_with_audio_samples():
    g = frame_grid(48000 * 2 + 5, AR, 50.0)
    assert len(g) == 101 and g[1] == 960.0 and g[-1] == 96000.0


@pytest.mark.parametrize("method", ["nearest", "linear", "polyphase"])
def test_slow_motion_is_reproduced_on_the_grid(method):
    seq = np.arange(0, 2500)
    f = 2.0  # Hz: articulator-like motion
    v = np.sin(2 * np.pi * f * seconds_of(seq))[:, None, None] * np.array([1.0, 2.0, 3.0])
    grid = frame_grid(int(MODEL.position(2499)), AR, 100.0)
    out = resample_frames(v, seq, MODEL, grid, method=method)
    assert out.shape == (len(grid), 1, 3)
    t = grid / AR
    want = np.sin(2 * np.pi * f * t)[:, None, None] * np.array([1.0, 2.0, 3.0])
    ok = np.isfinite(out[:, 0, 0])
    # grid points before the first frame (12.3 ms) are NaN, not extrapolated
    assert not ok[t < 0.0123 - 1e-9].any() and ok[(t > 0.3) & (t < 9.7)].all()
    tol = {"nearest": 0.08, "linear": 1e-3, "polyphase": 5e-3}[method]
    inner = ok & (t > 0.3) & (t < 9.7)
    assert np.abs(out[inner] - want[inner]).max() < tol


@pytest.mark.parametrize("method", ["nearest", "linear", "polyphase"])
def test_gaps_are_never_smeared(method):
    seq = np.arange(0, 1000)
    v = np.full((1000, 2), 5.0)
    v[400:450, 0] = np.nan  # sensor 0 drops out for 0.2 s
    keep = np.ones(1000, bool)
    keep[700:760] = False  # frames 700–759 lost in transport
    seq, v = seq[keep], v[keep]
    grid = frame_grid(int(MODEL.position(999)), AR, 250.0)
    out = resample_frames(v, seq, MODEL, grid, method=method)
    s = MODEL.seq_at(grid)
    in_dropout = (s > 399.5) & (s < 449.5)
    in_loss = (s > 699.5) & (s < 759.5)
    assert np.isnan(out[in_dropout, 0]).all() and np.isnan(out[in_loss]).all()
    assert np.isfinite(out[in_dropout, 1]).all()  # the other sensor is untouched
    clean = (s > 10) & (s < 980) & ~((s > 398) & (s < 451)) & ~((s > 698) & (s < 761))
    np.testing.assert_allclose(out[clean], 5.0, atol=1e-9)


def test_polyphase_removes_what_the_grid_cannot_carry():
    seq = np.arange(0, 5000)
    t = seconds_of(seq)
    slow, fast = np.sin(2 * np.pi * 3 * t), 0.5 * np.sin(2 * np.pi * 40 * t)
    grid = frame_grid(int(MODEL.position(4999)), AR, 50.0)  # Nyquist 25 Hz
    tg = grid / AR
    inner = (tg > 1) & (tg < 19)
    poly = resample_frames((slow + fast)[:, None], seq, MODEL, grid, method="polyphase")[:, 0]
    lin = resample_frames((slow + fast)[:, None], seq, MODEL, grid, method="linear")[:, 0]
    want = np.sin(2 * np.pi * 3 * tg)
    # linear sampling aliases the 40 Hz component (to 10 Hz); polyphase filters it out
    assert np.abs(lin[inner] - want[inner]).max() > 0.4
    assert np.abs(poly[inner] - want[inner]).max() < 0.03


def test_bad_arguments():
    seq = np.arange(10)
    with pytest.raises(UsageError, match="^method='cubic': "):
        resample_frames(np.zeros(10), seq, MODEL, np.zeros(3), method="cubic")
    with pytest.raises(UsageError, match="strictly increasing"):
        resample_frames(np.zeros(10), seq[::-1], MODEL, np.zeros(3))
    with pytest.raises(UsageError, match="10 seqs"):
        resample_frames(np.zeros(9), seq, MODEL, np.zeros(3))


def test_audio_48k_to_16k_keeps_speech_band_and_timing():
    t = np.arange(48000) / AR
    x = np.stack([np.sin(2 * np.pi * 1000 * t), np.sin(2 * np.pi * 10000 * t)], 1)
    y = resample_audio(x, AR, 16000.0)
    assert y.shape == (16000, 2) and y.dtype == np.float32
    t16 = np.arange(16000) / 16000.0
    mid = slice(500, -500)
    np.testing.assert_allclose(y[mid, 0], np.sin(2 * np.pi * 1000 * t16)[mid], atol=0.01)
    assert np.abs(y[mid, 1]).max() < 0.01  # 10 kHz is above the new Nyquist: gone
    m16 = MODEL.with_audio_rate(16000.0)
    assert m16.position(250) == pytest.approx(MODEL.position(250) / 3)
    with pytest.raises(UsageError, match="NaN"):
        resample_audio(np.array([0.0, np.nan]), AR, 16000.0)


@pytest.mark.parametrize("method", ["nearest", "linear", "polyphase"])
def test_audio_inside_a_clock_jump_gets_no_frame(method):
    # the EMA clock jumped 40 ms forward at seq 500: no frame was sampled in between
    a = ClockModel.linear(0.0, 192.0, FR, AR, 0, 500)
    jump = 0.040 * AR
    b = ClockModel.linear(a.segments[0].end_position + jump, 192.0, FR, AR, 500, 1000)
    model = ClockModel((a.segments[0], b.segments[0]), FR, AR)
    seq = np.arange(1000)
    v = np.full((1000, 3), 2.0)
    grid = frame_grid(int(model.position(999)), AR, 250.0)
    out = resample_frames(v, seq, model, grid, method=method)
    end0 = a.segments[0].end_position
    in_jump = (grid >= end0) & (grid < end0 + jump)
    assert in_jump.sum() >= 9 and np.isnan(out[in_jump]).all()
    clean = (grid > 20 * 192) & (grid < end0 - 20 * 192)
    np.testing.assert_allclose(out[clean], 2.0, atol=1e-9)
