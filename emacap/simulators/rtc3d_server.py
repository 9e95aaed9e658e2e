"""A simulated NDI Wave real-time server (RTC3D over loopback TCP).

It answers the commands a client sends (``Version 1.0``, ``sendparameters``,
``sendcurrentframe``, ``streamframes frequency:N``, ``streamframes stop``,
``BYE``) and streams frames taken from any frame source: the software
articulograph (:meth:`Rtc3dServer.from_simulator`) or a function that builds blocks
directly. Faults reproduce what real captures show: the legacy layout with a
size field 4 short, garbage bytes between packets, dropped frames (seq gaps), a
disconnect, and frame counters that lie: frame number 0 in every frame (as
ematoblender's RTC3D server sends) or a counter that restarts from 0 (a
restarted Wave). The frame counter keeps running while no client streams, as a
real Wave's does, so a client that reconnects sees the frames it missed as a gap.

Example::

    with Rtc3dServer.from_simulator(seed=1, rate_hz=100) as server:
        with open_device(f"ndiwave://127.0.0.1:{server.port}") as dev:
            block = dev.read(timeout=1)
"""

from __future__ import annotations

import dataclasses
import logging
import socket
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any
from xml.sax.saxutils import escape

import numpy as np

from ..errors import UsageError
from ..model import FrameBlock
from ..protocols.rtc3d import (
    PacketType,
    Rtc3dDecoder,
    block_to_frames,
    encode_command,
    encode_data_frame,
    encode_packet,
)
from .faults import corrupt_bytes

__all__ = ["Rtc3dFaults", "Rtc3dServer", "parameters_xml"]

log = logging.getLogger(__name__)

#: A frame source: ``source(n)`` returns the next ``n`` frames.
FrameSource = Callable[[int], FrameBlock]


@dataclass(frozen=True)
class Rtc3dFaults:
    """Faults the simulated server injects while streaming.

    Attributes
    ----------
    legacy_layout:
        Send data frames in the legacy layout with a size field 4 short
        (as ``rtc3d_df.bin``).
    garbage_every:
        Every this many frames, send ``garbage`` before the frame (0 = never).
    drop_every:
        Every this many frames, skip one frame number: a seq gap (0 = never).
    disconnect_after:
        Close the connection after this many streamed frames (0 = never).
    outage_s:
        After such a close, accept no connection for this many seconds (the
        frame counter keeps running, so the reconnecting client sees a gap).
    corrupt_byte_rate:
        Per byte of streamed data frames, the chance of a flip, insertion or
        deletion (:func:`emacap.simulators.faults.corrupt_bytes`); handshake
        answers are sent intact.
    seed:
        Seeds the corruption.
    counter_zero:
        Send frame number 0 in every data frame, as ematoblender's RTC3D server
        does (the timestamps keep running).
    counter_restart_after:
        After this many frames sent, the frame counter (and the timestamp)
        starts again from 0, once: a Wave restarted mid-trial (0 = never).
    """

    legacy_layout: bool = False
    garbage_every: int = 0
    garbage: bytes = b"\x00\x00\x01\x00\x00\x00\x00\x07garbage\xff\xfe"
    drop_every: int = 0
    disconnect_after: int = 0
    outage_s: float = 0.0
    corrupt_byte_rate: float = 0.0
    seed: int = 0
    counter_zero: bool = False
    counter_restart_after: int = 0


def parameters_xml(sensor_names: Sequence[str], rate_hz: float) -> str:
    """The ``RT_Parameters`` XML a Wave answers ``sendparameters`` with (6D section)."""
    tools = "".join(
        f"<Tool id='{i + 1}'><Label>{escape(n)}</Label></Tool>" for i, n in enumerate(sensor_names)
    )
    return (
        "<?xml version=\"1.0\"?><RT_Parameters Ver='1.00'><General><Server>"
        "<Name>emacap simulated Wave</Name><Port>3030</Port></Server></General>"
        f"<The_6D><Frequency>{rate_hz:.2f}</Frequency><Tools>{tools}</Tools></The_6D>"
        "</RT_Parameters>"
    )


def _legacy_data_frame(frame: bytes) -> bytes:
    """Rewrite a standard one-component data frame into the legacy layout."""
    # standard: size type | count | comp size, comp type, frame, ts, n_tools, tools
    body = frame[16:]  # from the component type on
    return struct.pack(">II", len(body) + 8 - 4, PacketType.DATA) + body


