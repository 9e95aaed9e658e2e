"""One back-to-back conformance suite for every EMA1 transport (after python-can's
back2back_test): the same tests run over sim://, a real pty, loopback TCP and pyusb
with the simulated backend — and over real hardware when EMACAP_TEST_DEVICE names a
device URL. Transport-specific behaviour (reconnect, silence, scripted exchanges)
follows below the suite.
"""

from __future__ import annotations

import os
import socket
import threading
import time

import numpy as np
import pytest

from emacap.devices import open_device
from emacap.errors import (
    DeviceDisconnectedError,
    DeviceError,
    DeviceNotAvailableError,
    DeviceTimeoutError,
    UsageError,
)
from emacap.model import FrameBlock, FrameFlag
from emacap.protocols.ema1 import encode_frames, encode_message
from emacap.simulators.config import FaultConfig, SimConfig
from emacap.simulators.servers import PtyServer, TcpServer, UsbServer


class RampSimulator:
    """Frames whose every value is the frame's seq: what arrives can be checked exactly."""

    def __init__(self, config: SimConfig) -> None:
        self.config = config
        self.layout = config.layout
        self.rate_hz = config.rate_hz
        self._k = 0

    def next_frames(self, n: int) -> FrameBlock:
        k = np.arange(self._k, self._k + n)
        data = np.broadcast_to(k[:, None, None], (n, self.layout.n_channels, 7))
        block = FrameBlock.from_pos_array(data.astype(np.float32), self.rate_hz, self._k)
        block.flags[k % round(self.rate_hz) == 0] = FrameFlag.SYNC
        self._k += n
        return block


def ramp(seed: int = 1, **faults) -> RampSimulator:
    return RampSimulator(SimConfig(seed=seed, faults=FaultConfig(**faults)))


def check_ramp(block: FrameBlock) -> None:
    """Each frame carries its own seq in every value (see RampSimulator)."""
    want = np.broadcast_to(block.seq[:, None, None].astype(np.float32), block.to_pos_array().shape)
    assert np.array_equal(block.to_pos_array(), want)


# --- the conformance suite ----------------------------------------------------------
def _sim_factory():
    try:
        from emacap.simulators import EmaSimulator  # noqa: F401
    except ImportError:
        pytest.skip("emacap.simulators.EmaSimulator is not available yet")
    return None, "sim://?seed=3&rate=250", {}


def _server_factory(cls, **kw):
    def make():
        server = cls(ramp(), **kw).start()
        opts = {"backend": server.backend} if isinstance(server, UsbServer) else {}
        return server, server.url, opts

    return make


def _env_factory():
    url = os.environ.get("EMACAP_TEST_DEVICE")
    if not url:
        pytest.skip("set EMACAP_TEST_DEVICE=URL to run the suite on real hardware")
    return None, url, {}


TRANSPORTS = {
    "sim": _sim_factory,
    "pty": _server_factory(PtyServer),
    "tcp": _server_factory(TcpServer, port=0),
    "usb": _server_factory(UsbServer),
    "env": _env_factory,
}


@pytest.fixture(params=sorted(TRANSPORTS))
def endpoint(request):
    server, url, opts = TRANSPORTS[request.param]()
    yield url, opts, server
    if server is not None:
        server.stop()


def read_frames(dev, n: int, timeout: float = 5.0) -> FrameBlock:
    blocks, got = [], 0
    deadline = time.monotonic() + timeout
    while got < n:
        assert time.monotonic() < deadline, f"only {got} of {n} frames within {timeout} s"
        b = dev.read(timeout=0.5)
        if b is not None:
            blocks.append(b)
            got += len(b)
    return FrameBlock.concat(blocks)


def test_conformance_info(endpoint):
    url, opts, _ = endpoint
    with open_device(url, **opts) as dev:
        info = dev.info
        assert 1 <= info.n_channels <= 64 and info.rate_hz > 0
        assert len(info.sensor_names) == info.n_channels
        assert info.url == url


