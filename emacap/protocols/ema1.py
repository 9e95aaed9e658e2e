"""The ``EMA1`` record stream: encoder and incremental decoder (see ``docs/protocol.md``).

This module knows nothing about sockets, ports or USB: :class:`Ema1Decoder` eats
bytes and yields frames and JSON messages, so the same codec serves TCP, serial,
USB and files. All integers are little-endian.

Data frame (``24 + 28 * n_channels`` bytes)::

    0   4s   magic b"EMA1"
    4   u16  n_channels (1..64)
    6   u16  flags (bit 0 SYNC, bit 1 CALIB; other bits reserved, ignored)
    8   u32  seq (+1 per frame, wraps at 2**32)
    12  u64  device_time_ns
    20  f32  n_channels x 7: x y z (mm) phi theta (deg) rms extra
    ..  u32  CRC-32 (zlib.crc32) of every byte before it

JSON message (``10 + L`` bytes): ``b"EMAJ"``, u16 L, L bytes of UTF-8 JSON (an
object), u32 CRC-32 of every byte before it.

Host commands are ASCII lines: ``INFO\\n``, ``START\\n``, ``STOP\\n``.
"""

from __future__ import annotations

import json
import struct
import sys
import zlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from functools import lru_cache
from itertools import repeat
from typing import Any

import numpy as np

from ..errors import UsageError
from ..model import FrameBlock, FrameFlag

__all__ = [
    "FRAME_MAGIC",
    "MESSAGE_MAGIC",
    "MAX_CHANNELS",
    "MAX_MESSAGE",
    "COMMANDS",
    "TCP_PORT",
    "USB_VID",
    "USB_PID",
    "USB_EP_OUT",
    "USB_EP_IN",
    "frame_size",
    "frame_dtype",
    "encode_frames",
    "encode_message",
    "encode_command",
    "Decoded",
    "Ema1Decoder",
    "CommandReader",
]

FRAME_MAGIC = b"EMA1"
MESSAGE_MAGIC = b"EMAJ"
MAX_CHANNELS = 64
MAX_MESSAGE = 0xFFFF  #: largest JSON payload (u16 length)
COMMANDS = ("INFO", "START", "STOP")
TCP_PORT = 7501
USB_VID = 0x1209
USB_PID = 0x0001
USB_EP_OUT = 0x01  #: bulk OUT: host commands
USB_EP_IN = 0x81  #: bulk IN: frames and messages

_HEADER = 20  # bytes before the channel data
_MSG_HEADER = 6  # magic + u16 length
_DEVICE_FLAGS = np.uint16(FrameFlag.SYNC | FrameFlag.CALIB)
#: frames checked per vectorized pass; bounds the work redone after a resync
_RUN = 4096
_SMALL = 16  # runs up to this many frames check their heads and seq in plain Python
_HALF = 1 << 31
_U32 = 0xFFFF_FFFF
#: zlib.crc32 of any bytes followed by their own CRC-32 (little-endian)
_CRC_RESIDUE = 0x2144DF1C
_new = object.__new__
#: the wire's little-endian dtypes are the model's native ones
_NATIVE = sys.byteorder == "little"
#: bytes that may appear in JSON text (everything but ASCII controls other than \t \n \r)
_JSON_BYTES = bytes([9, 10, 13]) + bytes(range(0x20, 0x100))
_MAGIC_U32 = int.from_bytes(FRAME_MAGIC, "little")
_HEAD_MASK = np.uint64(0xFFFF_FFFF_FFFF)  # magic and n_channels; not the flags


def frame_size(n_channels: int) -> int:
    """Bytes of one data frame of ``n_channels`` channels."""
    return _HEADER + 28 * n_channels + 4


@lru_cache(maxsize=MAX_CHANNELS)
def frame_dtype(n_channels: int) -> np.dtype:
    """Packed numpy structured dtype of one data frame (fields as in the module doc)."""
    return np.dtype(
        {
            "names": ["magic", "n_channels", "flags", "seq", "device_time_ns", "data", "crc"],
            "formats": ["S4", "<u2", "<u2", "<u4", "<u8", ("<f4", (n_channels, 7)), "<u4"],
            "offsets": [0, 4, 6, 8, 12, _HEADER, _HEADER + 28 * n_channels],
            "itemsize": frame_size(n_channels),
        }
    )