class Rtc3dServer:
    """An RTC3D server on ``host:port`` (port 0 picks a free one), one client at a time.

    Parameters
    ----------
    source:
        ``source(n) -> FrameBlock`` of the next ``n`` frames (positions mm,
        angles degrees, rms as the error word).
    rate_hz:
        The frame rate the server reports and streams at unless the client
        asks for another with ``streamframes frequency:N``.
    sensor_names:
        Tool labels for ``sendparameters``; ``Ch1 …`` by default.
    faults:
        :class:`Rtc3dFaults` to inject.
    speed:
        Stream this many times faster than real time (tests use > 1).
    """

    def __init__(
        self,
        source: FrameSource,
        rate_hz: float = 100.0,
        sensor_names: Sequence[str] | None = None,
        host: str = "127.0.0.1",
        port: int = 0,
        faults: Rtc3dFaults | None = None,
        speed: float = 1.0,
    ) -> None:
        if rate_hz <= 0 or speed <= 0:
            raise UsageError(f"Rtc3dServer: rate_hz {rate_hz} and speed {speed} must be > 0")
        self.source = source
        self.rate_hz = rate_hz
        self.faults = faults or Rtc3dFaults()
        self.speed = speed
        self._first: FrameBlock | None = source(1)
        self.sensor_names = list(sensor_names or
                                 [f"Ch{i + 1}" for i in range(self._first.n_channels)])
        try:
            self._listener = socket.create_server((host, port))
        except OSError as e:
            raise UsageError(f"--serve ndiwave://{host}:{port}: cannot listen: "
                             f"{e.strerror or e}") from None
        self._rng = np.random.default_rng([self.faults.seed, 0x3D])
        self._listener.settimeout(0.1)
        self.host, self.port = self._listener.getsockname()[:2]
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames_sent = 0
        self.commands: list[str] = []
        self.connections = 0
        self._skipped = 0  # frame numbers not sent: drop fault, and time nobody streamed
        self._last_sent: float | None = None  # monotonic time of the last frame sent
        self._restart_base: int | None = None  # seq at which the counter restarted (fault)

    @classmethod
    def from_simulator(cls, seed: int = 0, rate_hz: float = 100.0, **kwargs: Any) -> Rtc3dServer:
        """A server streaming the software articulograph, with its layout's sensor names.

        The simulator's seq (with its own dropped frames) becomes the Wave's frame number.
        """
        from . import EmaSimulator, SimConfig

        sim = EmaSimulator(SimConfig(seed=seed, rate_hz=rate_hz))
        return cls(sim.next_frames, rate_hz=rate_hz, sensor_names=sim.layout.names, **kwargs)

    # --- lifecycle ---------------------------------------------------------
    def start(self) -> Rtc3dServer:
        self._thread = threading.Thread(target=self._serve, name="rtc3d-server", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)
        self._listener.close()

    def __enter__(self) -> Rtc3dServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def url(self) -> str:
        return f"ndiwave://{self.host}:{self.port}"

    # --- serving -----------------------------------------------------------
    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            self.connections += 1
            dropped = False
            with conn:
                try:
                    dropped = self._session(conn)
                except OSError as e:  # the client went away
                    log.info("rtc3d server: connection ended: %s", e)
            if dropped:
                self._stop.wait(self.faults.outage_s)

    def _next_frame_bytes(self) -> bytes:
        """The next source frame, its seq moved on by the frame numbers skipped so far."""
        if self._first is not None:
            block, self._first = self._first, None
        else:
            block = self.source(1)
        f = self.faults
        if f.counter_restart_after and self.frames_sent >= f.counter_restart_after:
            if self._restart_base is None:
                self._restart_base = int(block.seq[0]) + self._skipped
            block = dataclasses.replace(block, seq=block.seq + self._skipped - self._restart_base)
        else:
            block = dataclasses.replace(block, seq=block.seq + self._skipped)
        frames = block_to_frames(block, self.rate_hz)
        if f.counter_zero:
            frames = [dataclasses.replace(fr, frame=0) for fr in frames]
        frame = encode_data_frame(frames)
        return _legacy_data_frame(frame) if self.faults.legacy_layout else frame

    def _session(self, conn: socket.socket) -> bool:
        """Serve one client until it leaves (False) or the disconnect fault (True)."""
        dec = Rtc3dDecoder("rtc3d-server")
        streaming_hz = 0.0
        next_t = time.monotonic()
        sent_here = 0
        f = self.faults
        while not self._stop.is_set():
            wait = max(0.0, next_t - time.monotonic()) if streaming_hz > 0 else 0.05
            conn.settimeout(min(wait, 0.05) or 1e-4)
            try:
                data = conn.recv(4096)
                if not data:
                    return False
            except TimeoutError:
                data = b""
            for packet in dec.feed(data):
                cmd = packet.text.strip()
                self.commands.append(cmd)
                words = cmd.lower().split()
                if not words:
                    continue
                if words[0] == "bye":
                    return False
                if words[0] == "version":
                    conn.sendall(encode_command("AoK"))
                elif words[0] == "sendparameters":
                    xml = parameters_xml(self.sensor_names, self.rate_hz)
                    conn.sendall(encode_packet(PacketType.XML, xml.encode("ascii")))
                elif words[0] == "sendcurrentframe":
                    conn.sendall(self._next_frame_bytes())
                elif words[0] == "streamframes":
                    if "stop" in words[1:]:
                        streaming_hz = 0.0
                        conn.sendall(encode_command("AoK"))
                        continue
                    streaming_hz = self.rate_hz
                    for w in words[1:]:
                        if w.startswith("frequency:"):
                            try:
                                streaming_hz = float(w.split(":", 1)[1])
                            except ValueError:
                                conn.sendall(encode_command(f"Error-bad frequency {w}",
                                                            PacketType.ERROR))
                    next_t = time.monotonic()
                    if self._last_sent is not None:  # the counter ran while nobody streamed
                        idle = (next_t - self._last_sent) * streaming_hz * self.speed
                        self._skipped += max(0, round(idle) - 1)
                else:
                    conn.sendall(encode_command(f"Error-unknown command {cmd}", PacketType.ERROR))
            # one frame per pass, so commands (stop, BYE) are read between frames even
            # when the server runs late and catches up
            if streaming_hz > 0 and time.monotonic() >= next_t:
                out = b""
                if f.garbage_every and sent_here and sent_here % f.garbage_every == 0:
                    out += f.garbage
                if f.drop_every and sent_here and sent_here % f.drop_every == 0:
                    self._skipped += 1
                out += self._next_frame_bytes()
                conn.sendall(corrupt_bytes(out, f.corrupt_byte_rate, self._rng))
                sent_here += 1
                self.frames_sent += 1
                self._last_sent = time.monotonic()
                next_t += 1.0 / (streaming_hz * self.speed)
                if f.disconnect_after and sent_here >= f.disconnect_after:
                    return True
        return False
