"""``EMA1`` over a serial line, through pyserial's ``serial_for_url``.

URLs:

* ``serial:///dev/ttyUSB0?baud=3000000`` — a local port (``baud`` defaults to
  3000000; a pty or a USB-serial adapter);
* any other pyserial URL: ``socket://host:port``, ``rfc2217://host:port``,
  ``loop://``, ``spy://...``. Options pyserial understands stay in the URL;
  emacap's own options (``baud`` and those of
  :class:`~emacap.devices.stream.StreamDevice`) are taken out first.

``loop://`` echoes what is written, so it only makes sense with
``handshake=0`` and frames written into it by the caller.
"""

from __future__ import annotations

import math
from typing import Any
from urllib.parse import urlencode, urlsplit

from ..errors import DeviceDisconnectedError, DeviceNotAvailableError, UsageError
from .stream import StreamDevice

__all__ = ["SerialDevice"]

_OWN_OPTIONS = {"baud", "timeout", "reconnect", "reconnect_timeout", "stall_timeout",
                "handshake", "rate"}
_CHUNK = 1 << 16


class SerialDevice(StreamDevice):
    """An ``EMA1`` device on a serial port; reopens the port with backoff after a disconnect."""

    URL_OPTIONS = tuple(sorted(_OWN_OPTIONS))

    def _url_options(self) -> tuple[str, ...] | None:
        # socket:// and loop:// hand the options that are not emacap's on to pyserial
        return self.URL_OPTIONS if self.url.lower().startswith("serial:") else None

    def __init__(self, url: str, **options: Any) -> None:
        super().__init__(url, **options)
        self.baud = int(self._option("baud", 3_000_000, int))
        self.port_url = _pyserial_url(self.parsed.scheme, url, self.parsed.query)
        self._port: Any = None

    def _connect(self) -> None:
        try:
            import serial
        except ImportError as e:
            raise DeviceNotAvailableError(f"serial backend needs pyserial: {e}") from None
        try:
            self._port = serial.serial_for_url(self.port_url, baudrate=self.baud,
                                               timeout=self.timeout, write_timeout=self.timeout)
        except (serial.SerialException, OSError, ValueError) as e:
            raise DeviceNotAvailableError(f"{self.url}: cannot open {self.port_url}: {e}") from None

    def _disconnect(self) -> None:
        if self._port is not None:
            try:
                self._port.close()
            except Exception:  # noqa: BLE001 - closing a vanished port may fail any way
                pass
            self._port = None

    def _send(self, data: bytes) -> None:
        import serial

        port = self._live(self._port)
        try:
            port.write(data)
            port.flush()
        except (serial.SerialException, OSError) as e:
            raise DeviceDisconnectedError(f"write failed: {e}") from None

    def _recv(self, timeout: float) -> bytes:
        import serial

        port = self._live(self._port)
        try:
            # Setting pyserial's timeout reconfigures the port (tcsetattr): round it to
            # 10 ms steps and set it only when it changes.
            wanted = math.ceil(max(timeout, 0.0) * 100) / 100
            if port.timeout != wanted:
                port.timeout = wanted
            waiting = port.in_waiting
            return bytes(port.read(min(max(waiting, 1), _CHUNK)))
        except (serial.SerialException, OSError) as e:
            raise DeviceDisconnectedError(f"read failed: {e}") from None


def _pyserial_url(scheme: str, url: str, query: dict[str, str]) -> str:
    """What to hand to ``serial_for_url``: a device path, or the URL minus emacap's options."""
    parts = urlsplit(url)
    if scheme == "serial":
        path = parts.netloc + parts.path if parts.netloc else parts.path
        if not path:
            raise UsageError(f"{url}: no port (expected serial:///dev/ttyUSB0)")
        return path
    rest = urlencode({k: v for k, v in query.items() if k not in _OWN_OPTIONS})
    # Not urlunsplit: it drops the "//" of an empty netloc, and pyserial needs "loop://".
    return f"{parts.scheme}://{parts.netloc}{parts.path}" + (f"?{rest}" if rest else "")
