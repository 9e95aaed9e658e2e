"""The shared base of byte-stream transports that speak ``EMA1`` (serial, TCP, USB).

A transport subclass implements four small methods: ``_connect``,
``_disconnect``, ``_send(data)`` and ``_recv(timeout) -> bytes``. This class does
the rest: the ``INFO``/``START``/``STOP`` handshake, decoding, host time
stamping, and reconnecting with exponential backoff after a disconnect. Frames
lost while disconnected show up as a seq gap, counted by :class:`Device`.

Options (keyword arguments or URL query, keywords win):

``timeout``
    seconds to wait for the device's answers (default 2).
``reconnect``
    reconnect after a disconnect (default 1; 0 raises
    :class:`~emacap.errors.DeviceDisconnectedError` at once).
``reconnect_timeout``
    give up reconnecting after this many seconds (default 30).
``stall_timeout``
    seconds without a byte while streaming before the connection counts as
    dead (default 5): reconnect if allowed, else raise
    :class:`~emacap.errors.DeviceTimeoutError`.
``handshake``
    1 (default): query ``INFO`` and send ``START``. 0: a device that streams
    unprompted; the channel count comes from the first frames.
``rate``
    nominal frame rate in Hz when ``handshake=0`` (the device cannot say).
"""

from __future__ import annotations

import logging
import time
from abc import abstractmethod
from collections import deque
from typing import Any, TypeVar

import numpy as np

from ..errors import (
    DeviceDisconnectedError,
    DeviceError,
    DeviceTimeoutError,
    FormatError,
)
from ..model import FrameBlock
from ..protocols.ema1 import MAX_CHANNELS, Decoded, Ema1Decoder, encode_command
from .backoff import Backoff
from .base import Device, DeviceInfo
from .url import DeviceURL, parse_device_url

__all__ = ["StreamDevice"]

T = TypeVar("T")

log = logging.getLogger(__name__)

