"""Opening a TCP connection to a device, with the one error message for a refusal.

``connect_tcp`` is what a TCP backend calls to connect (or reconnect): Nagle
off, since commands and answers are small and latency matters. Used by
:mod:`emacap.devices.cs5`; ``tcp.py`` and ``ndiwave.py`` hold the same few
lines and can take it.
"""

from __future__ import annotations

import socket

from ..errors import DeviceNotAvailableError

__all__ = ["connect_tcp"]


def connect_tcp(url: str, address: tuple[str, int], timeout: float) -> socket.socket:
    """A connected socket with ``TCP_NODELAY``; :class:`DeviceNotAvailableError` naming
    ``url`` and the address if the connection cannot be made within ``timeout`` s."""
    try:
        sock = socket.create_connection(address, timeout=timeout)
    except OSError as e:
        raise DeviceNotAvailableError(f"{url}: cannot connect to {address[0]}:{address[1]}: "
                                      f"{e.strerror or e}") from None
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock
