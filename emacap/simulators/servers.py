"""The simulator as an ``EMA1`` device on a TCP socket, a pseudo-terminal or USB.

A server paces a simulator in real time: frame ``k`` is produced at
``start + (k + 1) / rate_hz`` whether or not a host is listening, so a host that
disconnects and comes back sees the frames it missed as a seq gap, as with a real
device whose counter keeps running. It answers ``INFO``, ``START`` and ``STOP``
(``docs/protocol.md``) and streams only between ``START`` and ``STOP``.

Byte faults come from ``simulator.config.faults``: ``corrupt_byte_rate`` flips,
inserts or deletes bytes on the wire; ``disconnect_every_s`` drops the
connection that often (TCP: the socket is closed; USB: the device detaches for
a moment; a pty cannot be unplugged, so there it stops sending for a moment).

Use :func:`serve` from the command line (``emacap simulate --serve URL``; it
also serves a simulated NDI Wave on ``ndiwave://HOST:PORT``, see
:func:`wave_server`, and a simulated Carstens cs5recorder on ``cs5://HOST:PORT``,
see :mod:`emacap.simulators.cs5_server`), or a server class from code::

    with TcpServer(simulator, port=0) as server:
        dev = open_device(server.url)
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import socket
import sys
import threading
import time
import tty
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from ..errors import UsageError
from ..model import FrameBlock, SensorLayout
from ..protocols.ema1 import TCP_PORT, CommandReader, encode_frames, encode_message

if TYPE_CHECKING:
    from .cs5_server import Cs5Server
    from .rtc3d_server import Rtc3dServer

__all__ = ["Ema1Responder", "Ema1Server", "TcpServer", "PtyServer", "UsbServer", "serve"]

log = logging.getLogger(__name__)

_OUTAGE_S = 0.3  # how long a dropped link stays down
_MAX_TICK_S = 0.004
_AHEAD_S = 1.0  # keep at least this much rendered ahead of time


class Simulator(Protocol):
    """What a server needs from :class:`emacap.simulators.EmaSimulator`."""

    layout: SensorLayout
    rate_hz: float
    config: Any

    def next_frames(self, n: int) -> FrameBlock: ...


@dataclass
class ServerStats:
    """What a server has done: connections, frames and bytes sent, bytes dropped."""

    connections: int = 0
    drops: int = 0
    frames_made: int = 0
    frames_sent: int = 0
    bytes_sent: int = 0
    bytes_dropped: int = 0
    commands: int = 0


class Ema1Responder:
    """The device side of ``EMA1`` over any link: commands in, frames and messages out.

    Transport independent: :meth:`handle` turns host bytes into answers;
    :meth:`due` produces the frames due by now (streamed or not) and returns
    their bytes if the host has sent ``START``.
    """

    def __init__(self, simulator: Simulator, model: str = "emacap-sim",
                 serial: str | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.sim = simulator
        self.model = model
        seed = getattr(getattr(simulator, "config", None), "seed", 0)
        self.serial = serial if serial is not None else f"SIM-{seed:04d}"
        self.streaming = False
        #: the device's clock, ns: the host's monotonic clock, or (in a test that plays
        #: the sync channel through a sound server) the audio clock, so that frames are
        #: due when their audio is, however the sound server keeps time under load
        self.clock_ns = clock_ns
        self.start_ns = clock_ns()
        self.made = 0
        self._commands = CommandReader()
        self._ahead = _RenderAhead(simulator, max(1, round(simulator.rate_hz * _AHEAD_S)))

    def info(self) -> dict[str, Any]:
        layout = self.sim.layout
        return {"type": "info", "model": self.model, "serial": self.serial,
                "n_channels": layout.n_channels, "rate_hz": float(self.sim.rate_hz),
                "sensor_names": layout.names, "protocol": "EMA1"}

    def handle(self, data: bytes) -> tuple[bytes, int]:
        """Answers to the command bytes ``data``, and how many commands they held."""
        out = []
        cmds = self._commands.feed(data)
        for cmd in cmds:
            name = cmd.upper()
            if name == "INFO":
                out.append(encode_message(self.info()))
            elif name in ("START", "STOP"):
                self.streaming = name == "START"
                out.append(encode_message({"type": "ok", "cmd": name}))
            else:
                out.append(encode_message({"type": "error", "cmd": cmd[:64],
                                           "message": "unknown command"}))
        return b"".join(out), len(cmds)

    def frame_due_ns(self, k: int) -> int:
        """Monotonic time at which frame ``k`` (counted from 0) is produced, ns."""
        return self.start_ns + round((k + 1) * 1e9 / self.sim.rate_hz)

    def next_due_s(self) -> float:
        """Seconds until the next frame is due (<= 0: due now)."""
        return (self.frame_due_ns(self.made) - self.clock_ns()) / 1e9

    def due(self) -> tuple[bytes, int]:
        """Bytes of the frames due by now (``b""`` unless streaming) and their count."""
        elapsed = self.clock_ns() - self.start_ns
        n = int(elapsed * self.sim.rate_hz // 1e9) - self.made
        if n <= 0:
            return b"", 0
        block = self._take(n)
        self.made += n
        if not self.streaming:
            return b"", 0
        return encode_frames(block), len(block)

    def prefetch(self) -> None:
        """Render frames ahead, so rendering happens between frames, not when one is due.

        Call right after sending (a no-op while :meth:`start_rendering` runs).
        """
        self._ahead.prefetch()

    def start_rendering(self) -> None:
        """Render ahead in a background thread from now on (servers do this).

        The simulator renders 1024 frames at a time, 10–30 ms of work; done in the
        serving thread it would hold up every frame due meanwhile.
        """
        self._ahead.start()

    def stop_rendering(self) -> None:
        self._ahead.stop()

    def _take(self, n: int) -> FrameBlock:
        return self._ahead.take(n)


class _RenderAhead:
    """Simulator frames rendered ahead of when they are due.

    Without :meth:`start`, :meth:`prefetch` and :meth:`take` render in the
    caller's thread. After it, a background thread keeps at least ``low``
    frames ready (more while a :meth:`take` waits for more), and :meth:`take`
    only waits if it fell behind.
    """

    def __init__(self, sim: Simulator, low: int) -> None:
        self._sim = sim
        self._low = low
        self._blocks: list[FrameBlock] = []
        self._n = 0
        self._want = 0  # frames a waiting take() needs
        self._cond = threading.Condition()
        self._thread: threading.Thread | None = None
        self._stopping = False

    def prefetch(self) -> None:
        if self._thread is None and self._n < self._low:
            self._add(self._sim.next_frames(self._low))

    def start(self) -> None:
        if self._thread is None:
            self._stopping = False
            self._thread = threading.Thread(target=self._run, name="sim-render", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        """End the background thread (from the thread that calls :meth:`take`)."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join()  # it finishes its render: only then may others render
            self._thread = None

    def _add(self, block: FrameBlock) -> None:
        with self._cond:
            self._blocks.append(block)
            self._n += len(block)
            self._cond.notify_all()

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(
                    lambda: self._stopping or self._n < max(self._low, self._want))
                if self._stopping:
                    return
                n = max(self._low, self._want - self._n)
            self._add(self._sim.next_frames(n))  # outside the lock: the slow part

    def take(self, n: int) -> FrameBlock:
        """The next ``n`` frames."""
        with self._cond:
            # the renderer only adds frames, so once there are n they stay
            self._want = n
            self._cond.notify_all()
            while self._n < n and self._thread is not None and self._thread.is_alive():
                self._cond.wait(0.05)  # woken by each block the renderer adds
            self._want = 0
            if self._n < n:  # no renderer (any more): render here
                self._blocks.append(self._sim.next_frames(n - self._n))
                self._n = n
            block = self._blocks[0] if len(self._blocks) == 1 else FrameBlock.concat(self._blocks)
            self._blocks = [block[n:]] if n < len(block) else []
            self._n = len(block) - n
            self._cond.notify_all()
        return block[:n]


