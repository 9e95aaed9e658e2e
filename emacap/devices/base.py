"""The device interface every backend implements (after python-can's ``BusABC``).

A backend subclasses :class:`Device` and implements ``_open``, ``_close`` and
``_read_internal(timeout)``. The public methods (:meth:`Device.read`, iteration,
the context manager, :attr:`Device.stats`) live here and are not overridden, so
that seq-gap accounting, host time stamping and logging are the same for every
connection.
"""

from __future__ import annotations

import logging
import time
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ..errors import DeviceError, UsageError
from ..model import FrameBlock, FrameFlag

__all__ = ["Device", "DeviceInfo", "DeviceStats"]

log = logging.getLogger(__name__)


@dataclass
class DeviceInfo:
    """What a device says about itself.

    ``rate_hz`` is the nominal frame rate; ``sensor_names`` has one name per
    channel (``Ch1`` … when the device does not name them). ``sensor_roles``,
    where the device states them, has one :class:`~emacap.model.ChannelRole`
    value per channel (``"reference"``, ``"articulator"``, …; empty: the device
    does not say, the layout rule of :mod:`emacap.sensors` decides). ``frame``
    is the coordinate frame of the positions the device sends (a
    :class:`~emacap.recording_info.CoordinateFrame` value: ``"device"``, or
    ``"head"`` for a recorder's own head-corrected copy).
    """

    model: str = "unknown"
    serial: str = ""
    n_channels: int = 0
    rate_hz: float = 0.0
    sensor_names: list[str] = field(default_factory=list)
    sensor_roles: list[str] = field(default_factory=list)
    frame: str = "device"
    protocol: str = ""
    url: str = ""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class DeviceStats:
    """What a connection has delivered and lost so far.

    ``gaps`` counts places where seq jumped; ``frames_lost`` the frames missing
    at those places. ``crc_errors``, ``bad_headers`` (frame headers claiming an
    impossible channel count, message headers not followed by JSON text) and ``bytes_skipped`` come from the stream decoder;
    ``frames_rejected`` counts frames dropped because their channel count differs
    from the device's info; ``reconnects`` comes from transports that reconnect
    after a disconnect.
    """

    frames: int = 0
    blocks: int = 0
    gaps: int = 0
    frames_lost: int = 0
    crc_errors: int = 0
    bad_headers: int = 0
    bytes_skipped: int = 0
    frames_rejected: int = 0
    messages: int = 0
    reconnects: int = 0

    def to_dict(self) -> dict[str, int]:
        return asdict(self)


class Device(ABC):
    """An EMA source that yields :class:`~emacap.model.FrameBlock` s.

    Use as a context manager or call :meth:`open`/:meth:`close`. :meth:`read`
    returns the next block, or ``None`` when ``timeout`` (seconds) passes with
    no data. Iteration yields blocks until a finite source (a replay) ends or the
    device is closed.
    """

    def __init__(self, url: str = "", **options: Any) -> None:
        self.url = url
        self.options = options
        self.stats = DeviceStats()
        self._info = DeviceInfo(url=url)
        self._is_open = False
        self._ended = False
        self._last_seq: int | None = None

    # --- what a backend implements ---------------------------------------
    @abstractmethod
    def _open(self) -> None:
        """Connect, query the device's info into ``self._info`` and start streaming."""

    @abstractmethod
    def _close(self) -> None:
        """Stop streaming and release the connection. Must be safe to call twice."""

    @abstractmethod
    def _read_internal(self, timeout: float | None) -> FrameBlock | None:
        """Return the next block, or ``None`` on timeout.

        A finite source calls :meth:`_end_of_stream` and returns ``None`` when
        it has nothing more.
        """

    # --- the public interface ---------------------------------------------
    @property
    def info(self) -> DeviceInfo:
        return self._info

    @property
    def is_open(self) -> bool:
        return self._is_open

    @property
    def ended(self) -> bool:
        """A finite source has delivered everything it had."""
        return self._ended

    def open(self) -> Device:
        if not self._is_open:
            self._open()
            self._is_open = True
            log.info("opened %s: %s", self.url, self._info)
        return self

    def close(self) -> None:
        if self._is_open:
            self._is_open = False
            self._close()
            log.info("closed %s: %s", self.url, self.stats)

    def read(self, timeout: float | None = None) -> FrameBlock | None:
        """The next block of frames, or ``None`` after ``timeout`` seconds without data."""
        if not self._is_open:
            raise DeviceError(f"{self.url or type(self).__name__}: device is not open")
        block = self._read_internal(timeout)
        if block is None or len(block) == 0:
            return None
        self._account(block)
        return block

    def __iter__(self) -> Iterator[FrameBlock]:
        while self._is_open and not self._ended:
            block = self.read(timeout=0.5)
            if block is not None:
                yield block

    def __enter__(self) -> Device:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "open" if self._is_open else "closed"
        return f"<{type(self).__name__} {self.url!r} {state}>"

    # --- helpers for backends ---------------------------------------------
    def _option(self, key: str, default: Any = None, kind: type = str) -> Any:
        """Option ``key``: the keyword argument, else the URL query, else ``default``.

        Converted to ``kind``; a bad value raises UsageError naming the option.
        """
        if key not in self.options:
            from .url import parse_device_url

            return parse_device_url(self.url).option(key, default, kind) if self.url else default
        value = self.options[key]
        if kind is bool and isinstance(value, str):
            return value.lower() in ("1", "true", "yes", "on")
        try:
            return kind(value)
        except (TypeError, ValueError):
            raise UsageError(f"{self.url}: option {key}={value!r} is not a valid "
                             f"{kind.__name__}") from None

    def _end_of_stream(self) -> None:
        self._ended = True

    def _account(self, block: FrameBlock) -> None:
        """Count frames and seq gaps (across blocks too), flag GAP_BEFORE, stamp host time."""
        if not block.host_time_ns.any():
            block.host_time_ns = np.full(len(block), time.monotonic_ns(), np.int64)
        seq = block.seq
        prev = np.empty(len(seq), np.int64)
        prev[1:] = seq[:-1]
        prev[0] = seq[0] - 1 if self._last_seq is None else self._last_seq
        jump = seq - prev
        gap_at = np.flatnonzero(jump > 1)
        if gap_at.size:
            if not block.flags.flags.writeable:
                block.flags = block.flags.copy()
            block.flags[gap_at] |= np.uint16(FrameFlag.GAP_BEFORE)
            self.stats.gaps += int(gap_at.size)
            self.stats.frames_lost += int((jump[gap_at] - 1).sum())
            log.warning("%s: %d frame(s) lost before seq %d", self.url, int(jump[gap_at[0]] - 1),
                        int(seq[gap_at[0]]))
        self._last_seq = int(seq[-1])
        self.stats.frames += len(block)
        self.stats.blocks += 1
