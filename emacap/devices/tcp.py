"""``EMA1`` over TCP: ``tcp://host[:port][?options]``.

The port defaults to 7501. Options are those of
:class:`~emacap.devices.stream.StreamDevice` (``timeout``, ``reconnect``,
``reconnect_timeout``, ``stall_timeout``, ``handshake``, ``rate``), e.g.
``tcp://192.168.1.20:7501?reconnect=0``.
"""

from __future__ import annotations

import socket
from typing import Any

from ..errors import DeviceDisconnectedError, DeviceNotAvailableError, UsageError
from ..protocols.ema1 import TCP_PORT
from .stream import StreamDevice

__all__ = ["TcpDevice"]

_CHUNK = 1 << 16


class TcpDevice(StreamDevice):
    """An ``EMA1`` device on a TCP socket; reconnects with backoff after a disconnect."""

    URL_OPTIONS = StreamDevice.STREAM_OPTIONS

    def __init__(self, url: str, **options: Any) -> None:
        super().__init__(url, **options)
        if not self.parsed.host:
            raise UsageError(f"{url}: no host (expected tcp://host[:{TCP_PORT}])")
        self.address = (self.parsed.host, self.parsed.port or TCP_PORT)
        self._sock: socket.socket | None = None

    def _connect(self) -> None:
        try:
            sock = socket.create_connection(self.address, timeout=self.timeout)
        except OSError as e:
            raise DeviceNotAvailableError(
                f"{self.url}: cannot connect to {self.address[0]}:{self.address[1]}: "
                f"{e.strerror or e}") from None
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock = sock

    def _disconnect(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _send(self, data: bytes) -> None:
        sock = self._live(self._sock)
        try:
            sock.settimeout(self.timeout)
            sock.sendall(data)
        except OSError as e:
            raise DeviceDisconnectedError(f"send failed: {e.strerror or e}") from None

    def _recv(self, timeout: float) -> bytes:
        sock = self._live(self._sock)
        try:
            sock.settimeout(max(timeout, 1e-4))
            data = sock.recv(_CHUNK)
        except TimeoutError:
            return b""
        except OSError as e:
            raise DeviceDisconnectedError(f"receive failed: {e.strerror or e}") from None
        if not data:
            raise DeviceDisconnectedError("the device closed the connection")
        return data
