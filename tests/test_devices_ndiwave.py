"""NDI Wave: the RTC3D codec on real captures, the device against a simulated server,
and the TSV export reader."""

from __future__ import annotations

import socket
import struct
import threading
import time

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from emacap.devices import open_device
from emacap.errors import (
    DeviceDisconnectedError,
    DeviceError,
    DeviceTimeoutError,
    FormatError,
    UsageError,
)
from emacap.formats.wave_tsv import read_wave_tsv, write_wave_tsv
from emacap.model import FrameBlock, FrameFlag
from emacap.protocols.rtc3d import (
    Frame6D,
    PacketType,
    Rtc3dDecoder,
    angles_to_quaternion,
    encode_command,
    encode_data_frame,
    parse_data_frame,
    quaternion_to_angles,
    read_capture,
)
from emacap.simulators.rtc3d_server import Rtc3dFaults, Rtc3dServer

WAVE = "ndi_wave"


# --- the real captures -----------------------------------------------------------
def test_legacy_capture_with_short_size_field(data_dir):
    (packet,) = read_capture(data_dir / WAVE / "rtc3d_df.bin")
    (f,) = packet.frames
    assert (f.frame, f.timestamp_us, f.n_tools) == (0, 19800, 15)
    np.testing.assert_allclose(f.positions[0], [22.1446, -137.4865, -69.5739], atol=1e-4)
    np.testing.assert_allclose(f.quaternions[0], [0.5035, -0.7375, -0.2202, 0.3926], atol=1e-4)
    # the last three tools are all zeros in the capture: not tracked
    assert np.isnan(f.positions[12:]).all() and np.isnan(f.quaternions[12:]).all()
    assert np.isfinite(f.positions[:12]).all() and (f.error[:12] == 0).all()
    norms = np.linalg.norm(f.quaternions[:12], axis=1)
    np.testing.assert_allclose(norms, 1, atol=1e-5)


@pytest.mark.parametrize("name,ts", [("rtc3d_streamdf.bin", 779200), ("rtc3d_streamdf2.bin", 769300)])
def test_bare_payload_captures(data_dir, name, ts):
    (packet,) = read_capture(data_dir / WAVE / name)
    (f,) = packet.frames
    assert (f.timestamp_us, f.n_tools) == (ts, 15)
    # same session as rtc3d_df.bin: tool 0 is the same sensor, a few frames later
    np.testing.assert_allclose(f.positions[0], [22.1446, -137.4865, -69.5739], atol=0.5)


def test_command_capture(data_dir):
    (packet,) = read_capture(data_dir / WAVE / "rtc3d_ok.bin")
    assert packet.type == PacketType.COMMAND and packet.text == "sendcurrentframe"
    assert encode_command("sendcurrentframe") == (data_dir / WAVE / "rtc3d_ok.bin").read_bytes()


def test_malformed_capture_is_a_clear_error(data_dir):
    path = data_dir / WAVE / "rtc3d_b.bin"
    with pytest.raises(FormatError) as e:
        read_capture(path)
    assert e.value.path == str(path) and e.value.offset is not None
    assert "corrupt or misaligned" in str(e.value)


def test_decoder_skips_the_malformed_packet_in_a_stream(data_dir):
    df, ok, bad = ((data_dir / WAVE / n).read_bytes() for n in
                   ("rtc3d_df.bin", "rtc3d_ok.bin", "rtc3d_b.bin"))
    stream = ok + df + bad + b"xyz" + df + ok
    dec = Rtc3dDecoder()
    got = []
    for i in range(0, len(stream), 7):  # arrives in small pieces
        got += dec.feed(stream[i:i + 7])
    assert [p.type for p in got] == [1, 3, 3, 1]
    assert [p.offset for p in got] == [0, 24, 24 + 508 + 545 + 3, len(stream) - 24]
    assert dec.bytes_skipped == 545 + 3 and dec.size_quirks == 2 and dec.buffered == 0


def test_truncated_capture(tmp_path, data_dir):
    p = tmp_path / "cut.bin"
    p.write_bytes((data_dir / WAVE / "rtc3d_ok.bin").read_bytes()
                  + (data_dir / WAVE / "rtc3d_df.bin").read_bytes()[:300])
    with pytest.raises(FormatError, match="truncated") as e:
        read_capture(p)
    assert e.value.offset == 24


