"""Leading-edge detection on the sync channel and matching edges to pulse frames."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic import AUDIO_RATE, pulse_train

from emacap.clock_model import ClockSegment
from emacap.sync.pulses import SyncChannelError, detect_edges, edge_margin, match_edges

RISES = 1000.0 + np.arange(20) * 4800.5 + np.linspace(0, 0.9, 20)  # every 0.1 s, all phases
N = int(RISES[-1] + 2000)
W = 48.0  # 1 ms


@pytest.mark.parametrize(("edge", "sigma"), [("sinc", 0.0), ("erf", 0.7), ("erf", 1.5)])
def test_noise_free_edges_are_found_to_a_hundredth_of_a_sample(edge, sigma):
    x = pulse_train(N, RISES, W, edge=edge, edge_sigma=sigma)
    e = detect_edges(x, AUDIO_RATE, pulse_period_s=0.1)
    assert len(e) == len(RISES) and e.polarity == 1 and e.glitches == 0
    assert np.abs(e.positions - RISES).max() < 0.01
    np.testing.assert_allclose(e.widths, W, atol=1.5)
    assert e.amplitude == pytest.approx(0.8, abs=0.01)


def test_inverted_polarity_with_dc_offset_and_noise():
    x = pulse_train(N, RISES, W, noise=0.02, dc=-0.3, polarity=-1, amplitude=0.6, seed=4)
    e = detect_edges(x, AUDIO_RATE, pulse_period_s=0.1)
    assert e.polarity == -1
    assert e.baseline == pytest.approx(-0.3, abs=0.01)
    assert e.noise == pytest.approx(0.02, rel=0.2)
    err = e.positions - RISES
    assert np.sqrt(np.mean(err**2)) < 0.1 and np.abs(err).max() < 0.25


def test_slow_baseline_wander_does_not_bias_edges():
    x = pulse_train(N, RISES, W) + 0.1 * np.sin(np.arange(N) * 2 * np.pi / N)
    e = detect_edges(x, AUDIO_RATE, pulse_period_s=0.1)
    assert np.abs(e.positions - RISES).max() < 0.02


def test_glitches_are_rejected_by_width():
    x = pulse_train(N, RISES, W)
    x[3000] = 0.8  # one-sample spike
    x[30000:30004] = 0.8
    e = detect_edges(x, AUDIO_RATE, pulse_period_s=0.1)
    assert len(e) == len(RISES) and e.glitches == 2


def test_edges_cut_off_by_the_recording_ends_are_left_out():
    # the recording starts 0.3 samples before one rise and ends 5 samples after another
    rises = np.array([0.3, 3000.25, 6000.5, 9995.0])
    x = pulse_train(10000, rises, W)
    e = detect_edges(x, AUDIO_RATE, pulse_period_s=0.0625)
    assert e.margin == edge_margin(AUDIO_RATE) > 5
    np.testing.assert_allclose(e.positions, rises[1:3], atol=0.01)


def test_silent_channel_is_a_clear_error():
    rng = np.random.default_rng(0)
    with pytest.raises(SyncChannelError, match="silent") as ei:
        detect_edges(0.01 * rng.standard_normal(N), AUDIO_RATE)
    assert ei.value.kind == "silent"
    with pytest.raises(SyncChannelError, match="silent"):
        detect_edges(np.zeros(N), AUDIO_RATE)


def test_clipped_channel_is_a_clear_error():
    x = np.clip(pulse_train(N, RISES, W, polarity=-1) + 1.2, -1, 1)  # resting on the rail
    with pytest.raises(SyncChannelError, match="clipped.*input gain") as ei:
        detect_edges(x, AUDIO_RATE, pulse_period_s=0.1)
    assert ei.value.kind == "clipped"


def test_pulses_that_only_touch_the_rail_are_fine():
    x = np.clip(pulse_train(N, RISES, W, amplitude=1.2), -1, 1)
    e = detect_edges(x, AUDIO_RATE, pulse_period_s=0.1)
    assert len(e) == len(RISES)


def _edges_for(seq_first, n_frames, offset, ratio, period=250, drop=(), extra=()):
    seqs = np.arange(seq_first, seq_first + n_frames)
    pulse = seqs[seqs % period == 0]
    pos = offset + (pulse - seq_first) * ratio
    keep = ~np.isin(np.arange(len(pos)), drop)
    rises = np.sort(np.concatenate([pos[keep], np.asarray(extra, float)]))
    n = int(pos.max() + 3000)
    x = pulse_train(n, rises, W, noise=0.005)
    return detect_edges(x, AUDIO_RATE), pulse


def test_match_mid_stream_start_with_coarse_host_alignment():
    # the EMA stream is at seq 1_000_123 when the recording starts; 600 ppm drift
    first, n = 1_000_123, 250 * 120
    ratio = 192.0 * (1 + 600e-6)
    edges, pulse = _edges_for(first, n, 30_000.0, ratio)
    # host time puts the trial 90 ms (0.09 periods) off and knows no drift
    coarse = ClockSegment(first, first + n, 30_000.0 + 0.09 * 48000, 192.0, "host-time")
    m = match_edges(edges, coarse, 250, (first, first + n), audio_len=10**9)
    np.testing.assert_array_equal(m.seq, pulse)
    assert m.fit is not None and m.fit.slope == pytest.approx(ratio, rel=1e-8)
    assert m.n_expected == len(pulse) and m.n_rejected == 0


def test_spurious_and_missing_pulses():
    first, n = 0, 250 * 40
    edges, pulse = _edges_for(first, n, 5000.0, 192.0, drop=(7, 8), extra=(5000 + 192 * 1100.0,))
    coarse = ClockSegment(0, n, 0.0, 192.0, "nominal")
    m = match_edges(edges, coarse, 250, (0, n), audio_len=10**9)
    assert len(m.seq) == len(pulse) - 2
    assert not np.isin([7 * 250, 8 * 250], m.seq).any()
    assert m.n_unmatched == 1 and m.n_rejected == 1
    assert m.n_expected - len(m.seq) == 2


def test_flagged_pulse_frames_restrict_the_match():
    edges, pulse = _edges_for(0, 250 * 10, 1000.0, 192.0)
    coarse = ClockSegment(0, 2500, 1000.0, 192.0, "nominal")
    m = match_edges(edges, coarse, 250, (0, 2500), pulse_seqs=pulse[::2])
    np.testing.assert_array_equal(m.seq, pulse[::2])
    assert m.n_unmatched == len(pulse) // 2
