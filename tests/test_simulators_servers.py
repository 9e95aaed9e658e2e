"""The simulator serving EMA1: the responder's protocol, byte faults, serve() for the CLI."""

from __future__ import annotations

import socket
import time
from types import SimpleNamespace

import numpy as np
import pytest

from emacap.devices import open_device
from emacap.errors import UsageError
from emacap.model import FrameBlock
from emacap.protocols.ema1 import Ema1Decoder
from emacap.simulators import EmaSimulator, FaultConfig, SimConfig
from emacap.simulators.servers import (
    Ema1Responder,
    PtyServer,
    TcpServer,
    UsbServer,
    make_server,
    serve,
)


def sim(seed=5, **faults):
    return EmaSimulator(SimConfig(seed=seed, keep_truth=False, faults=FaultConfig(**faults)))


def read_for(dev, seconds: float, until=None, limit_s: float = 15.0) -> FrameBlock:
    """Every frame ``dev`` delivers within ``seconds`` (with ``until``: and after, until
    ``until(dev.stats)`` holds, for at most ``limit_s``)."""
    blocks = []
    start = time.monotonic()
    while True:
        now = time.monotonic() - start
        if now >= limit_s or (now >= seconds and (until is None or until(dev.stats))):
            break
        b = dev.read(0.2)
        if b is not None:
            blocks.append(b)
    return FrameBlock.concat(blocks)


def test_responder_answers_commands_and_streams_only_after_start():
    r = Ema1Responder(sim(), serial="X1")
    dec = Ema1Decoder()
    out, n = r.handle(b"INFO\nSTART")
    assert n == 1
    (info,) = dec.feed(out).messages
    assert info == {"type": "info", "model": "emacap-sim", "serial": "X1", "n_channels": 16,
                    "rate_hz": 250.0, "sensor_names": r.sim.layout.names, "protocol": "EMA1"}
    time.sleep(0.02)
    assert r.due() == (b"", 0) and r.made > 0  # the device clock runs while not streaming
    out, n = r.handle(b"\nbogus\n")
    assert n == 2
    assert dec.feed(out).messages == [
        {"type": "ok", "cmd": "START"},
        {"type": "error", "cmd": "bogus", "message": "unknown command"},
    ]
    time.sleep(0.02)
    data, k = r.due()
    got = dec.feed(data)
    assert k > 0 and got.n_frames == k
    out, _ = r.handle(b"STOP\n")
    assert dec.feed(out).messages == [{"type": "ok", "cmd": "STOP"}] and not r.streaming


def test_frames_over_tcp_equal_the_simulator_output():
    config = SimConfig(seed=9, keep_truth=False)
    with TcpServer(EmaSimulator(config), port=0) as server, open_device(server.url) as dev:
        blocks = []
        while sum(map(len, blocks)) < 100:
            b = dev.read(1.0)
            if b is not None:
                blocks.append(b)
    fb = FrameBlock.concat(blocks)
    ref = EmaSimulator(config).next_frames(int(fb.seq[-1]) + 1)
    idx = fb.seq - ref.seq[0]
    assert np.array_equal(fb.to_pos_array(), ref.to_pos_array()[idx], equal_nan=True)
    assert np.array_equal(fb.device_time_ns, ref.device_time_ns[idx])
    assert np.array_equal(fb.flags, ref.flags[idx])


@pytest.mark.parametrize("cls", [TcpServer, UsbServer])
def test_corrupted_wire_loses_frames_but_never_delivers_a_bad_one(cls):
    config = SimConfig(seed=4, keep_truth=False, faults=FaultConfig(corrupt_byte_rate=2e-4))
    kw = {"port": 0} if cls is TcpServer else {}
    with cls(EmaSimulator(config), **kw) as server:
        opts = {"backend": server.backend} if cls is UsbServer else {}
        with open_device(server.url, **opts) as dev:
            fb = read_for(dev, 1.5)
    ref = EmaSimulator(config).next_frames(int(fb.seq[-1]) + 1)
    assert np.array_equal(fb.to_pos_array(), ref.to_pos_array()[fb.seq], equal_nan=True)
    st = dev.stats
    assert st.crc_errors + st.bad_headers > 0 and st.bytes_skipped > 0
    assert st.gaps > 0 and st.frames + st.frames_lost == fb.seq[-1] - fb.seq[0] + 1


def test_make_server_parses_urls():
    s = sim()
    tcp = make_server("tcp://127.0.0.1:0", s)
    assert isinstance(tcp, TcpServer) and tcp.port == 0
    usb = make_server("usb://1209:00ff", s)
    assert usb.url == "usb://1209:00ff"
    pty = make_server("pty:///tmp/ttyEMA", s)
    assert isinstance(pty, PtyServer) and pty.url == "serial:///tmp/ttyEMA"
    wave = make_server("ndiwave://127.0.0.1:0", s)
    assert wave.url.startswith("ndiwave://127.0.0.1:") and wave.port > 0
    wave.stop()
    with pytest.raises(UsageError, match="expected tcp://127.0.0.1:7501, pty, pty://LINK, usb, ndiwave://127.0.0.1:3030 or cs5://"):
        make_server("udp://x", s)


def test_port_in_use_is_a_usage_error():
    taken = socket.create_server(("127.0.0.1", 0))
    port = taken.getsockname()[1]
    with pytest.raises(UsageError, match="cannot listen"):
        TcpServer(sim(), port=port).start()
    taken.close()


@pytest.mark.parametrize("url", ["tcp://127.0.0.1:0", "pty", "usb"])
def test_serve_runs_for_the_given_seconds(url, capsys):
    assert serve(url, sim(), SimpleNamespace(seconds=1.2)) == 0
    out, err = capsys.readouterr()
    assert "serving EMA1 (16 channels, 250 Hz) on" in out
    if url == "pty":
        assert "open /dev/pts/" in out
    if url == "usb":
        assert "host: {'frames':" in out  # the in-process pyusb host received frames
    assert "served" in err