class _Link(ABC):
    """One connection from the device to a host."""

    @abstractmethod
    def recv(self, timeout: float) -> bytes | None:
        """Host bytes within ``timeout`` s (``b""``: none); ``None``: the host went away."""

    @abstractmethod
    def send(self, data: bytes) -> int:
        """Send; returns bytes dropped (a full buffer). Raise OSError if the link died."""

    @abstractmethod
    def close(self) -> None: ...


class Ema1Server(ABC):
    """A simulated device serving ``EMA1`` in a background thread.

    ``start()``/``stop()`` or use as a context manager; :attr:`url` is what a
    host opens. Subclasses provide the links.
    """

    def __init__(self, simulator: Simulator, serial: str | None = None, *,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.responder = Ema1Responder(simulator, serial=serial, clock_ns=clock_ns)
        faults = getattr(getattr(simulator, "config", None), "faults", None)
        self.corrupt_rate = float(getattr(faults, "corrupt_byte_rate", 0.0) or 0.0)
        self.disconnect_every_s: float | None = getattr(faults, "disconnect_every_s", None)
        seed = getattr(getattr(simulator, "config", None), "seed", 0)
        self._corrupt = _corrupter(self.corrupt_rate, seed)
        self.stats = ServerStats()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    @abstractmethod
    def url(self) -> str:
        """The device URL a host opens (``emacap.devices.open_device``)."""

    @abstractmethod
    def _accept(self, timeout: float) -> _Link | None:
        """Wait for a host; ``None`` if none came within ``timeout`` s."""

    @abstractmethod
    def _bind(self) -> None:
        """Create the listening endpoint (before the thread starts)."""

    @abstractmethod
    def _unbind(self) -> None:
        """Release the listening endpoint."""

    def _outage(self) -> None:
        """A scheduled drop ended the link: stay away for a moment."""
        time.sleep(_OUTAGE_S)

    def start(self) -> Ema1Server:
        self._bind()
        self.responder.prefetch()  # the first render is the slowest: not on the clock
        self.responder.start_rendering()
        self.responder.start_ns = self.responder.clock_ns()
        self._thread = threading.Thread(target=self._run, name=type(self).__name__, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        self.responder.stop_rendering()
        self._unbind()

    def __enter__(self) -> Ema1Server:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        while not self._stop.is_set():
            self._tick_idle()
            link = self._accept(min(_MAX_TICK_S, max(0.0, self.responder.next_due_s())))
            if link is None:
                continue
            self.stats.connections += 1
            dropped = False
            try:
                dropped = self._serve(link)
            except OSError as e:
                log.info("%s: host went away (%s)", self.url, e)
            finally:
                link.close()
                self.responder.streaming = False
            if dropped:
                self._outage()

    def _tick_idle(self) -> None:
        """Keep the device clock running while no host is connected."""
        self.stats.frames_made += self.responder.due()[1]

    def _serve(self, link: _Link) -> bool:
        """Serve one host until it leaves (False) or a scheduled drop (True)."""
        r = self.responder
        since = time.monotonic()
        while not self._stop.is_set():
            data = link.recv(min(_MAX_TICK_S, max(0.0, r.next_due_s())))
            if data is None:
                return False
            if data:
                answer, n = r.handle(data)
                self.stats.commands += n
                self._send(link, answer)
            frames, n = r.due()
            self.stats.frames_made += n
            if frames:
                self.stats.frames_sent += n
                self._send(link, frames)
            r.prefetch()
            if self.disconnect_every_s and time.monotonic() - since >= self.disconnect_every_s:
                self.stats.drops += 1
                log.info("%s: dropping the connection (fault injection)", self.url)
                return True
        return False

    def _send(self, link: _Link, data: bytes) -> None:
        if not data:
            return
        data = self._corrupt(data)
        dropped = link.send(data)
        self.stats.bytes_sent += len(data) - dropped
        self.stats.bytes_dropped += dropped


def _corrupter(rate: float, seed: int) -> Callable[[bytes], bytes]:
    """The wire fault: ``emacap.simulators.faults.corrupt_bytes`` at ``rate`` per byte."""
    if rate <= 0:
        return lambda data: data
    from .faults import corrupt_bytes

    rng = np.random.default_rng([seed, 0xE3A1])
    return lambda data: corrupt_bytes(data, rate, rng)


# --- TCP ---------------------------------------------------------------------------
class _SocketLink(_Link):
    def __init__(self, sock: socket.socket) -> None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(1.0)  # a host that stops reading for 1 s is dropped
        self.sock = sock

    def recv(self, timeout: float) -> bytes | None:
        ready, _, _ = select.select([self.sock], [], [], timeout)
        if not ready:
            return b""
        try:
            data = self.sock.recv(4096)
        except OSError:
            return None
        return data or None

    def send(self, data: bytes) -> int:
        self.sock.sendall(data)
        return 0

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        self.sock.close()


class TcpServer(Ema1Server):
    """``EMA1`` on a TCP socket, one host at a time; ``port=0`` picks a free port."""

    def __init__(self, simulator: Simulator, host: str = "127.0.0.1", port: int = TCP_PORT,
                 serial: str | None = None, *,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        super().__init__(simulator, serial, clock_ns=clock_ns)
        self.host, self.port = host, port
        self._listener: socket.socket | None = None

    @property
    def url(self) -> str:
        return f"tcp://{self.host}:{self.port}"

    def _bind(self) -> None:
        s = socket.socket(socket.AF_INET6 if ":" in self.host else socket.AF_INET)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((self.host, self.port))
        except OSError as e:
            s.close()
            raise UsageError(f"--serve tcp://{self.host}:{self.port}: cannot listen: "
                             f"{e.strerror or e}") from None
        s.listen(1)
        self.port = s.getsockname()[1]
        self._listener = s

    def _unbind(self) -> None:
        if self._listener is not None:
            self._listener.close()
            self._listener = None

    def _accept(self, timeout: float) -> _Link | None:
        assert self._listener is not None
        ready, _, _ = select.select([self._listener], [], [], timeout)
        if not ready:
            return None
        conn, _ = self._listener.accept()
        return _SocketLink(conn)


# --- pseudo-terminal ---------------------------------------------------------------
class _PtyLink(_Link):
    def __init__(self, master: int) -> None:
        self.master = master

    def recv(self, timeout: float) -> bytes | None:
        ready, _, _ = select.select([self.master], [], [], timeout)
        if not ready:
            return b""
        try:
            return os.read(self.master, 4096)
        except BlockingIOError:
            return b""

    def send(self, data: bytes) -> int:
        # A UART overruns when nobody reads: drop what does not fit, never block.
        try:
            sent = os.write(self.master, data)
        except BlockingIOError:
            sent = 0
        return len(data) - sent

    def close(self) -> None:
        pass  # the pty lives as long as the server


class PtyServer(Ema1Server):
    """``EMA1`` on a real pseudo-terminal; :attr:`path` is the port a host opens.

    With ``link`` (a file path), the server also keeps a symlink there to the
    current pty, like the stable ``/dev/serial/by-id/...`` name of a USB-serial
    adapter. Then a ``disconnect_every_s`` fault really unplugs the line: the
    pty is closed (the host's reads fail), and after a moment a new one appears
    under the same link, so a host reopening the link reconnects. Without a link
    a pty cannot be unplugged, and the fault only makes the line go quiet.
    """

    def __init__(self, simulator: Simulator, serial: str | None = None,
                 link: str | os.PathLike[str] | None = None) -> None:
        super().__init__(simulator, serial)
        self.link = None if link is None else os.fspath(link)
        self._master = -1
        self._slave = -1
        self.path = ""
        self._link: _PtyLink | None = None

    @property
    def url(self) -> str:
        return f"serial://{self.link or self.path}"

    def _bind(self) -> None:
        self._plug()

    def _unbind(self) -> None:
        self._unplug()
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                os.remove(self.link)

    def _plug(self) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no newline translation: binary bytes pass as sent
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
        self._link = _PtyLink(self._master)
        if self.link is not None:
            tmp = f"{self.link}.new"
            try:
                with contextlib.suppress(FileNotFoundError):
                    os.remove(tmp)
                os.symlink(self.path, tmp)
                os.replace(tmp, self.link)  # atomic: the link always names some pty
            except OSError as e:
                self._unplug()
                raise UsageError(f"--serve pty://{self.link}: cannot make the link to "
                                 f"{self.path}: {e.strerror or e}") from None

    def _unplug(self) -> None:
        for fd in (self._master, self._slave):
            if fd >= 0:
                os.close(fd)
        self._master = self._slave = -1

    def _accept(self, timeout: float) -> _Link | None:
        return self._link  # the line is always there; the host may or may not be listening

    def _outage(self) -> None:
        if self.link is None:
            super()._outage()
            return
        self._unplug()
        super()._outage()
        self._plug()


# --- USB ---------------------------------------------------------------------------
class _UsbLink(_Link):
    def __init__(self, backend: Any) -> None:
        self.backend = backend

    def recv(self, timeout: float) -> bytes | None:
        if not self.backend.attached:
            return None
        return self.backend.device_recv(timeout)

    def send(self, data: bytes) -> int:
        before = self.backend.overrun_bytes
        self.backend.device_send(data)
        return int(self.backend.overrun_bytes - before)

    def close(self) -> None:
        pass


class UsbServer(Ema1Server):
    """``EMA1`` on a simulated USB device; pass :attr:`backend` to pyusb or ``open_device``."""

    def __init__(self, simulator: Simulator, vid: int | None = None, pid: int | None = None,
                 serial: str | None = None) -> None:
        super().__init__(simulator, serial)
        from ..protocols.ema1 import USB_PID, USB_VID
        from .usb_backend import SimUsbBackend

        self.backend = SimUsbBackend(vid or USB_VID, pid or USB_PID, serial=self.responder.serial)
        self._link = _UsbLink(self.backend)

    @property
    def url(self) -> str:
        return f"usb://{self.backend.vid:04x}:{self.backend.pid:04x}"

    def _bind(self) -> None:
        self.backend.attach()

    def _unbind(self) -> None:
        self.backend.detach()

    def _accept(self, timeout: float) -> _Link | None:
        if not self.backend.attached:
            self.backend.attach()
        return self._link

    def _outage(self) -> None:
        self.backend.detach()
        super()._outage()


# --- command line ------------------------------------------------------------------
def make_server(url: str, simulator: Simulator) -> Ema1Server | Rtc3dServer | Cs5Server:
    """The server for ``--serve URL``: ``tcp://HOST:PORT``, ``pty[://LINK]``,
    ``usb[://VID:PID]`` (all ``EMA1``) or ``ndiwave://HOST:PORT`` (a simulated
    NDI Wave, RTC3D; see :func:`wave_server`) or ``cs5://HOST:PORT`` (a simulated
    Carstens cs5recorder; see :func:`~emacap.simulators.cs5_server.server_from_url`).

    ``pty:///tmp/ttyEMA`` also keeps a symlink at ``/tmp/ttyEMA`` to the pty
    (see :class:`PtyServer`).
    """
    if url.startswith("ndiwave://"):
        return wave_server(url, simulator)
    if url.startswith("cs5://"):
        from .cs5_server import server_from_url

        return server_from_url(url, simulator)
    if url == "pty" or url.startswith("pty://"):
        return PtyServer(simulator, link=url[len("pty://"):] or None)
    if url == "usb" or url.startswith("usb://"):
        from ..devices.url import parse_vid_pid

        vid, pid = parse_vid_pid(url[len("usb://"):] if url.startswith("usb://") else "")
        return UsbServer(simulator, vid, pid)
    if url.startswith("tcp://"):
        from ..devices.url import parse_device_url

        u = parse_device_url(url)
        return TcpServer(simulator, u.host or "127.0.0.1", TCP_PORT if u.port is None else u.port)
    raise UsageError(f"--serve {url!r}: expected tcp://127.0.0.1:{TCP_PORT}, pty, pty://LINK, usb, "
                     "ndiwave://127.0.0.1:3030 or cs5://127.0.0.1:30303")


def wave_server(url: str, simulator: Simulator) -> Rtc3dServer:
    """A simulated NDI Wave real-time server streaming ``simulator`` on ``ndiwave://HOST:PORT``.

    The simulator's wire faults carry over: ``disconnect_every_s`` closes the
    connection that often (and refuses connections for 0.3 s), and
    ``corrupt_byte_rate`` corrupts the streamed data frames. The Wave's own
    quirks are URL options: ``legacy=1`` (the legacy layout with a size field 4
    short), ``garbage_every=N`` (garbage bytes before every N-th frame),
    ``counter_zero=1`` (frame number 0 in every frame, as ematoblender's server)
    and ``counter_restart_after=N`` (the frame counter restarts from 0 after N
    frames, once), e.g. ``ndiwave://127.0.0.1:3030?legacy=1&garbage_every=50``.
    """
    from ..devices.url import parse_device_url
    from ..protocols.rtc3d import DEFAULT_PORT
    from .rtc3d_server import Rtc3dFaults, Rtc3dServer

    u = parse_device_url(url)
    known = ("legacy", "garbage_every", "counter_zero", "counter_restart_after")
    unknown = sorted(set(u.query) - set(known))
    if unknown:
        raise UsageError(f"--serve {url}: unknown option {unknown[0]!r} "
                         f"(known: {', '.join(known)})")
    garbage_every = u.option("garbage_every", 0, int)
    restart_after = u.option("counter_restart_after", 0, int)
    for name, value in (("garbage_every", garbage_every), ("counter_restart_after", restart_after)):
        if value < 0:
            raise UsageError(f"--serve {url}: {name}={value} must be >= 0")
    config = getattr(simulator, "config", None)
    faults = getattr(config, "faults", None)
    every = getattr(faults, "disconnect_every_s", None)
    wave_faults = Rtc3dFaults(
        disconnect_after=max(1, round(every * simulator.rate_hz)) if every else 0,
        outage_s=_OUTAGE_S if every else 0.0,
        corrupt_byte_rate=float(getattr(faults, "corrupt_byte_rate", 0.0) or 0.0),
        seed=int(getattr(config, "seed", 0)),
        legacy_layout=u.option("legacy", False, bool),
        garbage_every=garbage_every,
        counter_zero=u.option("counter_zero", False, bool),
        counter_restart_after=restart_after,
    )
    return Rtc3dServer(simulator.next_frames, rate_hz=simulator.rate_hz,
                       sensor_names=simulator.layout.names, host=u.host or "127.0.0.1",
                       port=DEFAULT_PORT if u.port is None else u.port, faults=wave_faults)


def serve(url: str, simulator: Simulator, args: Any = None) -> int:
    """Serve ``simulator`` on ``url`` until Ctrl-C or SIGTERM (or ``args.seconds`` s); exit status.

    ``pty`` prints the path of the pseudo-terminal to open. A simulated USB
    device exists only inside this process, so ``usb`` also runs a pyusb host
    here and prints what it receives each second.
    """
    seconds = getattr(args, "seconds", None)
    server = make_server(url, simulator)
    with _sigterm_as_interrupt():
        _serve_until_stopped(server, simulator, seconds)
    return 0


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Any:
    """SIGTERM (``timeout``, ``kill``) ends serving like Ctrl-C: cleanly, with the summary."""
    import signal

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _serve_until_stopped(server: Ema1Server | Rtc3dServer | Cs5Server, simulator: Simulator,
                         seconds: float | None) -> None:
    protocol = "EMA1" if isinstance(server, Ema1Server) else getattr(
        server, "protocol", "RTC3D (simulated NDI Wave)")
    try:
        with server:
            print(f"serving {protocol} ({simulator.layout.n_channels} channels, "
                  f"{simulator.rate_hz:g} Hz) on {server.url}", flush=True)
            if isinstance(server, PtyServer):
                print(f"open {server.path}  (emacap capture --device {server.url} ...)",
                      flush=True)
            deadline = None if seconds is None else time.monotonic() + float(seconds)
            if isinstance(server, UsbServer):
                _usb_host(server, deadline)
            else:
                while deadline is None or time.monotonic() < deadline:
                    left = 0.1 if deadline is None else deadline - time.monotonic()
                    time.sleep(max(0.0, min(0.1, left)))
    except KeyboardInterrupt:
        pass  # Ctrl-C or SIGTERM, whenever it came: leaving the with block stopped the server
    if isinstance(server, Ema1Server):
        s = server.stats
        print(f"served {s.frames_sent} frames ({s.bytes_sent} bytes, {s.bytes_dropped} dropped) "
              f"over {s.connections} connection(s), {s.drops} dropped by fault injection",
              file=sys.stderr)
    else:
        print(f"served {server.frames_sent} frames over {server.connections} connection(s)",
              file=sys.stderr)


def _usb_host(server: UsbServer, deadline: float | None) -> None:
    from ..devices.usb import UsbDevice

    with UsbDevice(server.url, backend=server.backend) as dev:
        last = time.monotonic()
        try:
            while deadline is None or time.monotonic() < deadline:
                dev.read(timeout=0.1)
                if time.monotonic() - last >= 1.0:
                    last = time.monotonic()
                    print(f"host: {dev.stats.to_dict()}", flush=True)
        finally:  # what the host got in the end, however serving stopped
            print(f"host: {dev.stats.to_dict()}", flush=True)