@lru_cache(maxsize=MAX_CHANNELS)
def _check_dtype(n_channels: int) -> np.dtype:
    """The fields the decoder checks first: bytes 0-7 as one u64, and the CRC."""
    size = frame_size(n_channels)
    return np.dtype({"names": ["head", "crc"], "formats": ["<u8", "<u4"],
                     "offsets": [0, size - 4], "itemsize": size})


def _crc_rows(raw: np.ndarray) -> list[int]:
    """CRC-32 of each row of a ``(n, size)`` uint8 array, excluding its last 4 bytes."""
    size = raw.shape[1]
    buf = memoryview(raw.reshape(-1))  # type: ignore[arg-type]
    crc = zlib.crc32
    return [crc(buf[o : o + size - 4]) for o in range(0, raw.size, size)]


def encode_frames(block: FrameBlock) -> bytes:
    """``EMA1`` data frames for every frame of ``block``, concatenated.

    ``seq`` is sent modulo 2**32; only the device flag bits (SYNC, CALIB) are sent.
    """
    ch = block.n_channels
    if not 1 <= ch <= MAX_CHANNELS:
        raise UsageError(f"EMA1 frames carry 1..{MAX_CHANNELS} channels, not {ch}")
    rec = np.zeros(len(block), frame_dtype(ch))
    rec["magic"] = FRAME_MAGIC
    rec["n_channels"] = ch
    rec["flags"] = block.flags & _DEVICE_FLAGS
    rec["seq"] = (block.seq & 0xFFFFFFFF).astype(np.uint32)
    rec["device_time_ns"] = block.device_time_ns.astype(np.uint64)
    rec["data"] = block.to_pos_array()
    if len(rec):
        rec["crc"] = _crc_rows(rec.view(np.uint8).reshape(len(rec), -1))
    return rec.tobytes()