def test_conformance_frames_are_contiguous_and_stamped(endpoint):
    url, opts, server = endpoint
    t0 = time.monotonic_ns()  # frames may arrive with START's answer, inside open_device
    with open_device(url, **opts) as dev:
        fb = read_frames(dev, 60)
        assert fb.n_channels == dev.info.n_channels
        assert np.array_equal(np.diff(fb.seq), np.ones(len(fb) - 1))
        assert (np.diff(fb.device_time_ns) > 0).all()
        assert (fb.host_time_ns >= t0).all() and (np.diff(fb.host_time_ns) >= 0).all()
        assert not (fb.flags & FrameFlag.GAP_BEFORE).any()
        assert dev.stats.frames == len(fb) and dev.stats.gaps == 0
        assert dev.stats.crc_errors == dev.stats.bytes_skipped == 0
        if server is not None:
            check_ramp(fb)


def test_conformance_iteration_and_close(endpoint):
    url, opts, _ = endpoint
    dev = open_device(url, **opts)
    n = 0
    for block in dev:
        n += len(block)
        if n >= 10:
            dev.close()
    assert n >= 10 and not dev.is_open
    with pytest.raises(DeviceError, match="not open"):
        dev.read(0.1)


def test_conformance_reopen_continues_the_device_counter(endpoint):
    url, opts, _ = endpoint
    with open_device(url, **opts) as dev:
        first = read_frames(dev, 5)
    with open_device(url, **opts) as dev:
        again = read_frames(dev, 5)
    assert again.seq[0] > first.seq[-1] or url.startswith("sim://")


def test_conformance_read_times_out_with_none_when_timeout_is_short(endpoint):
    url, opts, _ = endpoint
    with open_device(url, **opts) as dev:
        read_frames(dev, 1)
        results: list = []
        reader = threading.Thread(target=lambda: results.extend(dev.read(timeout=0.0)
                                                                for _ in range(3)))
        reader.start()
        reader.join(30.0)  # a deadline for a hang, not a speed limit
        assert not reader.is_alive() and len(results) == 3
        assert all(r is None or isinstance(r, FrameBlock) for r in results)


# --- reconnect ----------------------------------------------------------------------
def _read_for(dev, seconds: float) -> FrameBlock:
    blocks = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        b = dev.read(timeout=0.1)
        if b is not None:
            blocks.append(b)
    return FrameBlock.concat(blocks)


@pytest.mark.parametrize("cls", [TcpServer, UsbServer, PtyServer])
def test_disconnect_reconnects_and_counts_the_gap(cls, tmp_path):
    # The pty is unplugged for real: closed, then back under the same by-id style link.
    kw = {TcpServer: {"port": 0}, UsbServer: {}, PtyServer: {"link": tmp_path / "ttyEMA"}}[cls]
    with cls(ramp(disconnect_every_s=0.4), **kw) as server:
        opts = {"backend": server.backend} if cls is UsbServer else {}
        with open_device(server.url, **opts) as dev:
            fb = _read_for(dev, 1.5)
    st = dev.stats
    assert st.reconnects >= 1 and server.stats.drops >= 1
    assert st.gaps >= 1 and st.frames_lost > 0
    gap_at = np.flatnonzero(fb.flags & FrameFlag.GAP_BEFORE)
    assert np.array_equal(gap_at, fb.gaps())
    # Nothing papered over: received + lost covers the whole seq range.
    assert st.frames + st.frames_lost == fb.seq[-1] - fb.seq[0] + 1
    check_ramp(fb)


def test_without_reconnect_a_drop_raises():
    with TcpServer(ramp(disconnect_every_s=0.2), port=0) as server:
        with open_device(server.url + "?reconnect=0") as dev:
            with pytest.raises(DeviceDisconnectedError, match="connection lost"):
                _read_for(dev, 3.0)


