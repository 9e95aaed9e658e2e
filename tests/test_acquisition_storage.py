"""The HDF5 trial file: every field stored, readable while recording, sync redone from it."""

from __future__ import annotations

import errno

import h5py
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from synthetic import AUDIO_RATE, RATE, make_trial

from emacap.acquisition.storage import (
    TrialWriter,
    finalize_trial,
    read_trial_file,
    rewrite_trial_file,
    sha256_file,
)
from emacap.errors import SessionError
from emacap.formats import read_recording
from emacap.gaps import GapFiller
from emacap.model import AudioBlock, FrameBlock, FrameFlag, SensorLayout
from emacap.recording_info import RecordingInfo
from emacap.sync.align import synchronize

LAYOUT = SensorLayout.generic(2)


class Clock:
    """Seconds that move only when the test says so."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _store(path, frames, blocks, *, frame_block=5, clock=None, info=None):
    w = TrialWriter(path, LAYOUT, rate_hz=RATE, audio_rate_hz=AUDIO_RATE,
                    info=info or RecordingInfo(sync_channel=1),
                    **({"clock": clock} if clock else {}))  # fmt: skip
    for i in range(0, len(frames), frame_block):
        w.write_frames(frames[i : i + frame_block])
    for b in blocks:
        w.write_audio(b)
    w.close()
    return w


def _same_sync(a, b) -> None:
    assert a.to_dict() == b.to_dict()
    assert a.quality.method == b.quality.method


@pytest.mark.parametrize("sync_channel", [1, None])
def test_sync_redone_from_the_file_equals_sync_on_the_originals(tmp_path, sync_channel):
    tr = make_trial(6.0, host_jitter_s=0.0005, drift_ppm=35.0, sync_flags=True, seed=3)
    _store(tmp_path / "0001.h5", tr.frames, tr.blocks)
    data = read_trial_file(tmp_path / "0001.h5")
    want = synchronize(tr.frames, tr.blocks, frame_rate_hz=RATE, sync_channel=sync_channel)
    got = data.synchronize(sync_channel=sync_channel)
    assert want.quality.method == ("pulses" if sync_channel == 1 else "host-time")
    _same_sync(want, got)


@given(
    st.lists(st.integers(1, 40), min_size=1, max_size=12),  # frames per delivered block
    st.lists(st.integers(0, 7), min_size=12, max_size=12),  # frames lost before each block
    st.lists(st.integers(1, 700), min_size=1, max_size=10),  # audio block sizes
    st.sets(st.integers(0, 9), max_size=3),  # overflowed audio blocks
)
@settings(max_examples=25, deadline=None)
def test_every_field_and_stamp_is_stored_and_holes_are_nan_frames(
    tmp_path_factory, sizes, lost, audio_sizes, overflow
):
    rng = np.random.default_rng(len(sizes))
    blocks, seq = [], 100
    for n, skip in zip(sizes, lost, strict=False):
        seq += skip if blocks else 0
        s = np.arange(seq, seq + n)
        seq += n
        blocks.append(FrameBlock(
            s, s * 4_000_000, 10**12 + s * 4_000_123, rng.normal(size=(n, 2, 3)),
            rng.normal(size=(n, 2, 2)), rng.random((n, 2)), rng.integers(0, 4, n), rng.random((n, 2)),
        ))  # fmt: skip
    audio, first = [], 0
    for i, n in enumerate(audio_sizes):
        first += 17 if i in overflow else 0  # an overflow loses samples
        audio.append(AudioBlock(first, rng.normal(size=(n, 2)), AUDIO_RATE, adc_time=0.5 + i,
                                host_time_ns=7 + i, overflow=i in overflow))  # fmt: skip
        first += n
    path = tmp_path_factory.mktemp("t") / "0001.h5"
    w = TrialWriter(path, LAYOUT, rate_hz=RATE)
    for b in blocks:
        w.write_frames(b)
    for a in audio:
        w.write_audio(a)
    w.close()
    data = read_trial_file(path)
    filler = GapFiller()  # what the writer does, block by block
    want = FrameBlock.concat([filler(b) for b in blocks])
    for name in ("seq", "device_time_ns", "host_time_ns", "positions", "angles", "rms",
                 "flags", "extra"):  # fmt: skip
        np.testing.assert_array_equal(getattr(data.frames, name), getattr(want, name), err_msg=name)
    assert np.all(np.diff(data.frames.seq) == 1)
    holes = [(int(b.seq[0]) - k, k) for b, k in zip(blocks[1:], lost[1:], strict=False) if k]
    assert [tuple(r) for r in data.gaps] == holes
    assert int(np.count_nonzero(data.frames.flags & FrameFlag.GAP_BEFORE)) >= len(holes)
    assert len(data.audio_blocks) == len(audio)
    for a, b in zip(audio, data.audio_blocks, strict=True):
        np.testing.assert_array_equal(a.samples, b.samples)
        assert (a.first_sample, a.adc_time, a.host_time_ns, a.overflow) == (
            b.first_sample, b.adc_time, b.host_time_ns, b.overflow
        )
    assert not data.truncated and data.state == "recording"


def test_readable_while_recording_and_flushed_every_interval(tmp_path):
    clock = Clock()
    tr = make_trial(2.0, host_jitter_s=0.0005)
    path = tmp_path / "0001.h5"
    w = TrialWriter(path, LAYOUT, rate_hz=RATE, clock=clock, flush_interval_s=0.25)
    seen = []
    for k, i in enumerate(range(0, len(tr.frames), 5)):  # 20 ms per block
        w.write_frames(tr.frames[i : i + 5])
        w.write_audio(tr.blocks[2 * k])
        w.write_audio(tr.blocks[2 * k + 1])
        clock.t += 0.02
        seen.append((clock.t, len(read_trial_file(path).frames), w.n_frames))
    w.close()
    # a reader never lags the writer by more than the interval plus one block
    assert all(written - readable <= (0.25 + 0.02) * RATE for _, readable, written in seen)
    assert seen[5][1] == 0 and seen[-1][1] > 0.8 * seen[-1][2]  # nothing flushed before 0.25 s


def test_finalize_writes_attributes_copies_and_nothing_pickled(tmp_path):
    tr = make_trial(4.0, host_jitter_s=0.0005, sync_flags=True)
    path = tmp_path / "trials" / "0007.h5"
    path.parent.mkdir()
    _store(path, tr.frames, tr.blocks, info=RecordingInfo(sync_channel=1, text="a dog"))
    fin = finalize_trial(path, dropped={"device queue": 3}, root=tmp_path)
    assert fin.sync_error is None and fin.sync is not None and fin.qa is not None
    assert [f["path"] for f in fin.files] == ["trials/0007.h5", "trials/0007.pos", "trials/0007.wav"]
    for f in fin.files:
        assert sha256_file(tmp_path / f["path"]) == f["sha256"]
    assert fin.counts["frames"] == len(tr.frames) and fin.counts["dropped"] == {"device queue": 3}
    data = read_trial_file(path)
    assert data.state == "final" and data.attrs["sync"] == fin.sync and data.info.text == "a dog"
    assert data.info.sync == fin.sync
    assert len(data.attrs["qa"]["sensors"]) == 2  # the whole report in the file
    assert fin.qa == {k: data.attrs["qa"][k] for k in fin.qa} and "sensors" not in fin.qa
    rec = read_recording(tmp_path / "trials" / "0007.pos")
    assert rec.info.sync == fin.sync and rec.layout == LAYOUT and rec.info.text == "a dog"
    np.testing.assert_array_equal(rec.frames.positions, tr.frames.positions)
    assert rec.audio is not None and rec.audio.shape == tr.audio.shape
    np.testing.assert_allclose(rec.audio, tr.audio, atol=1 / 2**15)

    def check(name, obj):
        for key, v in obj.attrs.items():
            assert isinstance(v, (str, bytes, int, float, np.integer, np.floating)), (name, key)
        if isinstance(obj, h5py.Dataset):
            assert obj.dtype.kind in "iufV", name
            assert all(obj.dtype[f].kind in "iuf" for f in obj.dtype.names or ())

    with h5py.File(path, "r") as f:
        check("/", f)
        f.visititems(check)


def test_a_trial_without_pulses_or_host_time_is_kept_with_the_reason(tmp_path):
    tr = make_trial(2.0)  # no host stamps
    audio = [AudioBlock(0, np.zeros((len(tr.audio), 2), np.float32))]
    _store(tmp_path / "0001.h5", tr.frames, audio)
    fin = finalize_trial(tmp_path / "0001.h5")
    assert fin.sync is None and fin.sync_error
    assert len(fin.files) == 3


def test_rewrite_keeps_everything(tmp_path):
    tr = make_trial(1.0, host_jitter_s=0.0005)
    frames = tr.frames[np.r_[0:50, 60:250]]  # a hole of 10 frames
    _store(tmp_path / "a.h5", frames, tr.blocks)
    a = read_trial_file(tmp_path / "a.h5")
    rewrite_trial_file(a, tmp_path / "b.h5")
    b = read_trial_file(tmp_path / "b.h5")
    np.testing.assert_array_equal(a.frames.to_pos_array(), b.frames.to_pos_array())
    np.testing.assert_array_equal(a.gaps, b.gaps)
    assert a.gaps.tolist() == [[50, 10]]
    np.testing.assert_array_equal(a.audio, b.audio)


def test_injected_write_failure_is_one_session_error_and_keeps_what_was_flushed(
    tmp_path, monkeypatch
):
    clock = Clock()
    tr = make_trial(2.0, host_jitter_s=0.0005)
    path = tmp_path / "0001.h5"
    w = TrialWriter(path, LAYOUT, rate_hz=RATE, clock=clock)
    w.write_frames(tr.frames[:100])
    clock.t = 1.0
    w.write_frames(tr.frames[100:200])  # flushed
    real = h5py.Dataset.resize

    def full(self, *a, **kw):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(h5py.Dataset, "resize", full)
    clock.t = 2.0
    with pytest.raises(SessionError, match="No space left on device; the trial is stopped") as e:
        w.write_frames(tr.frames[200:300])
    assert str(path) in str(e.value)
    with pytest.raises(SessionError, match="closed after a write failure"):
        w.write_frames(tr.frames[300:310])
    monkeypatch.setattr(h5py.Dataset, "resize", real)
    data = read_trial_file(path)
    np.testing.assert_array_equal(data.frames.seq, tr.frames.seq[:200])


def test_a_device_restart_is_stored_as_delivered_and_kept_without_sync(tmp_path):
    tr = make_trial(2.0, host_jitter_s=0.0005)
    w = TrialWriter(tmp_path / "0001.h5", LAYOUT, rate_hz=RATE)
    w.write_frames(tr.frames[:300])
    w.write_frames(tr.frames[:200])  # the counter starts again
    for b in tr.blocks:
        w.write_audio(b)
    w.close()
    fin = finalize_trial(tmp_path / "0001.h5")
    assert fin.sync is None and "not strictly increasing at frame 300" in (fin.sync_error or "")
    assert fin.counts["frames"] == 500 and fin.counts["gaps"] == 0
    seq = read_trial_file(tmp_path / "0001.h5").frames.seq
    np.testing.assert_array_equal(seq, np.r_[tr.frames.seq[:300], tr.frames.seq[:200]])
