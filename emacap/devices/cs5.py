"""Carstens cs5recorder real-time client: ``cs5://host[:30303]?channels=16&frame=device``.

The protocol (:mod:`emacap.protocols.cs5`, ``docs/protocol.md``) is known only
from a public third-party client and has not been checked on a recorder yet.

On open the client reads the welcome (a status other than 2xx, read from the
final status line, is a :class:`~emacap.errors.DeviceError`), sends
``sprepare`` until the recorder says ``rsPrepared`` (or names no state), with
``sweep=1`` also ``sstart``, and polls ``data`` until it has a first struct.
A reader thread then polls ``data`` (one command outstanding at a time) every
``poll`` s, faster than the sweep rate, and keeps each new sample once:

* ``cnt`` read as a running sample counter (``cnt=counter``): a sample is new
  when (cnt, sweepNr) changes, ``seq`` = cnt unwrapped (a skipped cnt is a seq
  gap; a counter that goes back, a new sweep's, continues seq by one with
  ``CLOCK_JUMP``);
* ``cnt`` read as a constant (``cnt=constant``): a sample is new when anything
  but cnt changes, ``seq`` counts new samples (a skipped sample is invisible;
  after a reconnect seq moves on by the host time that passed);
* ``cnt=auto`` (default): the first three distinct structs decide: ``cnt``
  the same in all of them → constant, else counter
  (:attr:`Cs5Device.cnt_reading`).

Each sample becomes one frame: ``pos`` (or ``head`` with ``frame=head``) of
the first ``channels`` channels as x y z phi theta rms extra, NaN positions
where the ``posOK`` bit is clear, ``device_time_ns`` = seq / rate,
``host_time_ns`` = when the struct arrived. :attr:`DeviceInfo.sensor_roles`
comes from the first struct's ``SensIsRef`` bits, :attr:`DeviceInfo.frame`
from ``frame``.

Options (keyword arguments win over URL query options):

``channels``  channels of the device, 1–24 (default 16, an AG501); the struct's others are ignored
``rate``      Hz (default: what a reply names, e.g. ``SamplingFrequencyHz=250``, else 250)
``frame``     ``device`` (``pos``, default) or ``head`` (the recorder's head-corrected copy)
``cnt``       ``auto`` (default), ``counter`` or ``constant``
``poll``      seconds between polls (default a quarter of a sample)
``sweep``     1: ``sstart`` on open, ``sstop`` on close (default 0)
``timeout``   seconds for each handshake reply and the first struct (default 2)
``quiet``     seconds of silence after which a reply has no payload, or a partial
              struct is cut short (default 0.1)
``reconnect``, ``reconnect_timeout``, ``stall_timeout``
              as for :mod:`emacap.devices.ndiwave` (defaults 1, 30 s, 2 s): a
              ``data`` unanswered for ``stall_timeout`` is a dead link.

Counted in :attr:`Device.stats`: ``messages`` (text replies while polling),
``bad_headers`` (answers to ``data`` that were no usable struct: text, cut
short, implausible), ``bytes_skipped`` (their bytes and any stray bytes),
``reconnects``. After an implausible struct (a shifted stream) the client
stops polling until the link is quiet, drops what it holds and polls afresh.
"""

from __future__ import annotations

import logging
import queue
import select
import socket
import struct
import threading
import time
from collections import deque
from typing import Any

import numpy as np

from ..errors import (
    DeviceDisconnectedError,
    DeviceError,
    DeviceTimeoutError,
    UsageError,
)
from ..model import FrameBlock, FrameFlag
from ..protocols.cs5 import (
    DEFAULT_PORT,
    STRUCT_CHANNELS,
    Cs5Parser,
    DataStruct,
    Reply,
    channel_bits,
    decode_structs,
    encode_command,
    plausible,
    rate_from_reply,
    recorder_state,
    structs_to_block,
)
from .backoff import Backoff
from .base import Device
from .tcplink import connect_tcp
from .url import parse_device_url

