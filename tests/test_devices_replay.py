"""replay://: recorded files played as if live, through the Device interface."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from emacap.devices import open_device
from emacap.devices.replay import ReplayDevice, Replayer, replay_path
from emacap.errors import FormatError, UsageError
from emacap.formats.pos import write_pos
from emacap.formats.wav import write_wav
from emacap.model import FrameBlock, FrameFlag, Recording, SensorLayout


@pytest.fixture
def trial(tmp_path):
    """A 250 Hz, 3-channel trial of 100 frames with 48 kHz stereo audio (0.4 s)."""
    rng = np.random.default_rng(7)
    data = rng.normal(0, 20, (100, 3, 7)).astype(np.float32)
    audio = (rng.uniform(-0.5, 0.5, (19200, 2)) * 32767).round() / 32767
    write_pos(tmp_path / "0001.pos", data, 250)
    write_wav(tmp_path / "0001.wav", audio.astype(np.float32), 48000, subtype="PCM_16")
    return tmp_path / "0001.pos", data, audio.astype(np.float32)


def test_pos_trial_plays_at_its_rate_with_its_audio(trial):
    path, data, audio = trial
    dev = ReplayDevice(f"replay://{path}?speed=4")
    with dev:
        assert (dev.info.n_channels, dev.info.rate_hz) == (3, 250)
        blocks = []
        audio_blocks = []
        while not dev.ended:
            b = dev.read(timeout=1.0)
            if b is not None:
                # never delivered before it was due on the replay clock
                assert time.monotonic_ns() >= b.host_time_ns[-1]
                blocks.append(b)
            a = dev.read_audio(timeout=0)
            if a is not None:
                audio_blocks.append(a)
        while (a := dev.read_audio(timeout=1.0)) is not None:
            audio_blocks.append(a)
    fb = FrameBlock.concat(blocks)
    np.testing.assert_array_equal(fb.to_pos_array(), data)
    np.testing.assert_array_equal(fb.seq, np.arange(100))
    # frames are stamped on the recorded schedule, scaled by speed: 1 / (250 Hz × 4) = 1 ms
    np.testing.assert_array_equal(np.diff(fb.host_time_ns), 1_000_000)
    assert dev.stats.frames == 100 and dev.stats.gaps == 0
    starts = [a.first_sample for a in audio_blocks]
    assert starts == [i * 480 for i in range(len(starts))]  # no holes, 10 ms blocks
    np.testing.assert_allclose(np.concatenate([a.samples for a in audio_blocks]), audio,
                               atol=1 / 32767)


def test_as_fast_as_possible_in_fixed_blocks(trial):
    path, data, _ = trial
    with open_device(f"replay://{path}", speed="max", block=32) as dev:
        blocks = list(dev)
        assert dev.ended
    assert [len(b) for b in blocks] == [32, 32, 32, 4]
    np.testing.assert_array_equal(FrameBlock.concat(blocks).to_pos_array(), data)


def test_mview_replay_keeps_audio(data_dir):
    dev = ReplayDevice(f"replay://{data_dir}/mview/F01_B01_S01_R01_N.mat?speed=inf&block=100")
    with dev:
        assert dev.info.n_channels == 8 and dev.info.rate_hz == 100
        assert dev.info.sensor_names[:3] == ["TR", "TB", "TT"]
        frames = sum(len(b) for b in dev)
        assert dev.replayer is not None and dev.replayer.has_audio
        first = dev.read_audio()
        assert first is not None and first.rate_hz == 44100 and first.first_sample == 0
    assert frames == 262


def test_a_lost_meas_id_is_replayed_as_a_nan_frame_at_its_seq(data_dir):
    from emacap.formats.wave_tsv import read_wave_tsv

    tsv = data_dir / "ndi_wave" / "Example3.tsv"
    # the oracle: the MeasId column as written, not the reader
    meas = [int(float(line.split("\t")[1])) for line in tsv.read_text().splitlines()[1:] if line]
    assert set(range(meas[0], meas[-1] + 1)) - set(meas) == {106}  # 105 → 107
    with open_device(f"replay://{tsv}", speed=50) as dev:
        fb = FrameBlock.concat(list(dev))
    np.testing.assert_array_equal(fb.seq, np.arange(meas[0], meas[-1] + 1))
    lost = 106 - meas[0]
    assert np.isnan(fb.positions[lost]).all() and np.isnan(fb.rms[lost]).all()
    assert fb.flags[lost + 1] & FrameFlag.GAP_BEFORE and not fb.flags[lost] & FrameFlag.GAP_BEFORE
    # the lost frame is due at its own time, so nothing after it is early
    assert len(set(np.diff(fb.host_time_ns).tolist())) == 1
    src = read_wave_tsv(tsv).frames
    kept = np.isin(fb.seq, meas)
    by_seq = {int(s): i for i, s in enumerate(src.seq)}
    np.testing.assert_array_equal(fb.positions[kept], src.positions[[by_seq[s] for s in meas]])


def test_read_times_out_before_a_frame_is_due():
    slow = Recording(SensorLayout.generic(1), FrameBlock.from_pos_array(np.zeros((3, 1, 7))), 2.0)
    rep = Replayer(slow).start()
    assert rep.read_frames(timeout=0.5) is not None  # frame 0 is due at once
    assert rep.read_frames(timeout=0.02) is None and not rep.frames_done  # frame 1 in 0.5 s
    assert rep.read_audio() is None and rep.audio_done


def test_bad_replay_urls(tmp_path):
    with pytest.raises(FormatError, match="no such file"):
        open_device(f"replay://{tmp_path}/missing.pos")
    (tmp_path / "notes.xyz").write_text("x")
    with pytest.raises(FormatError, match=r"unknown file format: a .xyz file"):
        open_device(f"replay://{tmp_path}/notes.xyz")
    for bad in ("0", "-1", "fast-ish"):
        with pytest.raises(UsageError, match="option speed"):
            open_device(f"replay://{tmp_path}/notes.xyz?speed={bad}")
    with pytest.raises(UsageError, match="no file"):
        open_device("replay://")
    with pytest.raises(UsageError, match="block"):
        open_device(f"replay://{tmp_path}/x.pos?block=0")
    assert replay_path("replay://Rel/Dir/T1.pos?speed=2") == "Rel/Dir/T1.pos"
    assert replay_path("replay:///abs/My%20Trial.pos") == "/abs/My Trial.pos"
    assert math.isinf(Replayer(Recording(SensorLayout.generic(1), FrameBlock.empty(1), 250),
                               speed=math.inf).speed)


def test_bad_keyword_options_name_the_option(trial):
    path = trial[0]
    with pytest.raises(UsageError, match="option block='abc'"):
        open_device(f"replay://{path}", block="abc")
    with pytest.raises(UsageError, match="option speed='slow'"):
        open_device(f"replay://{path}", speed="slow")


def test_opening_a_replay_does_not_import_the_simulator(trial):
    """replay:// is a file player: the engine (and scipy.signal, ~1 s) stays unloaded."""
    import subprocess
    import sys

    path, _, _ = trial
    code = (
        "import sys\n"
        "from emacap.devices import open_device\n"
        f"with open_device({'replay://' + str(path)!r}, speed='max') as dev:\n"
        "    n = sum(len(b) for b in dev)\n"
        "print(n, sorted(m for m in sys.modules if m.startswith('emacap.simulators')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split(None, 1)
    assert out == ["100", "[]\n"]
