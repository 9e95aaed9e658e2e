"""The host-time fallback: regress both counters on host monotonic time, then compose."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic import make_trial

from emacap.errors import SyncError
from emacap.model import AudioBlock
from emacap.sync.hosttime import HostStamps, dejitter_ns, fit_host_time


def test_host_time_map_is_within_a_millisecond_with_2ms_jitter():
    tr = make_trial(60.0, offset_s=0.3, drift_ppm=-150.0, host_jitter_s=0.002, seed=5)
    fs = HostStamps.from_frames(tr.frames)
    au = HostStamps.from_audio_blocks(tr.blocks)
    assert fs is not None and au is not None
    (h,) = fit_host_time(fs, au, (0, len(tr.truth)))
    err_s = (h.segment.position(tr.frames.seq) - tr.truth) / 48000.0
    assert np.sqrt(np.mean(err_s**2)) < 1e-3
    # the drift is seen to within tens of ppm from one minute of stamps
    assert (h.segment.ratio / 192.0 - 1) * 1e6 == pytest.approx(-150.0, abs=30.0)
    # jitter of an exponential(2 ms) delay: its standard deviation, about 2 ms
    assert 1000 < h.frame_jitter_us < 3000 and 1000 < h.audio_jitter_us < 3000
    # statistical error: small against the jitter, larger at the ends than on average
    assert 0 < h.expected_rms_us < h.expected_max_us < 200
    assert h.n_frame_stamps > 0.9 * len(tr.truth)


def test_dejitter_straightens_stamps():
    tr = make_trial(20.0, host_jitter_s=0.002, seed=2)
    fs = HostStamps.from_frames(tr.frames)
    assert fs is not None
    d = dejitter_ns(fs)
    step = np.diff(d) * 1e-9
    assert np.ptp(step) < 1e-6  # a straight line, up to ns rounding
    assert abs(np.median(step) - 1 / 250 * (1 + 30e-6)) < 1e-8  # the host clock's own drift


def test_audio_overflow_splits_the_segment():
    tr = make_trial(20.0, host_jitter_s=0.001, seed=3)
    blocks = list(tr.blocks)
    # 0.1 s of audio is lost at block 1000 (10 s): later stored samples are 4800 early
    lost = 10
    kept = blocks[:1000] + blocks[1000 + lost :]
    kept[1000] = AudioBlock(
        kept[1000].first_sample,
        kept[1000].samples,
        48000.0,
        host_time_ns=kept[1000].host_time_ns,
        overflow=True,
    )
    fs = HostStamps.from_frames(tr.frames)
    au = HostStamps.from_audio_blocks(kept)
    fits = fit_host_time(fs, au, (0, len(tr.truth)))
    assert len(fits) == 2
    a, b = fits[0].segment, fits[1].segment
    assert a.seq_end == b.seq_start == pytest.approx(2500, abs=1)
    # after the overflow, stored position = true position - 4800 samples
    k = np.arange(b.seq_start + 10, b.seq_end, 500)
    np.testing.assert_allclose(b.position(k), tr.truth[k] - lost * 480, atol=0.002 * 48000)


def test_files_have_no_host_stamps():
    tr = make_trial(2.0)
    assert HostStamps.from_frames(tr.frames) is None
    with pytest.raises(SyncError, match="differ"):
        HostStamps(np.arange(3.0), np.arange(4), np.zeros(0))


def test_unstamped_blocks_count_samples_but_give_no_stamp():
    tr = make_trial(4.0, host_jitter_s=0.001, seed=6)
    assert tr.blocks is not None
    blocks = list(tr.blocks)
    for k in (0, 50, 51, 200):  # e.g. blocks read back from a file, or a stamp missed
        b = blocks[k]
        blocks[k] = AudioBlock(b.first_sample, b.samples, 48000.0, overflow=(k == 51))
    st = HostStamps.from_audio_blocks(blocks)
    assert st is not None and len(st.counter) == len(blocks) - 4 and (st.host_ns != 0).all()
    assert st.counter[0] == 2 * 480  # block 1's end: block 0's samples still count
    assert st.breaks.tolist() == [49]  # the overflow at block 51 starts at block 52's stamp
    assert HostStamps.from_audio_blocks(blocks[:1] + [blocks[50]]) is None


def test_frames_that_came_in_one_burst_are_a_sync_error_not_an_overflow():
    """Found by the soak (tests/test_soak.py): a segment after a reconnect whose frames all
    but one share one host stamp fits a line of slope 0; its inverse is infinite, and
    the cut at an audio overflow raised OverflowError (int of infinity) in the recorder."""
    seq = np.arange(100, 110, dtype=np.float64)
    host = np.full(10, 2_000_000_000, np.int64)
    host[-1] += 40_000_000
    frames = HostStamps(seq, host, np.zeros(0, np.int64))
    blocks = np.arange(1, 101)
    audio = HostStamps(blocks * 480.0, 1_500_000_000 + blocks * 10_000_000, np.array([50]))
    with pytest.raises(SyncError, match="do not advance"):
        fit_host_time(frames, audio, (100, 110))