__all__ = ["Cs5Device", "Sequencer"]

log = logging.getLogger(__name__)

_RECV_BYTES = 1 << 16
_CNT = struct.Struct("<II")
_DISTINCT = 3  # structs that decide cnt=auto
_PREPARE_RETRY_S = 0.1


class Sequencer:
    """Which polled structs are new samples, and their seq (module docstring).

    ``reading`` is ``"counter"`` or ``"constant"``; ``rate_hz`` serves the
    host-time estimate after a reconnect (constant reading).
    """

    def __init__(self, reading: str, rate_hz: float) -> None:
        self.reading = reading
        self.rate_hz = rate_hz
        self.repeats = 0
        self._key: object = None
        self._seq: int | None = None
        self._cnt = 0
        self._arrival = 0
        self._resumed = False

    def resumed(self) -> None:
        """The link came back: the next new sample may follow a gap."""
        self._resumed = True

    def next(self, raw: bytes, arrival_ns: int) -> tuple[int, int] | None:
        """(seq, flags) of a new sample, or None for a repeat."""
        cnt, _sweep = _CNT.unpack_from(raw)
        key = raw[:8] if self.reading == "counter" else raw[4:]
        if key == self._key:
            self.repeats += 1
            return None
        flags = 0
        if self._seq is None:
            seq = cnt if self.reading == "counter" else 0
        elif self.reading == "counter":
            step = (cnt - self._cnt) & 0xFFFFFFFF
            if 0 < step < 1 << 31:
                seq = self._seq + step
            else:  # the counter went back (a new sweep, a restarted recorder)
                seq, flags = self._seq + 1, int(FrameFlag.CLOCK_JUMP)
        elif self._resumed:
            seq = self._seq + max(1, round((arrival_ns - self._arrival) * self.rate_hz / 1e9))
        else:
            seq = self._seq + 1
        self._key, self._seq, self._cnt, self._arrival = key, seq, cnt, arrival_ns
        self._resumed = False
        return seq, flags


def decide_reading(structs: list[bytes]) -> str:
    """cnt=auto: ``"constant"`` if distinct structs all carry the same cnt, else ``"counter"``."""
    cnts = {_CNT.unpack_from(s)[0] for s in structs}
    return "constant" if len(structs) > 1 and len(cnts) == 1 else "counter"


