"""A simulated Carstens cs5recorder real-time interface (``cs5://``, TCP port 30303).

It speaks :mod:`emacap.protocols.cs5`: a welcome reply on connect, then
``sprepare`` (answered ``rsPreparing`` ``prepare_polls`` times, then
``rsPrepared``; the payload also names the rate, ``SamplingFrequencyHz=250``,
unless ``announce_rate`` is off), ``sstart``/``sstop`` (the sweep number counts
up), ``data`` (one data struct) and ``exit``. Frames come from any frame source,
as for :mod:`emacap.simulators.rtc3d_server`: ``source(n)`` gives the next
``n`` frames (the software articulograph's ``next_frames``).

Pacing: with ``realtime`` (the default, and ``emacap simulate --serve``) frame
``k`` is the current one from ``k / (rate_hz * speed)`` s after the start, and
``data`` answers the current frame, so a client polling too slowly sees gaps and
one polling fast sees repeats, as from a recorder. Without it every ``data``
answers the next frame, ``repeat`` times each (repeats and gaps on demand).

``SensIsRef`` holds the ``references`` (the simulator layout's reference
channels), ``posOK``/``ampOK`` the channels with finite positions; ``head`` is
the positions mapped into the head frame by ``head`` (from the simulator: its
rest pose, inverted; angles are copied unchanged), else a copy of ``pos``.
``cnt`` is the frame's seq (a running counter), or ``Cs5Faults.constant_cnt``.
Faults: :class:`Cs5Faults`.
"""

from __future__ import annotations

import logging
import socket
import socketserver
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import UsageError
from ..model import FrameBlock
from ..protocols.cs5 import DEFAULT_PORT, STRUCT_CHANNELS, block_to_structs, encode_reply

__all__ = ["Cs5Faults", "Cs5Server", "server_from_url"]

log = logging.getLogger(__name__)

FrameSource = Callable[[int], FrameBlock]
#: ``head(block) -> (n, ch, 7)``: the recorder's head-corrected copy of a block.
HeadCopy = Callable[[FrameBlock], np.ndarray]


@dataclass(frozen=True)
class Cs5Faults:
    """Faults the simulated recorder injects.

    Attributes
    ----------
    stall_after:
        After this many ``data`` answers (all connections), answer nothing more
        on that connection (it stays open) for ``stall_s`` s; once.
    disconnect_after:
        Close a connection after this many ``data`` answers on it (0 = never).
    disconnect_after_s:
        Close a connection this many seconds after it opened (0 = never).
    outage_s:
        After either close, refuse connections for this many seconds.
    text_every:
        Every this many ``data`` answers, a text reply ``500 no data`` instead of a struct.
    short_every:
        Every this many ``data`` answers, a struct ``short_by`` bytes short.
    false_ok:
        The welcome is ``200-Welcome…`` then ``500 recorder busy``: a 500.
    constant_cnt:
        Send this constant as ``cnt`` instead of a running counter.
    skip_every:
        Without ``realtime``: every this many frames, one is never served (a gap).
    """

    stall_after: int = 0
    stall_s: float = 30.0
    disconnect_after: int = 0
    disconnect_after_s: float = 0.0
    outage_s: float = 0.0
    text_every: int = 0
    short_every: int = 0
    short_by: int = 100
    false_ok: bool = False
    constant_cnt: int | None = None
    skip_every: int = 0


def rest_pose_head(rotation: np.ndarray, translation: np.ndarray) -> HeadCopy:
    """A head copy mapping device positions by the inverse of a head pose (``p_dev = R p + t``)."""
    rot = np.asarray(rotation, np.float64)
    trans = np.asarray(translation, np.float64)

    def head(block: FrameBlock) -> np.ndarray:
        out = block.to_pos_array()
        out[:, :, :3] = (block.positions.astype(np.float64) - trans) @ rot
        return out

    return head


class _Handler(socketserver.BaseRequestHandler):
    server: _TcpServer

    def handle(self) -> None:
        self.server.owner._session(self.request)


class _TcpServer(socketserver.ThreadingTCPServer):
    daemon_threads = True
    allow_reuse_address = True
    owner: Cs5Server

    def verify_request(self, request: Any, client_address: Any) -> bool:
        return self.owner._accepting()


