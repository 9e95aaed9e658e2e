"""The device interface every backend implements (after python-can's ``BusABC``).

A backend subclasses :class:`Device` and implements ``_open``, ``_close`` and
``_read_internal(timeout)``. The public methods (:meth:`Device.read`, iteration,
the context manager, :attr:`Device.stats`) live here and are not overridden, so
that seq-gap accounting, host time stamping and logging are the same for every
connection.

A frame counter that lies is caught here too, once for every backend (see
:meth:`Device._account` and ``docs/devices.md``, "Counter faults"): a ``seq``
that stands still or repeats, or goes back twice within ``RESTART_SPACING_S``,
makes ``seq`` count frames in arrival order from then on, with gaps from host
time; a single unflagged backwards jump is a device restart (``CLOCK_JUMP``,
seq continues upwards). A backwards jump the backend itself flags
``CLOCK_JUMP`` (``follow://`` starting the next file at 0) is intentional and
kept as it is.
"""

from __future__ import annotations

import logging
import os
import time
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ..errors import DeviceError, UsageError
from ..model import FrameBlock, FrameFlag
from ..sensors import SensorLayout, decide_layout

__all__ = ["Device", "DeviceInfo", "DeviceStats", "counter_step"]

log = logging.getLogger(__name__)

#: A pause in arrival: no frame for this long, s, and at least ARRIVAL_PAUSE_PERIODS
#: nominal periods. Only after a pause may a seq counted in arrival order get a gap
#: (and a device restart one): bursts of late frames (a loaded host, TCP catching up)
#: make no gaps, at the price that a shorter dropout is not filled in.
ARRIVAL_PAUSE_S = 0.25
ARRIVAL_PAUSE_PERIODS = 10
#: Two backwards jumps of seq closer than this (frames at the nominal rate) are not
#: device restarts but a counter not to be trusted, s.
RESTART_SPACING_S = 1.0
_CLOCK_JUMP = np.uint16(FrameFlag.CLOCK_JUMP)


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

    def layout(self, given: SensorLayout | str | os.PathLike[str] | None = None) -> SensorLayout:
        """The layout of this device's channels by the one rule,
        :func:`emacap.sensors.decide_layout`: ``given`` (a lab's layout) if any,
        else the device's names and stated roles."""
        names: list[str] | int = self.sensor_names or self.n_channels
        return decide_layout(names, layout=given, roles=self.sensor_roles,
                             source=self.url or self.model, name=self.model or "device")