class StreamDevice(Device):
    """An ``EMA1`` device behind a byte transport; see the module doc for options."""

    #: the options every stream transport reads
    STREAM_OPTIONS = ("timeout", "reconnect", "reconnect_timeout", "stall_timeout", "handshake", "rate")

    def __init__(self, url: str, **options: Any) -> None:
        super().__init__(url, **options)
        self.parsed: DeviceURL = parse_device_url(url)
        self.timeout = float(self._option("timeout", 2.0, float))
        self.reconnect = bool(self._option("reconnect", True, bool))
        self.reconnect_timeout = float(self._option("reconnect_timeout", 30.0, float))
        self.stall_timeout = float(self._option("stall_timeout", 5.0, float))
        self.handshake = bool(self._option("handshake", True, bool))
        self.nominal_rate = float(self._option("rate", 0.0, float))
        #: ``{"type": "event", ...}`` messages the device sent (the latest 1000).
        self.events: deque[dict[str, Any]] = deque(maxlen=1000)
        self._decoder = Ema1Decoder()
        self._pending: list[FrameBlock] = []
        self._connected = False
        self._last_byte = 0.0
        self._backoff = Backoff(url, self.reconnect_timeout)

    # --- what a transport implements -----------------------------------------
    @abstractmethod
    def _connect(self) -> None:
        """Open the transport. Raise DeviceNotAvailableError/DeviceDisconnectedError."""

    @abstractmethod
    def _disconnect(self) -> None:
        """Close the transport; safe to call when it is not open."""

    @abstractmethod
    def _send(self, data: bytes) -> None:
        """Write all of ``data``; raise DeviceDisconnectedError if the link is gone."""

    @abstractmethod
    def _recv(self, timeout: float) -> bytes:
        """Up to one chunk of bytes; ``b""`` after ``timeout`` s; raise
        DeviceDisconnectedError if the link is gone."""

    def _live(self, handle: T | None) -> T:
        """The transport's handle, or DeviceDisconnectedError while it is closed."""
        if handle is None:
            raise DeviceDisconnectedError(f"{self.url}: not connected")
        return handle

    # --- Device ----------------------------------------------------------------
    def _open(self) -> None:
        self._connect()
        try:
            self._start()
        except BaseException:
            self._disconnect()
            raise
        self._connected = True
        self._last_byte = time.monotonic()

    def _close(self) -> None:
        if self._connected and self.handshake:
            try:
                self._send(encode_command("STOP"))
            except DeviceError:
                pass  # the link is already gone: nothing to stop
        self._connected = False
        self._disconnect()

    def _read_internal(self, timeout: float | None) -> FrameBlock | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        tried = False
        while not self._pending:
            now = time.monotonic()
            left = 0.5 if deadline is None else deadline - now
            if tried and left <= 0:
                return None
            tried = True
            if self._connected:
                self._receive(max(0.0, min(left, 0.5)))
                continue
            self._try_reconnect()
            if not self._connected:
                time.sleep(max(0.0, min(left, self._backoff.wait_s())))
        return self._pop_block()

    def _receive(self, timeout: float) -> None:
        """One transport read: decode it, or notice a dead or stalled link."""
        try:
            chunk = self._recv(timeout)
        except DeviceDisconnectedError as e:
            self._lost(str(e))
            return
        now = time.monotonic()
        if chunk:
            self._last_byte = now
            self._take(self._decoder.feed(chunk), time.monotonic_ns())
        elif now - self._last_byte > self.stall_timeout:
            msg = f"{self.url}: no data for {self.stall_timeout:g} s"
            if not self.reconnect:
                raise DeviceTimeoutError(msg)
            self._lost(msg)

    # --- handshake -------------------------------------------------------------
    def _start(self) -> None:
        """Ask for INFO, then START; fills ``self._info``."""
        if not self.handshake:
            self._info_from_first_frames()
            return
        self._send(encode_command("INFO"))
        info = self._await(lambda m: m.get("type") == "info", "an info message after INFO",
                           keep_frames=False)
        self._info = _parse_info(info, self.url)
        self._send(encode_command("START"))
        self._await(lambda m: m.get("type") == "ok" and m.get("cmd") == "START",
                    "ok after START", keep_frames=True)

    def _await(self, want: Any, what: str, keep_frames: bool) -> dict[str, Any]:
        deadline = time.monotonic() + self.timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise DeviceTimeoutError(f"{self.url}: no answer from the device ({what}) "
                                         f"within {self.timeout:g} s")
            chunk = self._recv(min(left, 0.5))
            if not chunk:
                continue
            got = self._decoder.feed(chunk)
            stamp = time.monotonic_ns()
            found = None
            for m in got.messages:
                self._message(m)
                if found is None and want(m):
                    found = m
            if keep_frames:
                self._take(Decoded(frames=got.frames), stamp)
            if found is not None:
                return found

    def _info_from_first_frames(self) -> None:
        deadline = time.monotonic() + self.timeout
        while not self._pending:
            left = deadline - time.monotonic()
            if left <= 0:
                raise DeviceTimeoutError(f"{self.url}: no EMA1 frames within {self.timeout:g} s")
            self._take(self._decoder.feed(self._recv(min(left, 0.5))), time.monotonic_ns())
        n = self._pending[0].n_channels
        self._info = DeviceInfo(model="EMA1 stream", n_channels=n, rate_hz=self.nominal_rate,
                                sensor_names=[f"Ch{i + 1}" for i in range(n)], protocol="EMA1",
                                url=self.url)

    # --- decoding ---------------------------------------------------------------
    def _take(self, got: Decoded, stamp_ns: int) -> None:
        for m in got.messages:
            self._message(m)
        for block in got.frames:
            block.host_time_ns = np.full(len(block), stamp_ns, np.int64)
            if self._info.n_channels and block.n_channels != self._info.n_channels:
                self.stats.frames_rejected += len(block)
                log.warning("%s: dropped %d frame(s) of %d channels (device said %d)",
                            self.url, len(block), block.n_channels, self._info.n_channels)
                continue
            self._pending.append(block)
        self._sync_stats()

    def _message(self, m: dict[str, Any]) -> None:
        self.stats.messages += 1
        kind = m.get("type")
        if kind == "event":
            self.events.append(m)
            log.info("%s: event %s", self.url, m)
        elif kind == "error":
            log.warning("%s: device error %s", self.url, m)

    def _pop_block(self) -> FrameBlock:
        blocks, self._pending = self._pending, []
        return blocks[0] if len(blocks) == 1 else FrameBlock.concat(blocks)

    def _sync_stats(self) -> None:
        self.stats.crc_errors = self._decoder.crc_errors
        self.stats.bytes_skipped = self._decoder.bytes_skipped
        self.stats.bad_headers = self._decoder.bad_headers

    # --- reconnect --------------------------------------------------------------
    def _lost(self, why: str) -> None:
        """The link died: close it and, if allowed, schedule reconnect attempts."""
        self._connected = False
        self._disconnect()
        self._decoder.reset()
        self._sync_stats()
        if not self.reconnect:
            raise DeviceDisconnectedError(f"{self.url}: connection lost ({why})")
        log.warning("%s: connection lost (%s); reconnecting", self.url, why)
        self._backoff.lost()

    def _try_reconnect(self) -> None:
        if self._backoff.attempt(self._reopen):
            self._connected = True
            self._last_byte = time.monotonic()
            self.stats.reconnects = self._backoff.reconnects

    def _reopen(self) -> None:
        self._connect()
        try:
            self._start()
        except DeviceError:
            self._disconnect()
            raise


def _parse_info(m: dict[str, Any], url: str) -> DeviceInfo:
    """A DeviceInfo from the device's ``{"type": "info", ...}`` message, checked."""
    try:
        n = int(m["n_channels"])
        rate = float(m["rate_hz"])
        names = [str(s) for s in m.get("sensor_names") or [f"Ch{i + 1}" for i in range(n)]]
    except (KeyError, TypeError, ValueError) as e:
        raise FormatError(f"bad info message from the device ({type(e).__name__}: {e}): {m}",
                          url) from None
    if not 1 <= n <= MAX_CHANNELS or not rate > 0 or len(names) != n:
        raise FormatError(f"bad info message from the device (n_channels={n}, rate_hz={rate}, "
                          f"{len(names)} sensor names): {m}", url)
    if m.get("protocol", "EMA1") != "EMA1":
        raise FormatError(f"device speaks protocol {m.get('protocol')!r}, not EMA1", url)
    return DeviceInfo(model=str(m.get("model", "unknown")), serial=str(m.get("serial", "")),
                      n_channels=n, rate_hz=rate, sensor_names=names, protocol="EMA1", url=url)
