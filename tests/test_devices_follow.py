"""follow://: a .pos file (or a folder's NNNN.pos) read while another process writes it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from emacap.cli.main import main
from emacap.devices import open_device
from emacap.devices.follow import FileChangedError, FollowDevice
from emacap.errors import DeviceError, DeviceTimeoutError, FormatError, UsageError
from emacap.formats.pos import read_pos, value_offset, write_pos
from emacap.model import Channel, ChannelRole, FrameBlock, FrameFlag, SensorLayout

# The writer runs in its own process, as Carstens' recorder would: it copies each
# source file to its target in chunks of the given sizes (cycled), pausing after each.
_WRITER = r"""
import json, sys, time
for job in json.loads(sys.argv[1]):
    data = open(job["src"], "rb").read()
    time.sleep(job.get("delay", 0.0))
    with open(job["dst"], "wb", buffering=0) as f:
        i = k = 0
        while i < len(data):
            n = job["chunks"][k % len(job["chunks"])]
            f.write(data[i : i + n])
            i += n
            k += 1
            time.sleep(job["pause"])
"""


def _source(tmp: Path, name: str, n: int, ch: int = 3, seed: int = 0, **kw: object) -> Path:
    """A real .pos of ``n`` samples (one sensor untracked: NaN) outside the followed folder."""
    rng = np.random.default_rng(seed)
    data = rng.normal(0, 30, (n, ch, 7)).astype(np.float32)
    data[:, ch - 1, :6] = np.nan
    src = tmp / "src" / name
    src.parent.mkdir(exist_ok=True)
    write_pos(src, data, 250, **kw)  # type: ignore[arg-type]
    return src


def _writer(jobs: list[dict]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", _WRITER, json.dumps(jobs)])


def _samples(path: Path) -> np.ndarray:
    return np.asarray(read_pos(path).data)


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, np.float32).view(np.uint32)


def _until_written(dev: FollowDevice, proc: subprocess.Popen,
                   note: Callable[[FrameBlock], Any] = lambda b: b) -> list[Any]:
    """``note(block)`` of every block, read as it came, until the writer has exited and
    what it wrote is all read (no clock involved)."""
    notes = []
    while True:
        done = proc.poll() is not None  # before the reads: all it wrote is there for them
        while (block := dev.read(timeout=0.05)) is not None:
            notes.append(note(block))
        if done:
            return notes


def test_follows_another_process_writing_odd_chunks_bit_for_bit(tmp_path):
    src = _source(tmp_path, "0001.pos", 300, ch=4, seed=1)
    dst = tmp_path / "0001.pos"
    dst.touch()  # the recorder creates the file before it writes anything
    proc = _writer([{"src": str(src), "dst": str(dst), "chunks": [1, 7, 333], "pause": 0.002}])
    try:
        with open_device(f"follow://{dst}?poll=0.005") as dev:
            assert isinstance(dev, FollowDevice)
            assert (dev.info.n_channels, dev.info.rate_hz, dev.info.model) == (4, 250.0, "follow")
            blocks = _until_written(dev, proc)
    finally:
        assert proc.wait(30) == 0
    fb = FrameBlock.concat(blocks)
    np.testing.assert_array_equal(_bits(fb.to_pos_array()), _bits(_samples(src)))
    np.testing.assert_array_equal(fb.seq, np.arange(300))  # in order, no duplicates
    np.testing.assert_array_equal(fb.device_time_ns, np.round(np.arange(300) * 4e6))
    assert len(blocks) > 3  # really delivered while it was written, not at the end
    assert (np.diff(fb.host_time_ns) >= 0).all() and dev.stats.frames == 300
    assert dev.stats.gaps == 0 and not dev.ended  # without idle_end it follows on


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(chunks=st.lists(st.integers(1, 600), min_size=1, max_size=4), ch=st.integers(1, 5),
       n=st.integers(0, 60))
def test_any_chunking_delivers_exactly_the_samples_written(tmp_path_factory, chunks, ch, n):
    tmp = tmp_path_factory.mktemp("chunks")
    src = _source(tmp, "t.pos", n, ch=ch)
    dst = tmp / "t.pos"
    proc = _writer([{"src": str(src), "dst": str(dst), "chunks": chunks, "pause": 0.0005}])
    try:
        with FollowDevice(f"follow://{dst}", poll=0.002) as dev:
            blocks = _until_written(dev, proc)
    finally:
        assert proc.wait(30) == 0
    got = FrameBlock.concat(blocks).to_pos_array() if blocks else np.zeros((0, ch, 7), np.float32)
    np.testing.assert_array_equal(_bits(got), _bits(_samples(src)))
    assert sum(len(b) for b in blocks) == n


def test_a_late_header_is_waited_for(tmp_path):
    src = _source(tmp_path, "0001.pos", 20)
    raw = src.read_bytes()
    dst = tmp_path / "0001.pos"
    dst.write_bytes(raw[:10])  # inside the magic
    half = tmp_path / "half.pos"
    half.write_bytes(raw[:40])  # inside the header lines
    dev = FollowDevice(f"follow://{dst}?open_timeout=0.2&poll=0.01")
    with pytest.raises(DeviceTimeoutError, match=r"0001\.pos: header still incomplete after "
                       r"open_timeout=0\.2 s \(the file has 10 bytes\)"):
        dev.open()
    # The rest of the header (and the samples) arrive while open() waits.
    proc = _writer([{"src": str(src), "dst": str(dst), "chunks": [3], "pause": 0.001,
                     "delay": 0.2}])
    try:
        with FollowDevice(f"follow://{dst}", open_timeout=10) as dev:
            assert dev.header is not None and dev.header.n_channels == 3
            got = FrameBlock.concat(_until_written(dev, proc)).to_pos_array()
    finally:
        assert proc.wait(30) == 0
    np.testing.assert_array_equal(_bits(got), _bits(_samples(src)))


def test_the_ag501_reference_file_followed_in_odd_chunks_is_read_as_read_pos_reads_it(
        tmp_path, data_dir):
    src = data_dir / "ag50x" / "artk_ag501.pos"  # written by other software (tests/data/README)
    dst = tmp_path / "0001.pos"
    proc = _writer([{"src": str(src), "dst": str(dst), "chunks": [1, 7, 333], "pause": 0.001}])
    try:
        with FollowDevice(f"follow://{dst}", poll=0.005) as dev:
            assert (dev.info.n_channels, dev.info.rate_hz) == (16, 250.0)
            blocks = _until_written(dev, proc)
    finally:
        assert proc.wait(30) == 0
    np.testing.assert_array_equal(_bits(FrameBlock.concat(blocks).to_pos_array()),
                                  _bits(_samples(src)))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(version=st.sampled_from(["V002", "V003"]), ch=st.integers(1, 20),
       rate=st.sampled_from([100, 200, 250, 1250]), cut=st.floats(0, 1, exclude_max=True))
def test_every_header_prefix_means_wait_never_broken(tmp_path_factory, version, ch, rate, cut):
    tmp = tmp_path_factory.mktemp("prefix")
    whole = tmp / "whole.pos"
    write_pos(whole, np.zeros((1, ch, 7), np.float32), rate, version=version)
    raw = whole.read_bytes()
    header_size = read_pos(whole).header.header_size
    dst = tmp / "0001.pos"
    dst.write_bytes(raw[: int(cut * header_size)])
    with pytest.raises(DeviceTimeoutError, match="header still incomplete"):
        FollowDevice(f"follow://{dst}?open_timeout=0").open()
    dst.write_bytes(raw[:header_size])
    with FollowDevice(f"follow://{dst}?open_timeout=0") as dev:
        assert dev.header == read_pos(whole).header


def test_a_file_that_does_not_exist_yet_is_waited_for_then_refused(tmp_path):
    with pytest.raises(DeviceTimeoutError, match=r"0007\.pos does not exist after open_timeout"):
        FollowDevice(f"follow://{tmp_path}/0007.pos?open_timeout=0.05").open()
    with pytest.raises(DeviceError, match="no such folder"):
        FollowDevice(f"follow://{tmp_path}/nowhere/0001.pos").open()
    with pytest.raises(DeviceTimeoutError, match="no NNNN.pos in"):
        FollowDevice(f"follow://{tmp_path}?open_timeout=0").open()


def test_a_partial_sample_waits_for_its_last_byte(tmp_path):
    src = _source(tmp_path, "0001.pos", 3)
    raw = src.read_bytes()
    header_size = read_pos(src).header.header_size
    sample = 3 * 7 * 4
    dst = tmp_path / "0001.pos"
    dst.write_bytes(raw[: header_size + 2 * sample - 1])
    with FollowDevice(f"follow://{dst}?poll=0.01") as dev:
        first = dev.read(timeout=0.1)
        assert first is not None and list(first.seq) == [0]
        assert dev.read(timeout=0.05) is None  # 83 of 84 bytes: not a sample yet
        with open(dst, "ab") as f:
            f.write(raw[header_size + 2 * sample - 1 : -5])
        second = dev.read(timeout=1)
        assert second is not None and list(second.seq) == [1]
        with open(dst, "ab") as f:
            f.write(raw[-5:])
        third = dev.read(timeout=1)
    assert third is not None and list(third.seq) == [2]
    got = FrameBlock.concat([first, second, third]).to_pos_array()
    np.testing.assert_array_equal(_bits(got), _bits(_samples(src)))


def test_an_ag500_file_without_header_is_followed_too(tmp_path, data_dir):
    raw = (data_dir / "ag50x" / "artk_ag500.pos").read_bytes()  # V001: 12 channels, 200 Hz
    dst = tmp_path / "0001.pos"
    dst.write_bytes(raw[:500])  # 1.5 samples: the first bytes are no magic, so V001
    with FollowDevice(f"follow://{dst}?poll=0.01") as dev:
        assert (dev.info.n_channels, dev.info.rate_hz) == (12, 200.0)
        first = dev.read(timeout=1)
        with open(dst, "ab") as f:
            f.write(raw[500:])
        blocks = [first, *iter(lambda: dev.read(timeout=0.1), None)]
    np.testing.assert_array_equal(_bits(FrameBlock.concat(blocks).to_pos_array()),
                                  _bits(_samples(data_dir / "ag50x" / "artk_ag500.pos")))


def test_a_shrinking_file_is_an_error_naming_file_and_offset(tmp_path):
    src = _source(tmp_path, "0001.pos", 10)
    dst = tmp_path / "0001.pos"
    dst.write_bytes(src.read_bytes())
    with FollowDevice(f"follow://{dst}") as dev:
        assert dev.read(timeout=1) is not None
        assert dev.header is not None
        cut = value_offset(dev.header, 4, 0, 0)
        os.truncate(dst, cut)
        with pytest.raises(FileChangedError, match=rf"0001\.pos: byte {cut}: shrank from "):
            dev.read(timeout=0.1)
    try:
        raise FileChangedError("x", dst, 1)
    except DeviceError as e:  # capture reports it as a lost device
        assert isinstance(e, FormatError) and e.offset == 1


def test_a_shrink_inside_the_partial_sample_is_caught_too(tmp_path):
    src = _source(tmp_path, "0001.pos", 4)
    dst = tmp_path / "0001.pos"
    dst.write_bytes(src.read_bytes()[:-10])
    with FollowDevice(f"follow://{dst}") as dev:
        assert dev.read(timeout=1) is not None
        size = dst.stat().st_size
        os.truncate(dst, size - 3)
        with pytest.raises(FileChangedError, match=rf"byte {size - 3}: shrank from {size} to"):
            dev.read(timeout=0.1)


def test_a_replaced_or_removed_file_is_an_error(tmp_path):
    src = _source(tmp_path, "0001.pos", 10)
    other = _source(tmp_path, "other.pos", 20, seed=5)
    dst = tmp_path / "0001.pos"
    dst.write_bytes(src.read_bytes())
    with FollowDevice(f"follow://{dst}") as dev:
        assert dev.read(timeout=1) is not None
        assert dev.header is not None
        end = value_offset(dev.header, 10, 0, 0)
        tmp = tmp_path / "new.tmp"
        tmp.write_bytes(other.read_bytes())
        os.replace(tmp, dst)  # a longer file under the same name: never read on from byte end
        with pytest.raises(FileChangedError, match=rf"0001\.pos: byte {end}: replaced by "):
            dev.read(timeout=0.1)
    with FollowDevice(f"follow://{dst}") as dev:
        dst.unlink()
        with pytest.raises(FileChangedError, match="removed while followed"):
            dev.read(timeout=0.1)


def test_a_folder_moves_from_0001_to_0002(tmp_path):
    session = tmp_path / "session"
    session.mkdir()
    layout = SensorLayout("lab", (Channel("TT"), Channel("UL"), Channel("REF", ChannelRole.REFERENCE)))
    s1 = _source(tmp_path, "0001.pos", 120, seed=1)
    s2 = _source(tmp_path, "0002.pos", 80, seed=2, version="V003", layout=layout)
    s1_cut = tmp_path / "src" / "0001-cut.pos"
    s1_cut.write_bytes(s1.read_bytes() + b"\x00" * 5)  # the recorder died mid-sample
    jobs = [{"src": str(s1_cut), "dst": str(session / "0001.pos"), "chunks": [97, 1, 500],
             "pause": 0.002},
            {"src": str(s2), "dst": str(session / "0002.pos"), "chunks": [7, 333],
             "pause": 0.002, "delay": 0.1}]
    proc = _writer(jobs)
    try:
        with open_device(f"follow://{session}", poll=0.005) as dev:
            seen = _until_written(dev, proc, lambda b: (
                b, dev.path.name if dev.path else "", list(dev.info.sensor_names)))
            files = dev.files_started
    finally:
        assert proc.wait(30) == 0
    first = [b for b, name, _ in seen if name == "0001.pos"]
    second = [b for b, name, _ in seen if name == "0002.pos"]
    assert len(first) + len(second) == len(seen) and files == 2
    names = {name: sensors for _, name, sensors in seen}
    np.testing.assert_array_equal(_bits(FrameBlock.concat(first).to_pos_array()),
                                  _bits(_samples(s1)))
    b2 = FrameBlock.concat(second)
    np.testing.assert_array_equal(_bits(b2.to_pos_array()), _bits(_samples(s2)))
    # how the consumer sees the new file: seq restarts at 0 with CLOCK_JUMP | GAP_BEFORE
    np.testing.assert_array_equal(b2.seq, np.arange(80))
    new = FrameFlag.CLOCK_JUMP | FrameFlag.GAP_BEFORE
    assert b2.flags[0] & new == new and not (b2.flags[1:] & new).any()
    assert not (FrameBlock.concat(first).flags & new).any()
    assert dev.stats.bytes_skipped == 5  # the partial sample 0001.pos ended with
    # V002 names no sensors; 0002.pos's V003 header does
    assert names == {"0001.pos": ["Ch1", "Ch2", "Ch3"], "0002.pos": ["TT", "UL", "REF"]}


def test_a_folder_starts_at_its_newest_trial_and_start_end_skips_its_samples(tmp_path):
    for i, n in ((1, 5), (2, 7), (10, 9)):  # 10 > 2: by number, not by name
        (tmp_path / f"{i:04d}.pos").write_bytes(_source(tmp_path, f"{i}.pos", n, seed=i)
                                                .read_bytes())
    (tmp_path / "notes.pos").write_bytes(b"not a trial")
    with FollowDevice(f"follow://{tmp_path}?idle_end=0.1") as dev:
        assert dev.path is not None and dev.path.name == "0010.pos"
        assert sum(len(b) for b in dev) == 9
    with FollowDevice(f"follow://{tmp_path}?start=end&poll=0.01") as dev:
        assert dev.read(timeout=0.05) is None
        more = _source(tmp_path, "more.pos", 12, seed=10).read_bytes()
        header_size = read_pos(tmp_path / "0010.pos").header.header_size
        with open(tmp_path / "0010.pos", "ab") as f:
            f.write(more[header_size + 9 * 84 :])
        block = dev.read(timeout=1)
    assert block is not None and list(block.seq) == [9, 10, 11]  # seq = index in the file
    np.testing.assert_array_equal(_bits(block.to_pos_array()), _bits(_samples(tmp_path /
                                                                               "src/more.pos")[9:]))


def test_idle_end_ends_the_stream_once_nothing_new_came(tmp_path):
    src = _source(tmp_path, "0001.pos", 40)
    dst = tmp_path / "0001.pos"
    dst.write_bytes(src.read_bytes())
    with FollowDevice(f"follow://{dst}?idle_end=0.1&poll=0.01") as dev:
        blocks = list(dev)  # iteration stops when the stream has ended
        assert dev.ended
    np.testing.assert_array_equal(_bits(FrameBlock.concat(blocks).to_pos_array()),
                                  _bits(_samples(src)))


def test_capture_of_a_followed_file_stops_when_the_recorder_stops(tmp_path, capsys):
    src = _source(tmp_path, "0001.pos", 30)
    dst = tmp_path / "0001.pos"
    dst.write_bytes(src.read_bytes())
    out = tmp_path / "copy.pos"
    rc = main(["capture", "--device", f"follow://{dst}?idle_end=0.2", "--frames", "1000",
               "--out", str(out), "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert rc == 0 and summary["samples"] == 30 and summary["source_ended"]
    np.testing.assert_array_equal(_bits(read_pos(out).data), _bits(_samples(src)))


def test_the_next_file_must_keep_the_channel_count(tmp_path):
    (tmp_path / "0001.pos").write_bytes(_source(tmp_path, "a.pos", 5, ch=3).read_bytes())
    with FollowDevice(f"follow://{tmp_path}") as dev:
        assert sum(len(b) for b in iter(lambda: dev.read(timeout=0.05), None)) == 5
        (tmp_path / "0002.pos").write_bytes(_source(tmp_path, "b.pos", 5, ch=4).read_bytes())
        with pytest.raises(DeviceError, match=r"0002\.pos: 4 channels at 250 Hz, but the "
                           r"stream from .*0001\.pos has 3"):
            dev.read(timeout=2)  # the folder is listed every 0.25 s


def test_an_implausible_sample_is_delivered_as_nan_counted_and_logged_at_its_byte(tmp_path,
                                                                                  caplog):
    src = _source(tmp_path, "0001.pos", 6)
    data = _samples(src).copy()
    data[4, 1, 2] = 5e6  # mm: no articulograph's value
    data[5, 0, 0] = np.inf
    dst = tmp_path / "0001.pos"
    write_pos(dst, data, 250)
    header = read_pos(src).header  # the same header: 3 channels at 250 Hz
    with caplog.at_level("WARNING"), FollowDevice(f"follow://{dst}") as dev:
        block = dev.read(timeout=0.1)
        assert block is not None and len(block) == 6
        assert dev.stats.implausible == 2 and dev.stats.to_dict()["implausible"] == 2
    assert np.isnan(block.positions[4, 1]).all() and np.isnan(block.rms[4, 1])
    assert np.isnan(block.positions[5, 0]).all()
    good = np.ones((6, 3), bool)
    good[4, 1] = good[5, 0] = False
    good[:, 2] = False  # the untracked sensor
    assert np.array_equal(block.positions[good], data[:, :, :3][good])
    logged = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert any(f"byte {value_offset(header, 4, 1, 2)}: sample 4, channel 2, z: 5e+06 mm" in m
               for m in logged)


@pytest.mark.parametrize(("query", "message"), [
    ("pol=0.1", r"unknown option 'pol' \(known: poll, open_timeout, start, idle_end\)"),
    ("poll=0", "option poll=0 must be > 0 s"),
    ("poll=fast", "option poll='fast' is not a valid float"),
    ("start=middle", "option start='middle' must be begin or end"),
    ("idle_end=-1", "option idle_end=-1 must be > 0 s"),
    ("open_timeout=-2", "option open_timeout=-2 must be >= 0 s"),
])
def test_options_are_checked_by_name(tmp_path, query, message):
    with pytest.raises(UsageError, match=message):
        FollowDevice(f"follow://{tmp_path}/0001.pos?{query}")


def test_keyword_options_are_checked_too(tmp_path):
    with pytest.raises(UsageError, match="unknown option 'speed'"):
        FollowDevice(f"follow://{tmp_path}/0001.pos", speed=2)
    with pytest.raises(DeviceError, match="neither a folder nor a .pos file"):
        FollowDevice(f"follow://{tmp_path}/0001.txt").open()


def test_capture_writes_a_copy_of_a_followed_file(tmp_path, capsys):
    src = _source(tmp_path, "0001.pos", 250, ch=4, seed=3)
    dst = tmp_path / "0001.pos"
    out = tmp_path / "copy" / "0001.pos"
    out.parent.mkdir()
    proc = _writer([{"src": str(src), "dst": str(dst), "chunks": [333, 1, 7], "pause": 0.001}])
    try:
        rc = main(["capture", "--device", f"follow://{dst}", "--frames", "250",
                   "--out", str(out), "--json"])
    finally:
        assert proc.wait(30) == 0
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["samples"] == 250 and summary["filled_nan"] == 0
    copy = read_pos(out)
    assert (copy.n_channels, copy.rate_hz) == (4, 250.0)
    np.testing.assert_array_equal(_bits(copy.data), _bits(_samples(src)))


def test_capture_of_a_file_that_shrinks_reports_then_fails_in_one_line(tmp_path, capsys):
    src = _source(tmp_path, "0001.pos", 50)
    dst = tmp_path / "0001.pos"
    dst.write_bytes(src.read_bytes())
    script = (f"import os, time; time.sleep(0.3); os.truncate({str(dst)!r}, "
              f"{dst.stat().st_size - 84 * 10})")
    proc = subprocess.Popen([sys.executable, "-c", script])
    try:
        rc = main(["capture", "--device", f"follow://{dst}", "--frames", "1000",
                   "--out", str(tmp_path / "copy.pos")])
    finally:
        assert proc.wait(30) == 0
    assert rc == 1
    captured = capsys.readouterr()
    assert "wrote" in captured.out and "50 samples" in captured.out
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and "0001.pos: byte" in err[0] and "shrank from" in err[0]