@dataclass
class DeviceStats:
    """What a connection has delivered and lost so far.

    ``gaps`` counts places where seq jumped; ``frames_lost`` the frames missing
    at those places. ``crc_errors``, ``bad_headers`` (frame headers claiming an
    impossible channel count, message headers not followed by JSON text) and ``bytes_skipped`` come from the stream decoder;
    ``frames_rejected`` counts frames dropped because their channel count differs
    from the device's info; ``reconnects`` comes from transports that reconnect
    after a disconnect.

    ``counter_faults`` counts the times the device's frame counter stood still,
    repeated or went back (unless the backend flagged that ``CLOCK_JUMP``
    itself); ``counter_restarts`` those of them taken as a device restart
    (``CLOCK_JUMP``, seq continues upwards). ``seq_source`` is ``"device"``
    while seq is the device's counter (plus the offset of any restart), and
    ``"arrival"`` once seq counts frames in arrival order (``docs/devices.md``).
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
    counter_faults: int = 0
    counter_restarts: int = 0
    seq_source: str = "device"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def counter_step(stats: DeviceStats, faults_before: int = 0,
                 restarts_before: int = 0) -> dict[str, Any] | None:
    """The provenance parameters of a recording whose seq is not (all) the device's own.

    ``None`` when seq is the device's counter and it made no fault since
    ``faults_before``; else the parameters of a ``device_seq`` step: where seq
    came from, why, and the counts (since the ``*_before`` counts).
    """
    faults = stats.counter_faults - faults_before
    if stats.seq_source == "device" and faults <= 0:
        return None
    if stats.seq_source == "arrival":
        note = ("seq from arrival order at the nominal rate (gaps from host time): the "
                "device's frame counter stood still, repeated or went back")
    else:
        note = ("the device's frame counter went back (a device restart): CLOCK_JUMP there, "
                "seq continued upwards")
    return {"seq_source": stats.seq_source, "note": note, "counter_faults": faults,
            "counter_restarts": stats.counter_restarts - restarts_before}


class Device(ABC):
    """An EMA source that yields :class:`~emacap.model.FrameBlock` s.

    Use as a context manager or call :meth:`open`/:meth:`close`. :meth:`read`
    returns the next block, or ``None`` when ``timeout`` (seconds) passes with
    no data. Iteration yields blocks until a finite source (a replay) ends or the
    device is closed.
    """

    #: The URL query options this backend reads (all of them, inherited ones too);
    #: any other option in its URL is refused. ``None``: not checked (a backend that
    #: hands the rest of its URL on, as pyserial's ``socket://``, or one from outside).
    URL_OPTIONS: tuple[str, ...] | None = None

    def __init__(self, url: str = "", **options: Any) -> None:
        self.url = url
        self.options = options
        known = self._url_options()
        if url and known is not None:
            from .url import check_url_options

            check_url_options(url, known)
        self.stats = DeviceStats()
        self._info = DeviceInfo(url=url)
        self._is_open = False
        self._ended = False
        self._last_seq: int | None = None  # the last seq delivered
        self._last_raw: int | None = None  # the last seq as the backend gave it
        self._last_host_ns = 0
        self._seq_offset = 0  # added to the backend's seq since a device restart
        self._restart_at: int | None = None  # frame index of the last restart taken
        self._anchor: tuple[int, float] = (0, 0.0)  # arrival order: (host ns, seq) on time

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
    def _url_options(self) -> tuple[str, ...] | None:
        """The query options this URL may carry (:attr:`URL_OPTIONS`; a backend may decide by URL)."""
        return self.URL_OPTIONS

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
        """Check and count seq (across blocks too), flag GAP_BEFORE, stamp host time.

        While the backend's seq rises it is kept (plus the offset of a device
        restart); where it stands still, repeats or goes back, :meth:`_checked_seq`
        decides. Gaps are counted on the seq delivered.
        """
        if not block.host_time_ns.any():
            block.host_time_ns = np.full(len(block), time.monotonic_ns(), np.int64)
        raw = block.seq
        rising = len(raw) < 2 or bool((raw[1:] > raw[:-1]).all())
        if rising and (self._last_raw is None or raw[0] > self._last_raw) \
                and self.stats.seq_source == "device":
            seq = raw + self._seq_offset if self._seq_offset else raw
        else:
            seq = self._checked_seq(block)
        self._last_raw = int(raw[-1])
        block.seq = seq
        prev = np.empty(len(seq), np.int64)
        prev[1:] = seq[:-1]
        prev[0] = seq[0] - 1 if self._last_seq is None else self._last_seq
        jump = seq - prev
        gap_at = np.flatnonzero(jump > 1)
        if gap_at.size:
            self._flag(block, gap_at, np.uint16(FrameFlag.GAP_BEFORE))
            self.stats.gaps += int(gap_at.size)
            self.stats.frames_lost += int((jump[gap_at] - 1).sum())
            log.warning("%s: %d frame(s) lost before seq %d", self.url, int(jump[gap_at[0]] - 1),
                        int(seq[gap_at[0]]))
        self._last_seq = int(seq[-1])
        self._last_host_ns = int(block.host_time_ns[-1])
        self.stats.frames += len(block)
        self.stats.blocks += 1

    @staticmethod
    def _flag(block: FrameBlock, at: Any, bit: np.uint16) -> None:
        if not block.flags.flags.writeable:
            block.flags = block.flags.copy()
        block.flags[at] |= bit

    # --- counter faults ----------------------------------------------------
    def _pause_s(self) -> float:
        rate = self._info.rate_hz
        return max(ARRIVAL_PAUSE_S, ARRIVAL_PAUSE_PERIODS / rate) if rate > 0 else ARRIVAL_PAUSE_S

    def _checked_seq(self, block: FrameBlock) -> np.ndarray:
        """The seq to deliver for a block where the backend's seq does not rise.

        A backwards step the backend flagged ``CLOCK_JUMP`` is its own (kept); an
        unflagged backwards step at least ``RESTART_SPACING_S`` after the last
        restart is a device restart: ``CLOCK_JUMP``, seq continues at the last + 1
        (plus a gap if host time shows a pause); anything else (seq stands still,
        repeats, goes back again soon) makes seq count frames in arrival order
        from that frame on, for good.
        """
        raw, host = block.seq, block.host_time_ns
        out = np.empty(len(raw), np.int64)
        if self.stats.seq_source == "arrival":
            assert self._last_seq is not None
            out[:] = self._arrival_seq(host, self._last_seq, self._last_host_ns)
            return out
        prev_raw = np.empty(len(raw), np.int64)
        prev_raw[1:] = raw[:-1]
        prev_raw[0] = raw[0] - 1 if self._last_raw is None else self._last_raw
        offset, start = self._seq_offset, 0
        rate = self._info.rate_hz
        spacing = max(1, round(RESTART_SPACING_S * rate)) if rate > 0 else 100
        for i in np.flatnonzero(raw <= prev_raw).tolist():
            out[start:i] = raw[start:i] + offset
            last = int(out[i - 1]) if i else self._last_seq
            last_host = int(host[i - 1]) if i else self._last_host_ns
            assert last is not None  # a step needs a frame before it
            start = i
            if block.flags[i] & _CLOCK_JUMP:  # the backend starts over on purpose
                offset = 0
                continue
            frame = self.stats.frames + i
            went_back = bool(raw[i] < prev_raw[i])
            if went_back and (self._restart_at is None or frame - self._restart_at >= spacing):
                gap = 0
                if rate > 0 and host[i] - last_host > self._pause_s() * 1e9:
                    # as in arrival order: the frames after the pause up to the block's
                    # end may be a burst that catches up
                    behind = (int(host[-1]) - last_host) * rate / 1e9 - (len(raw) - i)
                    gap = max(0, round(behind)) if behind > self._pause_s() * rate else 0
                offset = last + 1 + gap - int(raw[i])
                self._flag(block, i, _CLOCK_JUMP)
                self._restart_at = frame
                self.stats.counter_faults += 1
                self.stats.counter_restarts += 1
                log.warning("%s: the device's frame counter went back from %d to %d (a device "
                            "restart?): CLOCK_JUMP, seq continues at %d", self.url,
                            int(prev_raw[i]), int(raw[i]), last + 1 + gap)
                continue
            self.stats.counter_faults += 1
            self.stats.seq_source = "arrival"
            self._anchor = (last_host, float(last))
            why = f"went back again within {RESTART_SPACING_S:g} s" if went_back else "stood still"
            log.warning(
                "%s: the device's frame counter %s (%d after %d, at seq %d): from here on seq "
                "counts frames in arrival order at the nominal %g Hz, with a gap only where no "
                "frame came for over %g s", self.url, why, int(raw[i]), int(prev_raw[i]), last,
                rate, self._pause_s())
            out[i:] = self._arrival_seq(host[i:], last, last_host)
            return out
        out[start:] = raw[start:] + offset
        self._seq_offset = offset
        return out

    def _arrival_seq(self, host: np.ndarray, last_seq: int, last_host: int) -> np.ndarray:
        """seq in arrival order after ``last_seq`` (delivered at host ns ``last_host``).

        Each frame is the one before + 1. Host time is held against the nominal
        rate on a line through an earlier frame (``self._anchor``): after a pause
        (no frame for :meth:`_pause_s`), if the frames up to the next pause or the
        block's end are still more than that long behind the line, a gap of as
        many frames as they are behind goes before the pause's first frame (so a
        late burst that catches up makes none). Frames ahead of the line keep at
        most that lead; a lag without a pause is forgiven (a device a little
        slower than nominal makes no gaps).
        """
        m = len(host)
        seq = last_seq + 1 + np.arange(m, dtype=np.int64)
        rate = self._info.rate_hz
        if not rate > 0:
            return seq
        per_ns = rate / 1e9
        pause_s = self._pause_s()
        limit = pause_s * rate  # frames
        dt = np.diff(host, prepend=last_host)
        pauses = set(np.flatnonzero(dt > pause_s * 1e9).tolist())
        t0, s0 = self._anchor
        edges = sorted({0, m, *pauses})
        add = 0
        for a, b in zip(edges[:-1], edges[1:], strict=True):
            end = b - 1
            if a in pauses:
                behind = s0 + (int(host[end]) - t0) * per_ns - float(seq[end] + add)
                if behind > limit:
                    add += round(behind)
            seq[a:b] += add
            behind = s0 + (int(host[end]) - t0) * per_ns - float(seq[end])
            if behind > 0 or behind < -limit:
                t0, s0 = int(host[end]), float(seq[end]) + min(0.0, max(-limit, behind))
        self._anchor = (t0, s0)
        return seq