def test_vanished_pty_gives_up_after_reconnect_timeout(tmp_path):
    # Through a link, so that a reused /dev/pts number can never be reopened by mistake.
    server = PtyServer(ramp(), link=tmp_path / "ttyEMA").start()
    dev = open_device(server.url + "?reconnect_timeout=0.3")
    read_frames(dev, 5)
    server.stop()
    with pytest.raises(DeviceDisconnectedError, match="not back after 0.3 s"):
        _read_for(dev, 5.0)
    dev.close()


# --- silence, scripted exchanges --------------------------------------------------
class ScriptedPeer:
    """A one-connection TCP device that follows a script of (expected bytes, reply bytes).

    After the script it sends ``tail`` once (``tail_after_s`` later) and then stays
    silent. :meth:`finish` fails if a step was left unused or the host sent
    something unexpected.
    """

    def __init__(self, script, tail=b"", tail_after_s=0.0):
        self.script = list(script)
        self.tail = tail
        self.tail_after_s = tail_after_s
        self.errors: list[str] = []
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.url = f"tcp://127.0.0.1:{self.listener.getsockname()[1]}"
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        conn, _ = self.listener.accept()
        conn.settimeout(5)
        with conn:
            for expect, reply in self.script:
                got = b""
                while len(got) < len(expect):
                    chunk = conn.recv(len(expect) - len(got))
                    if not chunk:
                        self.errors.append(f"host closed before sending {expect!r}")
                        return
                    got += chunk
                if got != expect:
                    self.errors.append(f"expected {expect!r}, got {got!r}")
                    return
                conn.sendall(reply)
            self.script = []
            if self.tail:  # the host may have closed already after the last step
                time.sleep(self.tail_after_s)
                conn.sendall(self.tail)
            self.done.set()
            try:
                while conn.recv(100):
                    pass
            except OSError:
                pass

    def finish(self):
        self.thread.join(5)
        self.listener.close()
        assert not self.errors, self.errors
        assert not self.script, f"unused script steps: {self.script}"


INFO = {"type": "info", "model": "scripted", "serial": "S1", "n_channels": 2, "rate_hz": 250.0,
        "sensor_names": ["TT", "UL"], "protocol": "EMA1"}


def test_scripted_exchange_info_start_frames_stop():
    frames = ramp().next_frames(3).select_channels([0, 1])
    event = {"type": "event", "what": "footswitch"}
    peer = ScriptedPeer([
        (b"INFO\n", encode_message(INFO)),
        (b"START\n", encode_message({"type": "ok", "cmd": "START"}) + encode_frames(frames)
         + encode_message(event)),
        (b"STOP\n", encode_message({"type": "ok", "cmd": "STOP"})),
    ])
    with open_device(peer.url, timeout=2) as dev:
        assert dev.info.model == "scripted" and dev.info.sensor_names == ["TT", "UL"]
        fb = read_frames(dev, 3)
        assert list(fb.seq) == [0, 1, 2]
        dev.read(0.05)
        assert list(dev.events) == [event]
    peer.finish()
    assert dev.stats.messages == 3


def test_device_that_never_answers_times_out():
    peer = ScriptedPeer([(b"INFO\n", b"")])
    with pytest.raises(DeviceTimeoutError, match="no answer from the device"):
        open_device(peer.url, timeout=0.3)  # a hang would fail the whole run, not this line
    peer.finish()


def test_device_that_goes_silent_raises_timeout_not_hang():
    frames = ramp().next_frames(2).select_channels([0, 1])
    peer = ScriptedPeer([
        (b"INFO\n", encode_message(INFO)),
        (b"START\n", encode_message({"type": "ok", "cmd": "START"})),
    ], tail=encode_frames(frames))
    with open_device(peer.url, timeout=1, stall_timeout=0.3, reconnect=False) as dev:
        assert len(read_frames(dev, 2)) == 2
        assert dev.read(timeout=0.1) is None
        with pytest.raises(DeviceTimeoutError, match="no data for 0.3 s"):
            _read_for(dev, 3.0)
    peer.finish()


