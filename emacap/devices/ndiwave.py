"""NDI Wave real-time server client: ``ndiwave://host[:3030]?frequency=100``.

The client speaks RTC3D (:mod:`emacap.protocols.rtc3d`) over TCP:

1. ``Version 1.0``, answered with a command/ok packet (an error packet fails);
2. ``sendparameters``, answered with the ``RT_Parameters`` XML; the 6D
   frequency and tool labels become :attr:`Device.info` (``Ch1 …`` without labels);
3. ``streamframes frequency:N``; the first data frame fixes the channel count;
4. on close ``streamframes stop`` and ``BYE``.

Each 6D data frame becomes one frame of a :class:`~emacap.model.FrameBlock`:
``seq`` = the Wave's frame counter (u32, unwrapped), ``device_time_ns`` = its
µs timestamp × 1000, ``host_time_ns`` = when its bytes arrived, positions in mm
in the Wave's frame, ``angles`` = phi, theta of the sensor axis (the tool's
local z axis rotated by its quaternion, see
:func:`~emacap.protocols.rtc3d.quaternion_to_angles`), ``rms`` = the Wave's error
word, ``extra`` = 0. Tools not tracked are NaN. The quaternions of the
block just read are :attr:`NdiWaveDevice.last_quaternions`.

The client drops no frame for its number: a frame counter that stands still
(ematoblender's RTC3D server sends 0 in every frame) or restarts is left to
:class:`~emacap.devices.base.Device`, whose rule every backend shares: seq from
arrival order, or a restart flagged ``CLOCK_JUMP`` (``docs/devices.md``,
"Counter faults").

Options (keyword arguments win over URL query options):

``frequency``
    frames per second to ask the Wave for (default: the rate its parameters
    report, else 100).
``timeout``
    seconds to wait for each handshake answer and the first frame (default 2).
``reconnect``, ``reconnect_timeout``, ``stall_timeout``
    as for the ``EMA1`` transports (:mod:`emacap.devices.stream`; defaults 1,
    30 s, 5 s), except that with ``reconnect=0`` the frames that came before a
    disconnect are delivered first and the next read raises.

Data frames that fail validation are dropped and counted in
``stats.crc_errors`` (RTC3D has no CRC; this is its integrity check); bytes
skipped to find the next packet go to ``stats.bytes_skipped``; text packets
(errors, "no data") to ``stats.messages``; frames whose tool count differs from
the first frame's (a Wave reconfigured mid-stream) to ``stats.frames_rejected``.

After a disconnect (the Wave closes the connection, or sends nothing for
``stall_timeout``) the client reconnects with exponential backoff
(:class:`~emacap.devices.backoff.Backoff`), repeats the handshake and counts
``stats.reconnects``. The Wave's frame counter keeps running meanwhile, so the
frames missed show up as a seq gap (``stats.gaps``, ``stats.frames_lost``),
never papered over; the partial packet in hand is dropped and counted in
``stats.bytes_skipped``.
"""

from __future__ import annotations

import logging
import select
import socket
import time
import xml.etree.ElementTree as ET
from typing import Any

import numpy as np

from ..errors import (
    DeviceDisconnectedError,
    DeviceError,
    DeviceNotAvailableError,
    DeviceTimeoutError,
    UsageError,
)
from ..model import FrameBlock
from ..protocols.rtc3d import (
    DEFAULT_PORT,
    Frame6D,
    Packet,
    PacketType,
    Rtc3dDecoder,
    encode_command,
    frames_to_block,
)
from .backoff import Backoff
from .base import Device
from .url import parse_device_url

__all__ = ["NdiWaveDevice", "parse_parameters"]

log = logging.getLogger(__name__)

_RECV_BYTES = 1 << 16
#: Seconds close() waits for the answer to "streamframes stop" before it says BYE.
_CLOSE_WAIT_S = 0.5


def parse_parameters(xml_text: str) -> tuple[float | None, list[str]]:
    """(6D frequency in Hz or None, tool labels) from an ``RT_Parameters`` XML.

    Missing or unparsable parts give ``None`` / an empty list: the parameters
    are informative, the data frames are authoritative.
    """
    try:
        root = ET.fromstring(xml_text.strip("\x00 \r\n"))
    except ET.ParseError as e:
        log.warning("NDI Wave parameters are not XML (%s); using defaults", e)
        return None, []
    six_d = root.find("The_6D")
    if six_d is None:
        return None, []
    rate = None
    freq = six_d.findtext("Frequency")
    if freq:
        try:
            rate = float(freq.split()[0])
        except ValueError:
            rate = None
    names = [(t.findtext("Label") or "").strip() for t in six_d.iterfind("Tools/Tool")]
    return rate, names


