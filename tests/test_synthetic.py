"""The tests' own generators (tests/synthetic.py) follow the simulator's conventions.

The sync and calibration tests run on small exact generators; the simulator is
what users run. If the two drifted apart (a clock convention, an axis sign, the
angle encoding), the unit tests would pass on data no real run produces.
"""

from __future__ import annotations

import numpy as np
import pytest
from synthetic import AUDIO_RATE, HEAD_POINTS, RATE, axes_from_angles, make_trial, synth

from emacap.simulators import SimConfig, simulate_trial


@pytest.fixture(scope="module")
def simulated():
    cfg = SimConfig(seed=5, clock_offset_s=0.25, clock_drift_ppm=80.0)
    return simulate_trial(cfg, 2.0)


def test_make_trial_puts_frames_where_the_simulator_does(simulated) -> None:
    rec, truth = simulated
    assert rec.rate_hz == RATE and rec.audio_rate_hz == AUDIO_RATE
    tr = make_trial(2.0, offset_s=0.25, drift_ppm=80.0)
    np.testing.assert_allclose(tr.truth[: len(truth)], truth.audio_position, rtol=0, atol=1e-6)
    # both put the pulse on audio channel 1, rising at the pulse frame's position
    k = 250
    p = int(np.ceil(truth.audio_position[k]))
    assert rec.audio[p + 5, 1] > 0.5 > rec.audio[p - 5, 1]
    assert tr.audio[p + 5, 1] > 0.5 > tr.audio[p - 5, 1]


def test_synth_head_frame_and_angles_match_the_simulator(simulated) -> None:
    rec, truth = simulated
    names = rec.layout.names
    assert names == synth(0.1).recording.layout.names
    worn = [i for i, c in enumerate(rec.layout) if c.role.value != "unused"]
    sim_head = np.full((len(names), 3), np.nan)
    sim_head[worn] = np.nanmedian(truth.positions_head[:, worn], axis=0)
    # one head frame: x anterior, y left, z up, the same anatomy within a centimetre or two
    for a, b, axis in (("UL", "TD", 0), ("LMA", "RMA", 1), ("UL", "LL", 2), ("TT", "TD", 0)):
        i, j = names.index(a), names.index(b)
        assert sim_head[i, axis] > sim_head[j, axis] and HEAD_POINTS[i, axis] > HEAD_POINTS[j, axis]
    assert np.abs(sim_head[worn] - HEAD_POINTS[worn]).max() < 25.0
    # one pose convention: device = R @ head + t
    dev = np.einsum("nab,ncb->nca", truth.head_rotation, truth.positions_head.astype(np.float64))
    dev += truth.head_translation[:, None]
    ui = names.index("UI")
    err = np.nanmedian(np.abs(dev[:, ui] - rec.frames.positions[: len(dev), ui]))
    assert err < 0.5  # sensor noise only
    # one angle encoding: phi = atan2(y, x), theta = asin(z), degrees
    s = synth(0.2)
    axes_dev = np.einsum("nab,ncb->nca", s.rotation, s.axes_head)
    np.testing.assert_allclose(axes_from_angles(s.recording.frames.angles), axes_dev, atol=1e-5)
    # … which the simulator uses too: the upper incisor's coil axis, decoded the same way
    # and taken back into the head frame, stays put while the head turns
    n = len(truth.seq)
    ui_axis = axes_from_angles(rec.frames.angles[:n, ui].astype(np.float64))
    in_head = np.einsum("nba,nb->na", truth.head_rotation, ui_axis)
    spread = np.degrees(np.arccos(np.clip(in_head @ np.median(in_head, axis=0)
                                          / np.linalg.norm(np.median(in_head, axis=0)), -1, 1)))
    turned = np.degrees(np.arccos(np.clip(ui_axis @ ui_axis[0], -1, 1)))
    assert np.median(spread) < 1.0 < turned.max()  # fmt: skip