class Cs5Server:
    """A cs5recorder real-time interface on ``host:port`` (port 0 picks a free one).

    Parameters
    ----------
    source:
        ``source(n) -> FrameBlock`` of the next ``n`` frames (at most 24 channels).
    rate_hz:
        The frame rate (paces ``realtime``, named in the ``sprepare`` payload).
    references:
        0-based channels whose ``SensIsRef`` bit is set.
    head:
        The head copy (:func:`rest_pose_head`); default: ``pos`` again.
    faults:
        :class:`Cs5Faults`.
    realtime, speed, repeat:
        Pacing (module docstring); ``speed`` > 1 runs faster than real time.
    prepare_polls:
        ``sprepare`` answers that say ``rsPreparing`` before one says ``rsPrepared``.
    announce_rate:
        Name the rate in the ``sprepare`` payload.
    """

    protocol = "cs5recorder (simulated Carstens AG501)"

    def __init__(self, source: FrameSource, rate_hz: float = 250.0, host: str = "127.0.0.1",
                 port: int = 0, references: Sequence[int] = (), head: HeadCopy | None = None,
                 faults: Cs5Faults | None = None, realtime: bool = True, speed: float = 1.0,
                 repeat: int = 1, prepare_polls: int = 1, announce_rate: bool = True) -> None:
        if rate_hz <= 0 or speed <= 0 or repeat < 1:
            raise UsageError(f"Cs5Server: rate_hz {rate_hz}, speed {speed} must be > 0, "
                             f"repeat {repeat} >= 1")
        self.source, self.rate_hz, self.references = source, rate_hz, list(references)
        self.head = head
        self.faults = faults or Cs5Faults()
        self.realtime, self.speed, self.repeat = realtime, speed, repeat
        self.prepare_polls, self.announce_rate = prepare_polls, announce_rate
        self._current = source(1)
        if self._current.n_channels > STRUCT_CHANNELS:
            raise UsageError(f"Cs5Server: {self._current.n_channels} channels; a data struct "
                             f"holds {STRUCT_CHANNELS}")
        self._index = 0  # source frames taken, minus one
        self._served = 0  # answers of the current frame (without realtime)
        try:
            self._tcp = _TcpServer((host, port), _Handler, bind_and_activate=True)
        except OSError as e:
            raise UsageError(f"--serve cs5://{host}:{port}: cannot listen: "
                             f"{e.strerror or e}") from None
        self._tcp.owner = self
        self.host, self.port = str(self._tcp.server_address[0]), int(self._tcp.server_address[1])
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = time.monotonic()
        self._down_until = 0.0
        self._stalled = False
        self.state = "rsOff"
        self.sweep = 0
        self.answers = 0  # data answers, all connections
        self.frames_sent = 0  # of them, whole structs
        self.texts_sent = self.shorts_sent = 0  # of them, faults
        self.connections = 0
        self.commands: list[str] = []

    @classmethod
    def from_simulator(cls, simulator: Any, **kwargs: Any) -> Cs5Server:
        """Serve an :class:`~emacap.simulators.EmaSimulator`: its rate, reference
        channels and (rest pose) head copy."""
        kwargs.setdefault("references", list(simulator.layout.references))
        kwargs.setdefault("head", rest_pose_head(simulator.rest_rotation,
                                                 simulator.rest_translation))
        return cls(simulator.next_frames, rate_hz=simulator.rate_hz, **kwargs)

    # --- lifecycle ---------------------------------------------------------
    def start(self) -> Cs5Server:
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._tcp.serve_forever, args=(0.05,),
                                        name="cs5-server", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._tcp.shutdown()
            self._thread.join(5)
        self._tcp.server_close()

    def __enter__(self) -> Cs5Server:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def url(self) -> str:
        return f"cs5://{self.host}:{self.port}"

    def _accepting(self) -> bool:
        return not self._stop.is_set() and time.monotonic() >= self._down_until

    # --- one connection ----------------------------------------------------
    def _session(self, conn: socket.socket) -> None:
        with self._lock:
            self.connections += 1
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(0.05)
        f = self.faults
        if f.false_ok:
            conn.sendall(encode_reply(500, "recorder busy", more=[(200, "Welcome to cs5recorder")]))
        else:
            conn.sendall(encode_reply(200, "Welcome to cs5recorder (emacap simulated)",
                                      "emacap simulated cs5recorder"))
        buf = b""
        answered = 0  # data answers on this connection
        close_at = time.monotonic() + f.disconnect_after_s if f.disconnect_after_s else None
        try:
            while not self._stop.is_set():
                if close_at is not None and time.monotonic() >= close_at:
                    self._down_until = time.monotonic() + f.outage_s
                    return
                try:
                    data = conn.recv(4096)
                except TimeoutError:
                    continue
                if not data:
                    return
                buf += data
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    command = line.decode("ascii", "replace").strip()
                    self.commands.append(command)
                    if command == "exit":
                        conn.sendall(encode_reply(200, "Bye"))
                        return
                    if command != "data":
                        conn.sendall(self._answer(command))
                        continue
                    if self._stall_now():
                        self._stop.wait(f.stall_s)
                        return
                    conn.sendall(self._data_answer())
                    answered += 1
                    if f.disconnect_after and answered >= f.disconnect_after:
                        self._down_until = time.monotonic() + f.outage_s
                        return
        except OSError as e:  # the client went away
            log.info("cs5 server: connection ended: %s", e)
        finally:
            conn.close()

    def _answer(self, command: str) -> bytes:
        with self._lock:
            if command == "sprepare":
                if self.state != "rsPrepared":
                    self.state = "rsPreparing" if self.prepare_polls > 0 else "rsPrepared"
                    self.prepare_polls -= 1
                lines = [self.state]
                if self.announce_rate:
                    lines.append(f"SamplingFrequencyHz={self.rate_hz:g}")
                return encode_reply(200, "OK", "\n".join(lines))
            if command in ("sstart", "sstop"):
                if self.state != "rsPrepared":
                    return encode_reply(409, f"recorder state {self.state}: send sprepare")
                if command == "sstart":
                    self.sweep += 1
                return encode_reply(200, "OK", f"sweep {self.sweep} "
                                    f"{'started' if command == 'sstart' else 'stopped'}")
        return encode_reply(500, f"unknown command '{command}'")

    def _stall_now(self) -> bool:
        f = self.faults
        with self._lock:
            if f.stall_after and not self._stalled and self.answers >= f.stall_after:
                self._stalled = True
                return True
        return False

    def _data_answer(self) -> bytes:
        f = self.faults
        with self._lock:
            if self.state != "rsPrepared":
                return encode_reply(409, f"recorder state {self.state}: send sprepare")
            self.answers += 1
            k = self.answers
            if f.text_every and k % f.text_every == 0:
                self.texts_sent += 1
                return encode_reply(500, "no data")
            block = self._frame_now()
            cnt = block.seq if f.constant_cnt is None else np.array([f.constant_cnt])
            head = None if self.head is None else self.head(block)
            raw = block_to_structs(block, cnt, self.sweep, head, self.references).tobytes()
            if f.short_every and k % f.short_every == 0:
                self.shorts_sent += 1
                return raw[:-f.short_by]
            self.frames_sent += 1
            return raw

    def _frame_now(self) -> FrameBlock:
        """The frame a ``data`` answers now (under the lock)."""
        if self.realtime:
            due = int((time.monotonic() - self._t0) * self.rate_hz * self.speed)
            if due > self._index:
                self._current = self.source(due - self._index)[-1:]
                self._index = due
            return self._current
        if self._served >= self.repeat:
            skip = self.faults.skip_every
            n = 2 if skip and (self._index + 1) % skip == 0 else 1
            self._current = self.source(n)[-1:]
            self._index += n
            self._served = 0
        self._served += 1
        return self._current