class NdiWaveDevice(Device):
    """The NDI Wave's RTC3D real-time server as a :class:`Device`."""

    URL_OPTIONS = ("timeout", "frequency", "reconnect", "stall_timeout", "reconnect_timeout")

    def __init__(self, url: str, **options: Any) -> None:
        super().__init__(url, **options)
        parsed = parse_device_url(url)
        if not parsed.host:
            raise UsageError(f"{url}: no host (expected ndiwave://host[:{DEFAULT_PORT}])")
        self._address = (parsed.host, parsed.port or DEFAULT_PORT)
        self._timeout = float(self._option("timeout", 2.0, float))
        freq = self._option("frequency", None, float)
        if freq is not None and not 0 < freq <= 10000:
            raise UsageError(f"{url}: option frequency={freq:g} must be in (0, 10000] Hz")
        self._frequency: float | None = freq
        self._reconnect = bool(self._option("reconnect", True, bool))
        self._stall_timeout = float(self._option("stall_timeout", 5.0, float))
        self._backoff = Backoff(url, float(self._option("reconnect_timeout", 30.0, float)))
        self._last_byte = 0.0
        self._sock: socket.socket | None = None
        self._decoder = Rtc3dDecoder(url)
        self._pending: list[Frame6D] = []
        self._arrived: list[int] = []  # time.monotonic_ns() at which each pending frame arrived
        self._texts: list[Packet] = []  # text packets not yet consumed by the handshake
        self._lost: DeviceDisconnectedError | None = None
        self._wraps = 0
        self._last_frame: int | None = None
        self.last_quaternions = np.zeros((0, 0, 4), np.float32)
        """(n, ch, 4) float32 q0 qx qy qz of the block :meth:`read` returned last."""

    # --- connection --------------------------------------------------------
    def _open(self) -> None:
        self._decoder = Rtc3dDecoder(self.url)  # a reopened device starts a fresh stream
        self._pending, self._arrived, self._texts, self._lost = [], [], [], None
        rate_hz, names = self._connect()
        n = self._pending[0].n_tools
        if len(names) != n or not all(names):
            names = [f"Ch{i + 1}" for i in range(n)]
        self._info.model = "NDI Wave"
        self._info.n_channels = n
        self._info.rate_hz = rate_hz
        self._info.sensor_names = names
        self._info.protocol = "RTC3D"

    def _connect(self) -> tuple[float, list[str]]:
        """Connect and run the handshake up to the first data frame; (rate Hz, tool labels)."""
        try:
            self._sock = socket.create_connection(self._address, timeout=self._timeout)
        except OSError as e:
            raise DeviceNotAvailableError(f"{self.url}: cannot connect to {self._address[0]}:"
                                          f"{self._address[1]}: {e.strerror or e}") from None
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        try:
            self._command("Version 1.0")
            self._await(PacketType.COMMAND, "the answer to 'Version 1.0'")
            self._command("sendparameters")
            xml = self._await(PacketType.XML, "the parameters (sendparameters)")
            rate, names = parse_parameters(xml.text)
            rate_hz = self._frequency or rate or 100.0
            self._command(f"streamframes frequency:{rate_hz:g}")
            deadline = time.monotonic() + self._timeout
            while not self._pending:
                if not self._receive(deadline - time.monotonic()):
                    raise DeviceTimeoutError(f"{self.url}: no data frame within "
                                             f"{self._timeout:g} s of streamframes")
        except BaseException:
            self._drop_socket()
            raise
        self._last_byte = time.monotonic()
        return rate_hz, names

    def _close(self) -> None:
        if self._sock is None:
            return
        try:
            self._command("streamframes stop")
            self._drain_until_answer(_CLOSE_WAIT_S)
            self._command("BYE")
            # FIN, not RST: a socket closed with frames unread resets the connection,
            # and the Wave may drop the BYE still in its buffer (seen under load)
            self._sock.shutdown(socket.SHUT_WR)
        except (DeviceError, OSError):
            pass
        self._drop_socket()

    def _drain_until_answer(self, seconds: float) -> None:
        """Read (and drop) what arrives until the Wave answers a command, for at most
        ``seconds``: frames sent before it saw ``streamframes stop``."""
        self._texts.clear()
        deadline = time.monotonic() + seconds
        while not any(p.type in (PacketType.COMMAND, PacketType.ERROR) for p in self._texts):
            if not self._receive(deadline - time.monotonic()):
                return
        self._pending, self._arrived = [], []

    def _drop_socket(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _command(self, text: str) -> None:
        assert self._sock is not None
        try:
            self._sock.sendall(encode_command(text))
        except OSError as e:
            raise DeviceDisconnectedError(f"{self.url}: sending {text!r} failed: {e}") from None

    def _await(self, ptype: int, what: str) -> Packet:
        """The next packet of type ``ptype`` (data frames meanwhile are kept)."""
        deadline = time.monotonic() + self._timeout
        while True:
            for i, p in enumerate(self._texts):
                if p.type == PacketType.ERROR:
                    raise DeviceError(f"{self.url}: the Wave refused: {p.text}")
                if p.type == ptype:
                    del self._texts[: i + 1]
                    return p
            self._texts.clear()
            if not self._receive(deadline - time.monotonic()):
                raise DeviceTimeoutError(f"{self.url}: no {what} within {self._timeout:g} s")

    def _receive(self, timeout: float | None) -> bool:
        """Wait up to ``timeout`` s for bytes and decode them; False on timeout."""
        assert self._sock is not None
        ready, _, _ = select.select([self._sock], [], [], None if timeout is None
                                    else max(0.0, timeout))
        if not ready:
            return False
        try:
            data = self._sock.recv(_RECV_BYTES)
            now = time.monotonic_ns()
        except OSError as e:
            raise DeviceDisconnectedError(f"{self.url}: connection lost: {e}") from None
        if not data:
            raise DeviceDisconnectedError(f"{self.url}: the Wave closed the connection")
        self._last_byte = time.monotonic()
        for p in self._decoder.feed(data):
            if p.type == PacketType.DATA:
                self._pending.extend(p.frames)
                self._arrived.extend([now] * len(p.frames))
            else:
                self.stats.messages += 1
                if p.type == PacketType.ERROR:
                    log.warning("%s: Wave error: %s", self.url, p.text)
                self._texts.append(p)
        self.stats.bytes_skipped = self._decoder.bytes_skipped
        self.stats.crc_errors = self._decoder.rejected
        return True

    # --- reading -----------------------------------------------------------
    def _read_internal(self, timeout: float | None) -> FrameBlock | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        tried = False
        while not self._pending:
            if self._lost is not None:
                raise self._lost
            left = 0.5 if deadline is None else deadline - time.monotonic()
            if tried and left <= 0:
                return None
            tried = True
            if self._sock is None:
                self._try_reconnect()
                if self._sock is None:
                    time.sleep(max(0.0, min(left, self._backoff.wait_s())))
                continue
            self._stream(max(0.0, min(left, 0.5)))
        # drain whatever else has already arrived, without waiting
        while self._sock is not None and self._stream(0):
            pass
        fits = [i for i, f in enumerate(self._pending) if f.n_tools == self._info.n_channels]
        # a Wave reconfigured mid-stream: its frames do not fit this device's channels
        self.stats.frames_rejected += len(self._pending) - len(fits)
        frames = [self._pending[i] for i in fits]
        arrived = np.array([self._arrived[i] for i in fits], np.int64)
        self._pending, self._arrived = [], []
        if not frames:
            return None
        block, self.last_quaternions = frames_to_block(frames, self._unwrap(frames))
        block.host_time_ns = arrived
        return block

    def _stream(self, timeout: float) -> bool:
        """One wait for streamed bytes; False if none came. Notices dead or stalled links."""
        try:
            got = self._receive(timeout)
        except DeviceDisconnectedError as e:
            self._link_lost(e)
            return False
        self._texts.clear()  # text packets while streaming are only counted
        if not got and time.monotonic() - self._last_byte > self._stall_timeout:
            msg = f"{self.url}: no data for {self._stall_timeout:g} s"
            if not self._reconnect:
                raise DeviceTimeoutError(msg)
            self._link_lost(DeviceDisconnectedError(msg))
        return got

    def _link_lost(self, why: DeviceDisconnectedError) -> None:
        """Drop the dead link; schedule reconnecting, or raise once pending frames are read."""
        self._drop_socket()
        self._decoder.reset()
        self.stats.bytes_skipped = self._decoder.bytes_skipped
        if not self._reconnect:
            self._lost = why  # deliver the frames that came first; raise on the next read
            return
        log.warning("%s: connection lost (%s); reconnecting", self.url, why)
        self._backoff.lost()

    def _try_reconnect(self) -> None:
        if self._backoff.attempt(self._connect):
            self.stats.reconnects = self._backoff.reconnects

    def _unwrap(self, frames: list[Frame6D]) -> np.ndarray:
        """Unwrap the u32 frame counters to int64, continuing across blocks."""
        out = np.empty(len(frames), np.int64)
        for i, f in enumerate(frames):
            if self._last_frame is not None and f.frame < self._last_frame - (1 << 31):
                self._wraps += 1
            self._last_frame = f.frame
            out[i] = f.frame + (self._wraps << 32)
        return out