def encode_message(obj: dict[str, Any]) -> bytes:
    """An ``EMAJ`` message carrying ``obj`` as compact UTF-8 JSON."""
    payload = json.dumps(obj, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    if len(payload) > MAX_MESSAGE:
        raise UsageError(f"EMA1 JSON message of {len(payload)} bytes exceeds {MAX_MESSAGE}")
    head = MESSAGE_MAGIC + struct.pack("<H", len(payload)) + payload
    return head + struct.pack("<I", zlib.crc32(head))


def encode_command(name: str) -> bytes:
    """The ASCII line of a host command (``INFO``, ``START`` or ``STOP``)."""
    if name not in COMMANDS:
        raise UsageError(f"unknown EMA1 command {name!r} (known: {', '.join(COMMANDS)})")
    return name.encode("ascii") + b"\n"


@dataclass
class Decoded:
    """What one :meth:`Ema1Decoder.feed` call produced, in stream order per kind.

    ``frames`` holds one block per run of frames with the same channel count
    (normally exactly one block, or none); ``messages`` the JSON objects.
    """

    frames: list[FrameBlock] = field(default_factory=list)
    messages: list[dict[str, Any]] = field(default_factory=list)

    @property
    def n_frames(self) -> int:
        return sum(len(b) for b in self.frames)


class Ema1Decoder:
    """Incremental ``EMA1`` decoder: bytes in, CRC-checked frames and messages out.

    After corruption it resynchronizes by scanning for the next magic and checking
    the candidate's CRC, so a byte flip, insertion or deletion costs only the
    record it falls in. It never yields a record whose CRC fails. It keeps at most
    one incomplete record between calls (``<= 10 + MAX_MESSAGE`` bytes).

    Counters (cumulative): ``frames``, ``messages``, ``crc_errors`` (candidate
    records whose CRC failed), ``bad_headers`` (a frame magic with a channel count
    outside 1..``max_channels``, rejected before anything is allocated for it,
    or a message magic followed by bytes that cannot be JSON text),
    ``bad_messages`` (CRC-valid messages that are not a JSON object),
    ``bytes_skipped`` (bytes not delivered in any record) and ``bytes_in``.

    ``seq`` is unwrapped across 2**32 to int64: each step is taken as the
    signed 32-bit difference to the previous frame, so a device restart shows as
    a backward jump, not as four billion lost frames.
    """

    def __init__(self, max_channels: int = MAX_CHANNELS) -> None:
        if not 1 <= max_channels <= MAX_CHANNELS:
            raise UsageError(f"max_channels must be 1..{MAX_CHANNELS}, not {max_channels}")
        self.max_channels = max_channels
        self.frames = 0
        self.messages = 0
        self.crc_errors = 0
        self.bad_headers = 0
        self.bad_messages = 0
        self.bytes_skipped = 0
        self.bytes_in = 0
        self._tail = b""
        self._last_raw_seq: int | None = None
        self._last_seq = 0

    @property
    def pending(self) -> int:
        """Bytes held back because the record they start is incomplete."""
        return len(self._tail)

    def reset(self) -> None:
        """Drop the incomplete record (after a reconnect); its bytes count as skipped.

        The seq unwrapping state is kept: the device counter keeps running.
        """
        self.bytes_skipped += len(self._tail)
        self._tail = b""

    def stats(self) -> dict[str, int]:
        return {
            "frames": self.frames,
            "messages": self.messages,
            "crc_errors": self.crc_errors,
            "bad_headers": self.bad_headers,
            "bad_messages": self.bad_messages,
            "bytes_skipped": self.bytes_skipped,
            "bytes_in": self.bytes_in,
        }

    # --- decoding -------------------------------------------------------------
    def feed(self, data: bytes | bytearray | memoryview) -> Decoded:
        """Decode as much as possible of the stream so far."""
        self.bytes_in += len(data)
        # The one copy per feed: the held-back partial record and the new bytes, in
        # a buffer of this call's own, which the frames it yields then view.
        buf = bytearray(self._tail)
        buf += data
        out = self._clean_frames(buf) if self.fast else None
        return out if out is not None else self._scan(buf)

    #: take :meth:`_clean_frames` when it applies (off only to test it against the scan)
    fast = True

    def _clean_frames(self, buf: bytearray) -> Decoded | None:
        """The common case in one pass: ``buf`` is whole frames of one channel count
        and perhaps the start of the next; None if it is anything else.

        What it yields, counts and keeps is exactly what :meth:`_scan` would.
        """
        end = len(buf)
        if end < 6 or not buf.startswith(FRAME_MAGIC):
            return None
        n = buf[4] | (buf[5] << 8)
        if not 1 <= n <= self.max_channels:
            return None
        size = frame_size(n)
        k = end // size
        whole = k * size
        rest = end - whole
        # what is left must be what the scan keeps: under 4 bytes, or a frame's start
        # that has not come whole (not a message, not a bad channel count)
        if rest >= 4 and not buf.startswith(FRAME_MAGIC, whole):
            return None
        if rest >= 6:
            n2 = buf[whole + 4] | (buf[whole + 5] << 8)
            if not 1 <= n2 <= self.max_channels or rest >= frame_size(n2):
                return None
        if not k:
            self._tail = bytes(buf)
            return Decoded()
        starts = range(0, whole, size)
        if k <= _SMALL:
            if not all(map(buf.startswith, repeat(_frame_head(n), k), starts)):
                return None
        else:  # a long run: one strided numpy pass over the heads
            head = np.frombuffer(buf, _check_dtype(n), count=k)["head"]
            if not ((head & _HEAD_MASK) == (_MAGIC_U32 | (n << 32))).all():
                return None
        mv = memoryview(buf)
        crc = zlib.crc32
        # the CRC-32 of a frame with its own CRC appended is a constant
        if [crc(mv[o : o + size]) for o in starts].count(_CRC_RESIDUE) != k:
            return None
        self._tail = bytes(mv[whole:])
        return Decoded([self._to_block(np.frombuffer(buf, frame_dtype(n), count=k))])

    def _scan(self, buf: bytearray) -> Decoded:
        """Records one by one, resynchronizing after anything that is not one."""
        end = len(buf)
        pos = 0
        runs: list[tuple[int, np.ndarray]] = []
        out = Decoded()
        while end - pos >= 4:
            if buf.startswith(FRAME_MAGIC, pos):
                step = self._frames_at(buf, pos, runs)
            elif buf.startswith(MESSAGE_MAGIC, pos):
                step = self._message_at(buf, pos, out.messages)
            else:
                nxt = _next_magic(buf, pos + 1)
                stop = end - 3 if nxt < 0 else nxt  # keep a possible partial magic
                self.bytes_skipped += stop - pos
                pos = stop
                continue
            if step == 0:  # incomplete record: wait for more bytes
                break
            pos += step
        self._tail = bytes(buf[pos:])
        out.frames = self._blocks(runs)
        return out

    def _skip_candidate(self) -> int:
        """A candidate record at this position is bad: resume scanning one byte later."""
        self.bytes_skipped += 1
        return 1

    def _frames_at(self, buf: bytearray, pos: int, runs: list[tuple[int, np.ndarray]]) -> int:
        """Decode a run of equal-size frames at ``pos``; bytes consumed (0: incomplete)."""
        avail = len(buf) - pos
        if avail < 6:
            return 0
        n = buf[pos + 4] | (buf[pos + 5] << 8)
        if not 1 <= n <= self.max_channels:
            self.bad_headers += 1
            return self._skip_candidate()
        size = frame_size(n)
        k = min(avail // size, _RUN)
        if k == 0:
            return 0
        head = np.frombuffer(buf, _check_dtype(n), count=k, offset=pos)
        aligned = (head["head"] & _HEAD_MASK) == (_MAGIC_U32 | (n << 32))
        m = int(aligned.argmin()) or k  # aligned[0] is True, so 0 means all are
        mv = memoryview(buf)
        crc = zlib.crc32
        want = head["crc"][:m].tolist()
        starts = range(pos, pos + m * size, size)
        ok = [crc(mv[o : o + size - 4]) == w for o, w in zip(starts, want, strict=True)]
        rows = np.frombuffer(buf, np.uint8, count=m * size, offset=pos).reshape(m, size)
        if all(ok):
            runs.append((n, rows))
            return m * size
        # A bad frame followed by an aligned frame is skipped whole, unless a magic
        # hides inside it (bytes were lost and another record starts early).
        bad = [i for i, g in enumerate(ok) if not g]
        cut = m
        for i in bad:
            start = pos + i * size
            if i == m - 1 or _next_magic(buf, start + 1, start + size) >= 0:
                cut = i
                break
        lo = 0
        for i in bad:
            if i >= cut:
                break
            if i > lo:
                runs.append((n, rows[lo:i]))
            lo = i + 1
            self.crc_errors += 1
            self.bytes_skipped += size
        if cut > lo:
            runs.append((n, rows[lo:cut]))
        if cut == m:
            return m * size
        self.crc_errors += 1
        self.bytes_skipped += 1
        return cut * size + 1

    def _message_at(self, buf: bytearray, pos: int, messages: list[dict[str, Any]]) -> int:
        """Decode a JSON message at ``pos``; bytes consumed (0: incomplete)."""
        avail = len(buf) - pos
        if avail < _MSG_HEADER:
            return 0
        length = buf[pos + 4] | (buf[pos + 5] << 8)
        total = _MSG_HEADER + length + 4
        body = buf[pos + _MSG_HEADER : pos + min(avail, _MSG_HEADER + length)]
        if body.translate(None, _JSON_BYTES):
            # Not JSON text: reject now rather than wait for up to 64 KiB of a bogus length.
            self.bad_headers += 1
            return self._skip_candidate()
        if avail < total:
            return 0
        (want,) = struct.unpack_from("<I", buf, pos + total - 4)
        if zlib.crc32(memoryview(buf)[pos : pos + total - 4]) != want:
            self.crc_errors += 1
            return self._skip_candidate()
        try:
            obj = json.loads(body.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            obj = None
        if not isinstance(obj, dict):
            self.bad_messages += 1
            self.bytes_skipped += total
            return total
        self.messages += 1
        messages.append(obj)
        return total

    def _blocks(self, runs: list[tuple[int, np.ndarray]]) -> list[FrameBlock]:
        """One FrameBlock per stretch of runs with the same channel count.

        Each run is ``(n_channels, (k, frame_size) uint8 rows)``.
        """
        blocks: list[FrameBlock] = []
        i = 0
        while i < len(runs):
            n = runs[i][0]
            j = i + 1
            while j < len(runs) and runs[j][0] == n:
                j += 1
            rows = np.concatenate([r for _, r in runs[i:j]])  # a copy: frees the input buffer
            i = j
            if len(rows):
                blocks.append(self._to_block(rows.reshape(-1).view(frame_dtype(n))))
        return blocks

    def _to_block(self, rec: np.ndarray) -> FrameBlock:
        """The frames of ``rec`` (records of :func:`frame_dtype`, in a buffer of their own)."""
        n = len(rec)
        self.frames += n
        data = rec["data"]
        flags = rec["flags"]
        np.bitwise_and(flags, _DEVICE_FLAGS, out=flags)  # the reserved bits; the buffer is ours
        seq = self._unwrap(rec["seq"])
        if not _NATIVE:
            return FrameBlock(seq, rec["device_time_ns"].astype(np.int64), np.zeros(n, np.int64),
                              data[:, :, 0:3], data[:, :, 3:5], data[:, :, 5], flags, data[:, :, 6])
        # Built without FrameBlock.__post_init__, whose checks cost more than decoding
        # a small feed: these are the model's dtypes and shapes (the tests check).
        block = _new(FrameBlock)
        block.__dict__.update(
            seq=seq,
            device_time_ns=rec["device_time_ns"].view(np.int64),
            host_time_ns=np.zeros(n, np.int64),
            positions=data[:, :, 0:3],
            angles=data[:, :, 3:5],
            rms=data[:, :, 5],
            flags=flags,
            extra=data[:, :, 6],
        )
        return block

    def _unwrap(self, raw: np.ndarray) -> np.ndarray:
        """u32 seq → int64, continuing from the previous frame (signed 32-bit steps)."""
        n = len(raw)
        if n <= _SMALL:
            vals = raw.tolist()
            first, last_raw = vals[0], vals[-1]
            up = vals == list(range(first, first + n))
        else:
            first, last_raw = int(raw[0]), int(raw[-1])
            up = last_raw - first == n - 1 and bool((np.diff(raw) == 1).all())
        if self._last_raw_seq is None:
            base = first
        else:
            base = self._last_seq + ((first - self._last_raw_seq + _HALF) & _U32) - _HALF
        if up:  # the usual: +1 each frame, no wrap inside
            seq = np.arange(base, base + n, dtype=np.int64)
        else:
            seq = np.empty(n, np.int64)
            seq[0] = base
            r = raw.astype(np.int64)
            np.subtract(r[1:], r[:-1], out=seq[1:])
            seq[1:] += _HALF
            seq[1:] &= _U32
            seq[1:] -= _HALF
            np.cumsum(seq, out=seq)
        self._last_raw_seq = last_raw
        self._last_seq = int(seq[-1])
        return seq


@lru_cache(maxsize=MAX_CHANNELS)
def _frame_head(n_channels: int) -> bytes:
    """The first 6 bytes of every frame of ``n_channels`` channels."""
    return FRAME_MAGIC + struct.pack("<H", n_channels)


def _next_magic(buf: bytes | bytearray, start: int, stop: int | None = None) -> int:
    """Index of the next ``EMA1``/``EMAJ`` at or after ``start`` (before ``stop``), or -1.

    A trailing ``EMA`` whose fourth byte has not arrived yet counts as a magic.
    """
    end = len(buf)
    i = buf.find(b"EMA", start, stop)
    while i >= 0:
        if i + 3 >= end or buf[i + 3] in (0x31, 0x4A):  # "1", "J"
            return i
        i = buf.find(b"EMA", i + 1, stop)
    return -1


class CommandReader:
    """Splits the host's byte stream into command lines (the device side of ``EMA1``).

    Lines longer than ``max_line`` bytes are discarded; ``\\r`` is ignored.
    """

    def __init__(self, max_line: int = 256) -> None:
        self.max_line = max_line
        self._buf = b""

    def feed(self, data: bytes) -> list[str]:
        buf = self._buf + data
        *lines, rest = buf.split(b"\n")
        self._buf = rest if len(rest) <= self.max_line else b""
        return [c for c in _decode_lines(lines, self.max_line) if c]


def _decode_lines(lines: Iterable[bytes], max_line: int) -> Iterable[str]:
    for line in lines:
        if len(line) <= max_line:
            yield line.replace(b"\r", b"").decode("ascii", "replace").strip()