def server_from_url(url: str, simulator: Any) -> Cs5Server:
    """The server for ``emacap simulate --serve cs5://HOST:PORT[?options]``.

    Options: ``text_every=N``, ``short_every=N``, ``stall_after=N``,
    ``constant_cnt=K``, ``false_ok=1``, ``announce_rate=0``. The simulator's
    ``disconnect_every_s`` closes the connection that often (and refuses
    connections for 0.3 s).
    """
    from ..devices.url import parse_device_url

    u = parse_device_url(url)
    known = {"text_every", "short_every", "stall_after", "constant_cnt", "false_ok",
             "announce_rate"}
    unknown = sorted(set(u.query) - known)
    if unknown:
        raise UsageError(f"--serve {url}: unknown option {unknown[0]!r} "
                         f"(known: {', '.join(sorted(known))})")
    counts = {k: u.option(k, 0, int) for k in ("text_every", "short_every", "stall_after")}
    if any(v < 0 for v in counts.values()):
        raise UsageError(f"--serve {url}: {counts} must be >= 0")
    every = getattr(getattr(getattr(simulator, "config", None), "faults", None),
                    "disconnect_every_s", None)
    faults = Cs5Faults(
        disconnect_after_s=float(every or 0.0),
        outage_s=0.3 if every else 0.0, constant_cnt=u.option("constant_cnt", None, int),
        false_ok=u.option("false_ok", False, bool), **counts)
    return Cs5Server.from_simulator(simulator, host=u.host or "127.0.0.1",
                                    port=DEFAULT_PORT if u.port is None else u.port,
                                    faults=faults,
                                    announce_rate=u.option("announce_rate", True, bool))