# --- the codec on generated frames ---------------------------------------------------
def _frame(n_tools: int, frame: int, rng: np.random.Generator) -> Frame6D:
    q = rng.normal(size=(n_tools, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    pos = rng.uniform(-300, 300, (n_tools, 3))
    return Frame6D(frame, frame * 10_000, q.astype(np.float32), pos.astype(np.float32),
                   np.zeros(n_tools, np.float32))


def _sentinel_frame(values: list[float]) -> bytes:
    tools = struct.pack(">7fI", *values, 0)
    comp = struct.pack(">IIIQI", 20 + 4 + len(tools), 4, 1, 10, 1) + tools
    return struct.pack(">I", 1) + comp


def test_wave_sentinels_become_nan_and_partial_markers_are_rejected():
    (f,) = parse_data_frame(_sentinel_frame([-3.697314e28] * 7))
    assert np.isnan(f.positions).all() and np.isnan(f.quaternions).all() and np.isnan(f.error).all()
    (f,) = parse_data_frame(_sentinel_frame([float("nan")] * 7))
    assert np.isnan(f.positions).all()
    with pytest.raises(FormatError, match="not-tracked markers"):
        parse_data_frame(_sentinel_frame([1, 0, 0, 0, 5, -3.697314e28, 7]))
    with pytest.raises(FormatError, match="out of range"):
        parse_data_frame(_sentinel_frame([1, 0, 0, 0, 5, 2e5, 7]))
    with pytest.raises(FormatError, match="quaternion norm"):
        parse_data_frame(_sentinel_frame([0.5, 0, 0, 0, 5, 6, 7]))


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.integers(1, 16), min_size=1, max_size=6),
    st.lists(st.binary(max_size=40), min_size=6, max_size=6),
    st.integers(1, 97),
    st.integers(0, 2**32 - 1),
)
def test_every_frame_survives_garbage_and_any_chunking(tools, garbage, chunk, seed):
    """Frames separated by random bytes, fed in random-sized pieces: all recovered, exact."""
    rng = np.random.default_rng(seed)
    frames = [_frame(n, i, rng) for i, n in enumerate(tools)]
    stream = b"".join(g + encode_data_frame([f]) for g, f in zip(garbage, frames, strict=False))
    dec = Rtc3dDecoder()
    got = []
    for i in range(0, len(stream), chunk):
        got += [fr for p in dec.feed(stream[i:i + chunk]) for fr in p.frames]
    assert [g.frame for g in got] == [f.frame for f in frames]
    for g, f in zip(got, frames, strict=True):
        np.testing.assert_array_equal(g.positions, f.positions)
        np.testing.assert_array_equal(g.quaternions, f.quaternions)
    assert dec.bytes_skipped <= sum(len(g) for g in garbage)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.lists(st.tuples(st.integers(0, 10**9), st.integers(1, 255)),
                                          min_size=1, max_size=4))
# a flip in a component count once let a false C3D header (type 5) swallow the stream
@example(2756967702, [(379079072, 136), (819686902, 249), (564616178, 9), (122756878, 73)])
def test_corruption_loses_only_the_frames_it_touches(seed, flips):
    """Byte flips anywhere (headers, sizes, payload): every untouched frame still decodes exactly."""
    rng = np.random.default_rng(seed)
    frames = [_frame(int(rng.integers(1, 17)), i, rng) for i in range(12)]
    packets = [encode_data_frame([f]) for f in frames]
    bounds = np.cumsum([0] + [len(p) for p in packets])
    stream = bytearray(b"".join(packets))
    touched = set()
    for pos, xor in flips:
        pos %= len(stream)
        stream[pos] ^= xor
        touched.add(int(np.searchsorted(bounds, pos, side="right")) - 1)
    got = [fr for p in Rtc3dDecoder().feed(bytes(stream)) for fr in p.frames]
    for i, f in enumerate(frames):
        if i in touched:
            continue
        match = [g for g in got if g.frame == f.frame and g.n_tools == f.n_tools
                 and np.array_equal(g.positions, f.positions)
                 and np.array_equal(g.quaternions, f.quaternions)]
        assert match, f"untouched frame {i} was lost (touched: {sorted(touched)})"