class Cs5Device(Device):
    """cs5recorder's real-time interface as a :class:`Device`."""

    URL_OPTIONS = ("channels", "rate", "frame", "cnt", "poll", "sweep", "timeout", "quiet",
                   "reconnect", "stall_timeout", "reconnect_timeout")

    def __init__(self, url: str, **options: Any) -> None:
        super().__init__(url, **options)
        parsed = parse_device_url(url)
        if not parsed.host:
            raise UsageError(f"{url}: no host (expected cs5://host[:{DEFAULT_PORT}])")
        self._address = (parsed.host, parsed.port or DEFAULT_PORT)
        self._n = int(self._option("channels", 16, int))
        if not 1 <= self._n <= STRUCT_CHANNELS:
            raise UsageError(f"{url}: option channels={self._n} must be 1..{STRUCT_CHANNELS}")
        self._rate: float | None = self._option("rate", None, float)
        if self._rate is not None and not 0 < self._rate <= 10000:
            raise UsageError(f"{url}: option rate={self._rate:g} must be in (0, 10000] Hz")
        self._frame = str(self._option("frame", "device"))
        if self._frame not in ("device", "head"):
            raise UsageError(f"{url}: option frame={self._frame!r} must be device or head")
        self._reading = str(self._option("cnt", "auto"))
        if self._reading not in ("auto", "counter", "constant"):
            raise UsageError(f"{url}: option cnt={self._reading!r} must be auto, counter "
                             "or constant")
        self._poll_s: float | None = self._option("poll", None, float)
        self._sweep = bool(self._option("sweep", False, bool))
        self._timeout = float(self._option("timeout", 2.0, float))
        self._quiet_s = float(self._option("quiet", 0.1, float))
        self._reconnect = bool(self._option("reconnect", True, bool))
        self._stall_timeout = float(self._option("stall_timeout", 2.0, float))
        self._backoff = Backoff(url, float(self._option("reconnect_timeout", 30.0, float)))
        self._sock: socket.socket | None = None
        self._parser = Cs5Parser(url)
        self._items: deque[Reply | DataStruct] = deque()
        self._counted: Reply | None = None
        self._skipped_seen = 0
        self._arrived = 0
        self._samples: queue.Queue[tuple[bytes, int, int, int] | BaseException] = queue.Queue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._failed: BaseException | None = None
        self._seq = Sequencer("counter", 250.0)
        self._early_repeats = 0  # repeats while cnt=auto decides
        self.cnt_reading = ""
        """How cnt was read: ``"counter"`` or ``"constant"`` (set by :meth:`open`)."""
        self.recorder_state: str | None = None
        """The state the last ``sprepare`` reply named (``rsPrepared``…)."""

    @property
    def repeats(self) -> int:
        """Polled structs dropped as repeats of the sample before."""
        return self._seq.repeats + self._early_repeats

    # --- connection --------------------------------------------------------
    def _open(self) -> None:
        self._stop.clear()
        self._samples, self._failed = queue.Queue(), None
        rate = self._connect()
        self._info.rate_hz = rate
        try:
            first = self._first_structs()
        except BaseException:
            self._drop_socket()
            raise
        self.cnt_reading = self._reading if self._reading != "auto" else decide_reading(
            [raw for raw, _ in first])
        self._seq = Sequencer(self.cnt_reading, rate)
        refs = channel_bits(decode_structs(first[0][0])[0]["sens_is_ref"], self._n)
        self._info.model = "Carstens AG501 (cs5recorder)"
        self._info.protocol = "cs5recorder"
        self._info.n_channels = self._n
        self._info.sensor_names = [f"Ch{i + 1}" for i in range(self._n)]
        self._info.sensor_roles = ["reference" if r else "articulator" for r in refs]
        self._info.frame = self._frame
        for raw, arrived in first:
            self._take(raw, arrived)
        log.info("%s: cnt read as a %s", self.url, self.cnt_reading)
        self._thread = threading.Thread(target=self._run, name="cs5-poll", daemon=True)
        self._thread.start()

    def _connect(self) -> float:
        """Connect, read the welcome, prepare (and start a sweep); the rate, Hz."""
        self._sock = connect_tcp(self.url, self._address, self._timeout)
        self._parser, self._items, self._counted = Cs5Parser(self.url), deque(), None
        self._skipped_seen = 0
        try:
            rates = [rate_from_reply(self._reply("the welcome"))]
            deadline = time.monotonic() + self._timeout
            while True:
                self._command("sprepare")
                reply = self._reply("the answer to 'sprepare'")
                rates.append(rate_from_reply(reply))
                self.recorder_state = recorder_state(reply)
                if self.recorder_state in (None, "rsPrepared"):
                    break
                if time.monotonic() > deadline:
                    raise DeviceTimeoutError(f"{self.url}: recorder still "
                                             f"{self.recorder_state} after {self._timeout:g} s")
                self._stop.wait(_PREPARE_RETRY_S)
            if self._sweep:
                self._command("sstart")
                self._reply("the answer to 'sstart'")
        except BaseException:
            self._drop_socket()
            raise
        named = [r for r in rates if r]
        return self._rate or (named[-1] if named else 250.0)

    def _first_structs(self) -> list[tuple[bytes, int]]:
        """The first struct, and with cnt=auto the first few distinct ones."""
        want = _DISTINCT if self._reading == "auto" else 1
        got: list[tuple[bytes, int]] = []
        deadline = time.monotonic() + self._timeout
        while len(got) < want:
            if time.monotonic() > deadline:
                if got:
                    break
                raise DeviceTimeoutError(f"{self.url}: no data struct within "
                                         f"{self._timeout:g} s of sprepare")
            raw = self._poll()
            if raw is not None and got and raw == got[-1][0]:
                self._early_repeats += 1
            elif raw is not None:
                got.append((raw, self._arrived))
            self._stop.wait(self._poll_interval())
        return got

    def _close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(self._timeout + self._stall_timeout)
            if self._thread.is_alive():
                return  # still in a connect: leave the socket to it
            self._thread = None
        if self._sock is None:
            return
        try:
            if self._sweep:
                self._command("sstop")
            self._command("exit")
            self._sock.shutdown(socket.SHUT_WR)  # FIN, not RST, as for the NDI Wave
            end = time.monotonic() + self._quiet_s
            while self._receive(end - time.monotonic()):
                pass
        except (DeviceError, OSError):
            pass
        self._drop_socket()

    def _drop_socket(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    # --- exchanges ---------------------------------------------------------
    def _command(self, command: str) -> None:
        assert self._sock is not None
        try:
            self._sock.sendall(encode_command(command))
        except OSError as e:
            raise DeviceDisconnectedError(f"{self.url}: sending {command!r} failed: {e}") from None
        self._parser.sent(command)

    def _receive(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for bytes and parse them; False if none came."""
        assert self._sock is not None
        ready, _, _ = select.select([self._sock], [], [], max(0.0, timeout))
        if not ready:
            return False
        try:
            data = self._sock.recv(_RECV_BYTES)
        except OSError as e:
            raise DeviceDisconnectedError(f"{self.url}: connection lost: {e}") from None
        if not data:
            raise DeviceDisconnectedError(f"{self.url}: cs5recorder closed the connection")
        self._arrived = time.monotonic_ns()
        self._items.extend(self._parser.feed(data))
        self._count_skipped()
        return True

    def _count_skipped(self) -> None:
        self.stats.bytes_skipped += self._parser.bytes_skipped - self._skipped_seen
        self._skipped_seen = self._parser.bytes_skipped

    def _reply(self, what: str) -> Reply:
        """The next text reply (its payload, if any, read); a non-2xx status raises."""
        deadline = time.monotonic() + self._timeout
        last = time.monotonic()
        while True:
            while self._items:
                item = self._items.popleft()
                if isinstance(item, Reply):
                    return self._checked(item, what)
            pending = self._parser.pending
            now = time.monotonic()
            if pending is not None and (not pending.ok or now - last >= self._quiet_s):
                return self._checked(self._parser.finish() or pending, what)
            if now > deadline:
                raise DeviceTimeoutError(f"{self.url}: no {what} within {self._timeout:g} s")
            if self._receive(min(deadline - now, self._quiet_s)):
                last = time.monotonic()

    def _checked(self, reply: Reply, what: str) -> Reply:
        if not reply.ok:
            lines = " / ".join(reply.lines)
            raise DeviceError(f"{self.url}: cs5recorder refused ({what}): status {reply.code} "
                              f"in {lines!r}")
        return reply

    def _poll(self) -> bytes | None:
        """Send ``data`` and return its struct; None if the answer was unusable (counted)."""
        self._settle()
        self._command("data")
        deadline = time.monotonic() + self._stall_timeout
        last = time.monotonic()
        while True:
            while self._items:
                item = self._items.popleft()
                if isinstance(item, DataStruct):
                    if plausible(decode_structs(item.data, self.url, item.offset))[0]:
                        return item.data
                    self.stats.bad_headers += 1
                    log.warning("%s: implausible data struct at offset %d; resynchronising",
                                self.url, item.offset)
                    self._resync()
                    return None
                if item is not self._counted:
                    self._text_answer(item)
                    return None
            if self._parser.pending is not None and self._parser.pending is not self._counted:
                self._text_answer(self._parser.pending)
                return None
            now = time.monotonic()
            if self._parser.buffered and self._parser.pending is None \
                    and now - last >= self._quiet_s:
                n = self._parser.discard()
                self._count_skipped()
                self.stats.bad_headers += 1
                log.warning("%s: data struct cut short (%d bytes); polling again", self.url, n)
                return None
            if now > deadline:
                raise DeviceTimeoutError(f"{self.url}: no answer to 'data' within "
                                         f"{self._stall_timeout:g} s")
            if self._stop.is_set():
                return None
            if self._receive(min(deadline - now, self._quiet_s, 0.05)):
                last = time.monotonic()

    def _settle(self) -> None:
        """Let a pending reply (a text answer) take its payload, for at most ``quiet`` s:
        once ``data`` is sent, the parser takes none (``protocols/cs5.py``, rule 1)."""
        end = time.monotonic() + self._quiet_s
        while self._parser.pending is not None:
            if not self._receive(end - time.monotonic()):
                self._parser.finish()

    def _text_answer(self, reply: Reply) -> None:
        self._counted = reply
        self.stats.messages += 1
        self.stats.bad_headers += 1
        log.warning("%s: 'data' answered by text: %s", self.url, reply.status_line)

    def _resync(self) -> None:
        """Read until the link is quiet, then drop everything: the next poll starts clean."""
        end = time.monotonic() + self._stall_timeout
        while time.monotonic() < end and self._receive(self._quiet_s):
            pass
        self._items.clear()
        self._parser.reset()
        self._count_skipped()

    # --- the reader thread -------------------------------------------------
    def _poll_interval(self) -> float:
        return self._poll_s if self._poll_s is not None else 0.25 / self._info.rate_hz \
            if self._info.rate_hz else 0.001

    def _run(self) -> None:
        try:
            next_poll = time.monotonic()
            while not self._stop.is_set():
                if self._sock is None:
                    if self._backoff.attempt(self._connect):
                        self.stats.reconnects = self._backoff.reconnects
                        self._seq.resumed()
                    else:
                        self._stop.wait(min(0.05, self._backoff.wait_s()))
                    continue
                self._stop.wait(max(0.0, next_poll - time.monotonic()))
                next_poll = max(next_poll + self._poll_interval(), time.monotonic())
                try:
                    raw = self._poll()
                except DeviceTimeoutError as e:
                    self._link_lost(e)
                    continue
                except DeviceDisconnectedError as e:
                    self._link_lost(e)
                    continue
                if raw is not None:
                    self._take(raw, self._arrived)
        except BaseException as e:  # noqa: BLE001 - handed to the reading thread
            self._samples.put(e)

    def _link_lost(self, why: DeviceError) -> None:
        self._drop_socket()
        if not self._reconnect or self._stop.is_set():
            raise why
        log.warning("%s: %s; reconnecting", self.url, why)
        self._backoff.lost()

    def _take(self, raw: bytes, arrived_ns: int) -> None:
        got = self._seq.next(raw, arrived_ns)
        if got is not None:
            self._samples.put((raw, got[0], got[1], arrived_ns))

    def _read_internal(self, timeout: float | None) -> FrameBlock | None:
        if self._failed is not None:
            raise self._failed
        try:
            first = self._samples.get(timeout=timeout)
        except queue.Empty:
            return None
        items = [first]
        while not isinstance(items[-1], BaseException):
            try:
                items.append(self._samples.get_nowait())
            except queue.Empty:
                break
        samples = [s for s in items if not isinstance(s, BaseException)]
        last = items[-1]
        if isinstance(last, BaseException):
            self._failed = last  # raised by the next read, after the frames before it
            if not samples:
                raise last
        recs = decode_structs(b"".join(s[0] for s in samples), self.url)
        return structs_to_block(
            recs, np.array([s[1] for s in samples], np.int64), self._n, self._info.rate_hz,
            self._frame, host_time_ns=np.array([s[3] for s in samples], np.int64),
            flags=np.array([s[2] for s in samples], np.uint16))
