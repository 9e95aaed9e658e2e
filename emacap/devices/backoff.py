"""When to try reconnecting after a disconnect: exponential backoff with a deadline.

Shared by every backend that reconnects (EMA1 over serial, TCP and USB in
:mod:`emacap.devices.stream`; the NDI Wave client in :mod:`emacap.devices.ndiwave`).
The schedule knows nothing about sockets: the backend hands
:meth:`Backoff.attempt` its connect function (or asks :meth:`Backoff.due`, tries,
and reports :meth:`Backoff.failed` or :meth:`Backoff.succeeded`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from ..errors import DeviceDisconnectedError, DeviceError

__all__ = ["Backoff"]

log = logging.getLogger(__name__)

FIRST_S = 0.05  #: delay after the first failed attempt
MAX_S = 2.0  #: the delay doubles up to this


class Backoff:
    """The reconnect schedule of one connection.

    Parameters
    ----------
    url:
        The device URL, for error messages.
    give_up_s:
        Seconds after the disconnect at which :meth:`due` raises
        :class:`~emacap.errors.DeviceDisconnectedError` instead.
    """

    def __init__(self, url: str, give_up_s: float) -> None:
        self.url = url
        self.give_up_s = give_up_s
        self.reconnects = 0
        self._down_since: float | None = None
        self._next = 0.0
        self._delay = FIRST_S

    @property
    def down(self) -> bool:
        """The link is lost and not yet back."""
        return self._down_since is not None

    def lost(self) -> None:
        """The link just died: the first attempt is due at once."""
        self._down_since = self._next = time.monotonic()
        self._delay = FIRST_S

    def due(self) -> bool:
        """Whether an attempt is due now; raises once ``give_up_s`` have passed."""
        assert self._down_since is not None, "due() while connected"
        now = time.monotonic()
        if now - self._down_since > self.give_up_s:
            raise DeviceDisconnectedError(
                f"{self.url}: connection lost and not back after {self.give_up_s:g} s "
                f"({self.reconnects} reconnect(s) before)")
        return now >= self._next

    def wait_s(self) -> float:
        """Seconds until the next attempt is due (0 if it is due now)."""
        return max(0.0, self._next - time.monotonic())

    def failed(self) -> float:
        """An attempt failed: schedule the next one; returns the delay, s."""
        delay = self._delay
        self._next = time.monotonic() + delay
        self._delay = min(delay * 2, MAX_S)
        return delay

    def succeeded(self) -> None:
        """An attempt worked: count it."""
        self._down_since = None
        self.reconnects += 1

    def attempt(self, connect: Callable[[], object]) -> bool:
        """Call ``connect`` if an attempt is due; True if it reconnected.

        ``connect`` raises :class:`~emacap.errors.DeviceError` on failure and
        must leave nothing half open; the next attempt is then scheduled.
        """
        if not self.due():
            return False
        try:
            connect()
        except DeviceError as e:
            delay = self.failed()
            log.info("%s: reconnect failed (%s); next try in %.2f s", self.url, e, delay)
            return False
        self.succeeded()
        log.warning("%s: reconnected", self.url)
        return True