@settings(max_examples=100, deadline=None)
@given(st.floats(-179.9, 179.9), st.floats(-89.9, 89.9))
def test_angles_quaternion_round_trip(phi, theta):
    q = angles_to_quaternion(np.array([phi, theta]))
    assert abs(np.linalg.norm(q) - 1) < 1e-6
    back = quaternion_to_angles(q)
    assert abs(back[1] - theta) < 2e-3
    if abs(theta) < 89:  # the azimuth is meaningless at the poles
        assert abs((back[0] - phi + 180) % 360 - 180) < 2e-3


def test_quaternion_to_angles_known_axes():
    s = np.sqrt(0.5)
    q = np.array([[1, 0, 0, 0], [s, 0, s, 0], [s, s, 0, 0], [np.nan] * 4])
    a = quaternion_to_angles(q)
    np.testing.assert_allclose(a[0], [0, 90], atol=1e-4)  # identity: axis = +z
    np.testing.assert_allclose(a[1], [0, 0], atol=1e-4)  # 90° about y: z → +x
    np.testing.assert_allclose(a[2], [-90, 0], atol=1e-4)  # 90° about x: z → -y
    assert np.isnan(a[3]).all()


# --- the device against the simulated server -------------------------------------------
class Ramp:
    """Deterministic frames: x = frame index, y = channel, channel 1 never tracked."""

    def __init__(self, n_channels: int = 4) -> None:
        self.i = 0
        self.ch = n_channels

    def __call__(self, n: int) -> FrameBlock:
        d = np.zeros((n, self.ch, 7), np.float32)
        t = np.arange(self.i, self.i + n)[:, None]
        d[:, :, 0], d[:, :, 1], d[:, :, 2] = t, np.arange(self.ch), -t / 10
        d[:, :, 3], d[:, :, 4], d[:, :, 5] = 30.0, 10.0, 2.0
        d[:, 1, :3] = np.nan
        self.i += n
        return FrameBlock.from_pos_array(d, first_seq=self.i - n)


def _wait_for(condition, seconds: float = 5.0) -> None:
    """Poll ``condition`` (a server thread's progress) until true; fail after ``seconds``."""
    deadline = time.monotonic() + seconds
    while not condition():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.01)


def _read_frames(dev, n: int) -> tuple[FrameBlock, np.ndarray]:
    blocks: list[FrameBlock] = []
    quats: list[np.ndarray] = []
    deadline = time.monotonic() + 30.0  # a deadline, not a pace: a loaded machine is slow
    while sum(len(b) for b in blocks) < n:
        assert time.monotonic() < deadline, "the server stopped streaming"
        b = dev.read(timeout=0.5)
        if b is not None:
            blocks.append(b)
            quats.append(dev.last_quaternions)
    return FrameBlock.concat(blocks), np.concatenate(quats)


def test_device_streams_simulated_frames():
    names = ["TT", "TB", "UL", "LL"]
    with Rtc3dServer(Ramp(), rate_hz=200, sensor_names=names, speed=4) as srv:
        with open_device(srv.url) as dev:
            assert dev.info.model == "NDI Wave" and dev.info.n_channels == 4
            assert dev.info.rate_hz == 200 and dev.info.sensor_names == names
            fb, quats = _read_frames(dev, 60)
        _wait_for(lambda: "BYE" in srv.commands)
        assert srv.commands == ["Version 1.0", "sendparameters", "streamframes frequency:200",
                                "streamframes stop", "BYE"]
    x = fb.positions[:, 0, 0]
    np.testing.assert_array_equal(fb.seq, x.astype(np.int64))  # seq = the Wave's frame number
    np.testing.assert_array_equal(fb.device_time_ns, fb.seq * 5_000_000)  # µs × 1000 at 200 Hz
    assert np.isnan(fb.positions[:, 1]).all() and np.isnan(quats[:, 1]).all()
    np.testing.assert_allclose(fb.angles[:, [0, 2, 3]], np.broadcast_to([30, 10], (len(fb), 3, 2)),
                               atol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(quats[:, 0], axis=1), 1, atol=1e-6)
    assert (fb.rms[:, 0] == 2).all() and (fb.host_time_ns > 0).all()
    assert dev.stats.gaps == 0 and dev.stats.frames == len(fb)


def test_device_copes_with_legacy_layout_garbage_and_drops():
    faults = Rtc3dFaults(legacy_layout=True, garbage_every=5, drop_every=9)
    with Rtc3dServer(Ramp(), rate_hz=100, faults=faults, speed=5) as srv:
        with open_device(srv.url, frequency=100) as dev:
            fb, _ = _read_frames(dev, 50)
            stats = dev.stats
    dropped = np.flatnonzero(np.diff(fb.seq) == 2) + 1
    assert stats.gaps == len(dropped) > 3 and stats.frames_lost == len(dropped)
    assert (np.diff(fb.seq) >= 1).all() and (np.diff(fb.seq) <= 2).all()
    assert all(fb.flags[i] & FrameFlag.GAP_BEFORE for i in dropped)
    assert stats.bytes_skipped > 0 and stats.crc_errors == 0
    # positions are exact despite the damage around them
    np.testing.assert_array_equal(fb.positions[:, 0, 0], np.arange(len(fb), dtype=np.float32))


def test_device_streams_the_software_articulograph():
    from emacap.simulators import EmaSimulator, SimConfig

    truth = EmaSimulator(SimConfig(seed=3, rate_hz=100)).next_frames(40)
    with Rtc3dServer.from_simulator(seed=3, rate_hz=100, speed=5) as srv:
        with open_device(srv.url) as dev:
            assert dev.info.sensor_names == truth_names(truth.n_channels)
            fb, quats = _read_frames(dev, 40)
    fb, quats = fb[:40], quats[:40]  # a loaded machine may bring more in the last read
    np.testing.assert_array_equal(fb.seq, truth.seq)
    np.testing.assert_array_equal(fb.positions, truth.positions)  # float32 travels exactly
    tracked = truth.valid()
    diff = np.abs(fb.angles - truth.angles)[tracked]
    diff[:, 0] = np.minimum(diff[:, 0], 360 - diff[:, 0])
    polar = np.abs(truth.angles[tracked][:, 1]) > 89  # azimuth undefined at the poles
    assert diff[~polar].max() < 2e-3 and diff[:, 1].max() < 2e-3
    np.testing.assert_array_equal(fb.rms[tracked], np.round(truth.rms[tracked]))
    assert np.isnan(quats[~tracked]).all()


def truth_names(n: int) -> list[str]:
    from emacap.model import SensorLayout

    names = SensorLayout.builtin("medina2022").names
    assert len(names) == n
    return names


def test_frames_of_a_reconfigured_wave_are_rejected_and_counted():
    ramp = Ramp(4)

    def source(n: int) -> FrameBlock:
        block = ramp(n)  # after frame 10 the Wave reports one tool fewer
        return block.select_channels([0, 1, 2]) if block.seq[0] >= 10 else block

    with Rtc3dServer(source, speed=5) as srv:
        with open_device(srv.url) as dev:
            got = []
            while dev.stats.frames_rejected < 5:
                b = dev.read(timeout=2.0)
                if b is not None:
                    got.append(b)
    assert sum(len(b) for b in got) == 10 and all(b.n_channels == 4 for b in got)


def test_without_reconnect_a_disconnect_is_reported():
    with Rtc3dServer(Ramp(), faults=Rtc3dFaults(disconnect_after=5), speed=5) as srv:
        with open_device(srv.url, reconnect=0) as dev:
            with pytest.raises(DeviceDisconnectedError, match="closed the connection"):
                for _ in range(100):
                    dev.read(timeout=2.0)
            assert dev.stats.frames == 5  # every frame sent before the close was delivered


def test_device_reconnects_and_records_the_gap():
    # The server closes every 15 frames and stays away 0.1 s; its counter runs on.
    faults = Rtc3dFaults(disconnect_after=15, outage_s=0.1)
    with Rtc3dServer(Ramp(), rate_hz=100, faults=faults, speed=2) as srv:
        with open_device(srv.url) as dev:
            blocks = []
            while dev.stats.reconnects < 2:
                b = dev.read(timeout=2.0)
                assert b is not None, "no frames after a reconnect"
                blocks.append(b)
            blocks.append(_read_frames(dev, 5)[0])
        st = dev.stats
    fb = FrameBlock.concat(blocks)
    assert srv.connections >= 3 and st.gaps >= 2
    # x is the server's frame index, seq = x + the frame numbers that passed unsent
    unsent = fb.seq - fb.positions[:, 0, 0].astype(np.int64)
    assert st.frames_lost == unsent[-1] - unsent[0] > 0.1 * 100 * 2
    assert st.frames == len(fb) and st.frames + st.frames_lost == fb.seq[-1] - fb.seq[0] + 1
    gap_at = np.flatnonzero(fb.flags & FrameFlag.GAP_BEFORE)
    assert np.array_equal(gap_at, fb.gaps())