def _recv_exactly(sock, n):
    out = b""
    while len(out) < n:
        chunk = sock.recv(n - len(out))
        assert chunk, "the server closed the connection"
        out += chunk
    return out


def _read_record(sock):
    """One EMA1 record read off the socket by the spec alone (docs/protocol.md)."""
    import json
    import struct
    import zlib

    magic = _recv_exactly(sock, 4)
    if magic == b"EMAJ":
        head = magic + _recv_exactly(sock, 2)
        (length,) = struct.unpack("<H", head[4:])
        body = _recv_exactly(sock, length)
        (crc,) = struct.unpack("<I", _recv_exactly(sock, 4))
        assert crc == zlib.crc32(head + body)
        return "json", json.loads(body.decode("utf-8"))
    assert magic == b"EMA1", magic
    head = magic + _recv_exactly(sock, 16)
    n, flags, seq, t_ns = struct.unpack("<HHIQ", head[4:])
    assert 1 <= n <= 64 and flags & ~0b11 == 0
    data = _recv_exactly(sock, 28 * n)
    (crc,) = struct.unpack("<I", _recv_exactly(sock, 4))
    assert crc == zlib.crc32(head + data)
    return "frame", (seq, t_ns, np.frombuffer(data, "<f4").reshape(n, 7))


def test_tcp_server_speaks_the_documented_protocol_to_a_raw_socket():
    # A host written from docs/protocol.md alone, without emacap's decoder.
    s = sim()
    with TcpServer(s, port=0) as server:
        sock = socket.create_connection((server.host, server.port), timeout=5)
        with sock:
            sock.sendall(b"INFO\n")
            kind, info = _read_record(sock)
            assert kind == "json" and info == {
                "type": "info", "model": "emacap-sim", "serial": "SIM-0005", "n_channels": 16,
                "rate_hz": 250.0, "sensor_names": s.layout.names, "protocol": "EMA1"}
            time.sleep(0.05)  # no frames before START: the next record is START's answer
            sock.sendall(b"START\n")
            assert _read_record(sock) == ("json", {"type": "ok", "cmd": "START"})
            frames = [_read_record(sock) for _ in range(20)]
            assert all(kind == "frame" for kind, _ in frames)
            seqs = [seq for _, (seq, _, _) in frames]
            assert seqs == list(range(seqs[0], seqs[0] + 20))
            times = np.array([t for _, (_, t, _) in frames])
            np.testing.assert_allclose(np.diff(times), 4e6, atol=1e3)  # 250 Hz device clock
            sock.sendall(b"STOP\n")
            while (rec := _read_record(sock))[0] == "frame":  # frames already in flight
                pass
            assert rec == ("json", {"type": "ok", "cmd": "STOP"})
            sock.settimeout(0.2)
            with pytest.raises(TimeoutError):  # nothing more after STOP
                sock.recv(1)


def test_serve_pty_link_in_a_missing_folder_is_one_line(tmp_path, capsys):
    from emacap.cli.main import main

    link = tmp_path / "no-such-dir" / "ttyEMA"
    rc = main(["simulate", "--serve", f"pty://{link}", "--seconds", "0.1"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert f"--serve pty://{link}: cannot make the link" in err


def test_simulated_wave_carries_the_wire_faults_over():
    wave = make_server("ndiwave://127.0.0.1:0", sim(corrupt_byte_rate=2e-4, disconnect_every_s=0.5))
    assert wave.faults.disconnect_after == 125 and wave.faults.outage_s > 0
    with wave, open_device(wave.url) as dev:
        # until a reconnect, a gap and a damaged frame were seen (1.5 s at an idle
        # machine's pace; under load the reconnect's back-off takes longer)
        fb = read_for(dev, 1.5, until=lambda st: st.reconnects >= 1 and st.gaps >= 1
                      and st.crc_errors + st.bytes_skipped > 0)  # fmt: skip
    st = dev.stats
    assert st.reconnects >= 1 and wave.connections >= 2
    assert st.crc_errors + st.bytes_skipped > 0  # damaged frames were found and dropped
    assert st.gaps >= 1 and st.frames + st.frames_lost == fb.seq[-1] - fb.seq[0] + 1


def test_render_ahead_thread_keeps_the_frame_order():
    from emacap.simulators.servers import _RenderAhead

    class Counter:  # frames whose x is their index, rendered in any chunking
        k = 0

        def next_frames(self, n):
            data = np.zeros((n, 2, 7), np.float32)
            data[:, :, 0] = np.arange(self.k, self.k + n)[:, None]
            self.k += n
            return FrameBlock.from_pos_array(data, first_seq=self.k - n)

    ahead = _RenderAhead(Counter(), low=50)
    ahead.start()
    got = [ahead.take(k) for k in (1, 7, 120, 3, 300)]  # 300 > low: rendered on demand
    ahead.stop()
    got.append(ahead.take(5))  # no renderer any more: rendered in the caller
    fb = FrameBlock.concat(got)
    assert [len(b) for b in got] == [1, 7, 120, 3, 300, 5]
    assert np.array_equal(fb.seq, np.arange(436))
    assert np.array_equal(fb.positions[:, 0, 0], np.arange(436, dtype=np.float32))


def test_sigterm_ends_serving_cleanly_with_the_summary():
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "emacap", "simulate", "--serve",
                             "tcp://127.0.0.1:0"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert "serving EMA1" in proc.stdout.readline()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0 and "served" in err and "Traceback" not in err
