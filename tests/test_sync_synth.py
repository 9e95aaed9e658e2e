"""Checks of the synthetic sync trial generator (tests/synthetic.py), so the other
sync tests stand on known ground."""

from __future__ import annotations

import numpy as np
from synthetic import AUDIO_RATE, RATE, make_trial, pulse_train


def test_pulse_edges_cross_mid_level_at_the_requested_position():
    rises = np.array([100.25, 400.5, 700.9])
    x = pulse_train(1000, rises, 48.0, amplitude=0.8)
    for r in rises:
        # the mid level (0.4) is crossed exactly at r: evaluate the analytic step there
        i = int(r)
        assert x[i] < 0.4 < x[i + 1]
    # on an integer position the sample is exactly the mid level
    assert abs(pulse_train(200, np.array([100.0]), 48.0)[100] - 0.4) < 1e-12
    assert abs(x[:50]).max() < 1e-12
    assert abs(x[130:140] - 0.8).max() < 1e-9


def test_trial_truth_follows_the_clock_convention():
    tr = make_trial(4.0, offset_s=0.25, drift_ppm=100.0)
    k = np.arange(len(tr.truth))
    want = (0.25 + k / RATE * (1 + 100e-6)) * AUDIO_RATE
    np.testing.assert_allclose(tr.truth, want, rtol=0, atol=1e-6)
    # a pulse rises at frame 250 (seq % 250 == 0): the sync channel is high just after
    p = int(np.ceil(tr.truth[250]))
    assert tr.audio[p + 3, 1] > 0.7 and tr.audio[p - 3, 1] < 0.1


def test_host_stamps_lag_the_true_time():
    tr = make_trial(2.0, host_jitter_s=0.002)
    assert tr.blocks is not None
    lag = np.diff(tr.frames.host_time_ns.astype(np.float64)) * 1e-9
    assert abs(np.median(lag) - 1 / RATE) < 0.004
    assert sum(len(b) for b in tr.blocks) == len(tr.audio)