def test_a_wave_that_goes_silent_mid_stream_times_out():
    ramp, release = Ramp(), threading.Event()

    def source(n: int) -> FrameBlock:
        if ramp.i >= 10:
            release.wait(10)  # the server hangs with the connection open
        return ramp(n)

    with Rtc3dServer(source, speed=5) as srv:
        try:
            with open_device(srv.url, reconnect=0, stall_timeout=0.3) as dev:
                _read_frames(dev, 9)
                with pytest.raises(DeviceTimeoutError, match="no data for 0.3 s"):
                    for _ in range(50):
                        dev.read(timeout=0.1)
        finally:
            release.set()


def _silent_server(reply: bytes = b""):
    """Accepts one connection, optionally sends ``reply``, then says nothing."""
    listener = socket.create_server(("127.0.0.1", 0))
    conns = []

    def serve() -> None:
        conn, _ = listener.accept()
        conns.append(conn)
        conn.recv(100)
        if reply:
            conn.sendall(reply)

    threading.Thread(target=serve, daemon=True).start()
    return listener, conns


def test_silent_server_times_out():
    listener, conns = _silent_server()
    with listener, pytest.raises(DeviceTimeoutError, match="Version 1.0"):
        open_device(f"ndiwave://127.0.0.1:{listener.getsockname()[1]}?timeout=0.3")
    for c in conns:
        c.close()


def test_error_answer_is_reported():
    listener, conns = _silent_server(encode_command("Error-not ready", PacketType.ERROR))
    with listener, pytest.raises(DeviceError, match="not ready"):
        open_device(f"ndiwave://127.0.0.1:{listener.getsockname()[1]}?timeout=2")
    for c in conns:
        c.close()


def test_bad_urls():
    with pytest.raises(UsageError, match="no host"):
        open_device("ndiwave://")
    with pytest.raises(UsageError, match="frequency"):
        open_device("ndiwave://127.0.0.1?frequency=-5")
    with pytest.raises(DeviceError, match="cannot connect"):
        with socket.create_server(("127.0.0.1", 0)) as s:
            port = s.getsockname()[1]
        open_device(f"ndiwave://127.0.0.1:{port}?timeout=0.5")


# --- the TSV export -----------------------------------------------------------------
def test_wave_tsv_export(data_dir):
    rec = read_wave_tsv(data_dir / WAVE / "Example3.tsv")
    fb = rec.frames
    assert len(fb) == 101 and rec.rate_hz == 100 and rec.layout.n_channels == 15
    assert rec.layout.names[:3] == ["S1", "S3", "S4"]
    assert fb.seq[0] == 7 and fb.device_time_ns[0] == 19_300_000
    # MeasId jumps 105 → 107 in the last row: the reader puts a NaN frame at 106
    assert list(fb.gaps()) == [] and np.isnan(fb.positions[99]).all() and fb.flags[100] == 4
    np.testing.assert_allclose(fb.positions[0, 0], [45.170494, 68.635109, -169.453570], rtol=1e-6)
    meta = rec.metadata["ndi_wave"]
    np.testing.assert_allclose(meta["quaternions"][0, 0], [0.343153, -0.824749, -0.230190, 0.386067],
                               rtol=1e-6)
    assert meta["wav_id"][0] == 425
    # status 119 and status 55 with empty cells (Sensor 6) are both "not tracked"
    tracked = fb.valid()
    assert (tracked.sum(axis=0) == [100, 0, 0, 0, 0, 0, 0, 100, 100, 100, 0, 0, 100, 100, 100]).all()
    assert np.isnan(meta["quaternions"][:, 1]).all()
    np.testing.assert_allclose(fb.angles[0, 0], quaternion_to_angles(meta["quaternions"][0, 0]))