def test_bad_info_is_a_format_error():
    from emacap.errors import FormatError

    peer = ScriptedPeer([(b"INFO\n", encode_message({**INFO, "n_channels": 60000}))])
    with pytest.raises(FormatError, match="bad info message"):
        open_device(peer.url, timeout=1)
    peer.finish()


def test_frames_of_the_wrong_channel_count_are_rejected():
    frames = ramp().next_frames(4)  # 16 channels, but the device said 2
    peer = ScriptedPeer([
        (b"INFO\n", encode_message(INFO)),
        (b"START\n", encode_message({"type": "ok", "cmd": "START"}) + encode_frames(frames)
         + encode_frames(frames.select_channels([0, 1]))),
    ])
    with open_device(peer.url, timeout=1) as dev:
        fb = read_frames(dev, 4)
        assert fb.n_channels == 2 and dev.stats.frames_rejected == 4
    peer.finish()


# --- URLs and options -----------------------------------------------------------------
def test_usb_serial_number_selection():
    with UsbServer(ramp(seed=7)) as server:
        ok = open_device(server.url + "?serial=SIM-0007", backend=server.backend)
        assert ok.info.serial == "SIM-0007"
        ok.close()
        with pytest.raises(DeviceNotAvailableError, match="with serial 'NOPE'"):
            open_device(server.url + "?serial=NOPE", backend=server.backend)
        with pytest.raises(DeviceNotAvailableError, match="no USB device 1209:0002"):
            open_device("usb://1209:0002", backend=server.backend)


def test_tcp_nobody_listening_is_not_available():
    s = socket.create_server(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with pytest.raises(DeviceNotAvailableError, match="cannot connect"):
        open_device(f"tcp://127.0.0.1:{port}")


def test_pyserial_loop_url_handshake_times_out_cleanly():
    # loop:// echoes the host's own commands; they are not EMA1 records.
    with pytest.raises(DeviceTimeoutError, match="no answer"):
        open_device("loop://?timeout=0.2")


def test_headless_stream_over_socket_url_takes_info_from_frames():
    # A device that streams unprompted (handshake=0), through pyserial's socket:// URL.
    frames = ramp().next_frames(5).select_channels([0, 1, 2])
    # pyserial's socket:// discards what arrived before its open() finished: a real
    # device streams on, this peer sends once, so it waits until the port is open
    peer = ScriptedPeer([], tail=encode_frames(frames), tail_after_s=0.3)
    port = peer.url.rsplit(":", 1)[1]
    with open_device(f"socket://127.0.0.1:{port}?handshake=0&rate=250") as dev:
        assert dev.info.n_channels == 3 and dev.info.rate_hz == 250
        fb = read_frames(dev, 5)
        check_ramp(fb)
    peer.finish()


def test_sim_as_fast_as_possible_and_finite():
    with open_device("sim://?seed=2&realtime=0&frames=130&block=50") as dev:
        blocks = list(dev)
        assert dev.ended
    assert [len(b) for b in blocks] == [50, 50, 30]
    assert dev.info.sensor_names[:2] == ["TD", "TB"] and dev.info.serial == "SIM-0002"


def test_sim_is_paced_in_real_time():
    t = time.monotonic()  # before the open: frames made while a loaded machine opens count
    with open_device("sim://?rate=200") as dev:
        fb = read_frames(dev, 40)
        elapsed = time.monotonic() - t
    # 40 frames at 200 Hz need ~0.2 s; pacing means they cannot come much sooner (a lower
    # bound: load only makes it later).
    assert elapsed >= 0.15 and len(fb) >= 40


def test_sim_bad_options_name_the_url():
    with pytest.raises(UsageError, match=r"sim://\?rate=50: rate_hz: 50.0 is not a number"):
        open_device("sim://?rate=50")
    with pytest.raises(UsageError, match=r"sim://\?layout=nosuch: no built-in layout"):
        open_device("sim://?layout=nosuch")