def test_wave_tsv_errors_name_file_and_line(tmp_path, data_dir):
    lines = (data_dir / WAVE / "Example3.tsv").read_text().split("\n")
    bad = tmp_path / "bad.tsv"
    cells = lines[3].split("\t")
    cells[5] = "12,5"
    bad.write_text("\n".join(lines[:3] + ["\t".join(cells)] + lines[4:]))
    with pytest.raises(FormatError, match=r"line 4, column 6 \(Sensor 1 X\[mm\]\): .12,5.") as e:
        read_wave_tsv(bad)
    assert e.value.path == str(bad)
    assert e.value.offset == sum(len(x) + 1 for x in lines[:3])
    short = tmp_path / "short.tsv"
    short.write_text("\n".join(lines[:2] + ["1\t2\t3"]))
    with pytest.raises(FormatError, match="line 3: 3 cells"):
        read_wave_tsv(short)
    other = tmp_path / "other.tsv"
    other.write_text("time\tx\ty\n1\t2\t3\n")
    with pytest.raises(FormatError, match="not an NDI Wave TSV export"):
        read_wave_tsv(other)


def test_wave_tsv_round_trip_of_the_real_export(tmp_path, data_dir):
    rec = read_wave_tsv(data_dir / WAVE / "Example3.tsv")
    write_wave_tsv(tmp_path / "again.tsv", rec)
    back = read_wave_tsv(tmp_path / "again.tsv")
    assert back.layout.names == rec.layout.names and back.rate_hz == rec.rate_hz
    np.testing.assert_array_equal(back.frames.seq, rec.frames.seq)
    np.testing.assert_array_equal(back.frames.positions, rec.frames.positions)
    np.testing.assert_array_equal(back.metadata["ndi_wave"]["quaternions"],
                                  rec.metadata["ndi_wave"]["quaternions"])
    np.testing.assert_array_equal(back.metadata["ndi_wave"]["wav_id"], rec.metadata["ndi_wave"]["wav_id"])


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 30), st.integers(1, 5), st.integers(0, 2**32 - 1))
def test_wave_tsv_round_trip(tmp_path_factory, n, ch, seed):
    rng = np.random.default_rng(seed)
    seq = 7 + np.cumsum(rng.integers(1, 3, n))
    pos = np.round(rng.uniform(-300, 300, (n, ch, 3)), 3).astype(np.float32)
    pos[rng.random((n, ch)) < 0.2] = np.nan
    q = rng.normal(size=(n, ch, 4))
    q /= np.linalg.norm(q, axis=2, keepdims=True)
    fb = FrameBlock(seq, seq * 10_000_000, np.zeros(n, np.int64), pos,
                    quaternion_to_angles(q), np.zeros((n, ch)), np.zeros(n, np.uint16))
    from emacap.model import Recording, SensorLayout

    rec = Recording(SensorLayout.generic(ch), fb, 100.0,
                    metadata={"ndi_wave": {"quaternions": q.astype(np.float32)}})
    path = tmp_path_factory.mktemp("tsv") / "t.tsv"
    write_wave_tsv(path, rec)
    back = read_wave_tsv(path)
    assert back.layout.names == [f"S{i + 1}" for i in range(ch)]
    at = seq - seq[0]  # the reader fills skipped MeasIds with NaN frames
    np.testing.assert_array_equal(back.frames.seq, np.arange(seq[0], seq[-1] + 1))
    np.testing.assert_array_equal(back.frames.device_time_ns[at], seq * 10_000_000)
    np.testing.assert_allclose(back.frames.positions[at], pos, atol=1e-4)
    tracked = ~np.isnan(pos[:, :, 0])
    np.testing.assert_allclose(back.metadata["ndi_wave"]["quaternions"][at][tracked], q[tracked],
                               atol=1e-6)
    assert np.isnan(back.metadata["ndi_wave"]["quaternions"][at][~tracked]).all()
    if n > 1:
        assert back.rate_hz == 100


def test_a_wave_that_does_not_come_back_gives_up_after_reconnect_timeout():
    srv = Rtc3dServer(Ramp(), faults=Rtc3dFaults(disconnect_after=5), speed=5).start()
    try:
        dev = open_device(srv.url, reconnect_timeout=0.3)
        _read_frames(dev, 5)
    finally:
        srv.stop()  # the listener closes: every reconnect attempt is refused
    with pytest.raises(DeviceDisconnectedError, match="not back after 0.3 s"):
        for _ in range(100):
            dev.read(timeout=0.1)
    dev.close()
