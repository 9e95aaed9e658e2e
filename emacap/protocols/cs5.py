"""Carstens cs5recorder's real-time interface: a codec over bytes, no sockets.

Written from a public third-party client (optispeech2's ``CarstensDataSource.cs``),
not from a Carstens document, and not yet checked against a recorder
(``docs/protocol.md``, "cs5recorder real-time interface").

The client sends ASCII command lines ending in ``\\n`` (``sprepare``, ``sstart``,
``sstop``, ``data``, ``exit``). The recorder answers each with a *text reply*
or, for ``data``, one binary *data struct*; on connect it sends a text reply
(``200 Welcome…``) unasked.

A text reply is one or more status lines ``NNN-text`` (more follow) ending with
``NNN text`` (or a bare ``NNN``); lines may end in ``\\r\\n``. Its status is the
code of the *final* line, read as a number, never by prefix (a ``200-…``
line followed by ``500 busy`` is a 500). Some replies then carry a text
payload ended by a line holding only ``.``.

Where a payload follows is not trusted to a list of commands; :class:`Cs5Parser`
decides on the bytes after a final status line (the reply is *pending* until then):

1. if a ``data`` struct is due next, the reply had no payload (a client sends
   ``data`` only once the reply before is complete, so this is a reply whose
   payload it stopped waiting for);
2. if another reply is due and the bytes begin a status line (three digits, then
   a space, ``-`` or the line end), the reply had no payload;
3. if they are text (printable ASCII, tab, CR, LF) up to and including a line
   holding only ``.``, they are its payload, taken verbatim (no dot un-stuffing,
   which the description does not mention);
4. if a byte that is not text comes first, the reply had no payload;
5. else it stays pending: the client ends it with :meth:`Cs5Parser.finish`
   once the link has been quiet long enough.

So a payload whose first line looks like a status line is misread only when
the client has already sent its next command. Where a struct is due, only bytes
that begin a status line and are text up to their line end are taken for a
reply (a struct whose ``cnt`` reads ``DDD `` in ASCII, above 5.4·10⁸, would be
misread); anything else is a struct. Where a reply is due, bytes that begin no
status line are skipped and counted.

The data struct, little-endian, 3,120 bytes, for 24 channels and 9 transmitters
(:data:`DATA_DTYPE`)::

    u32 cnt, sweepNr
    f32 dataS[24][9], dataC[24][9]    amplitudes
    f32 TaxDist                       head-correction fit distance
    u32 ampOK, posOK, SensIsRef       one bit per channel
    u32 reserved[6]
    f32 pos[24][7], head[24][7]       x y z (mm) phi theta (deg) rms extra

``head`` is the recorder's own head-corrected copy of ``pos``.
"""

from __future__ import annotations

import re
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ..errors import FormatError
from ..model import FrameBlock

__all__ = [
    "DEFAULT_PORT", "STRUCT_CHANNELS", "STRUCT_TX", "DATA_DTYPE", "DATA_SIZE",
    "Reply", "DataStruct", "Cs5Parser", "encode_command", "encode_reply",
    "decode_structs", "plausible", "channel_bits", "channel_mask", "structs_to_block",
    "block_to_structs", "recorder_state", "rate_from_reply", "read_replies",
]

#: The TCP port cs5recorder's real-time interface listens on.
DEFAULT_PORT = 30303
STRUCT_CHANNELS = 24  #: channels in every data struct (an AG501 uses 16 of them)
STRUCT_TX = 9  #: transmitters in every data struct

DATA_DTYPE = np.dtype([
    ("cnt", "<u4"), ("sweep", "<u4"),
    ("data_s", "<f4", (STRUCT_CHANNELS, STRUCT_TX)),
    ("data_c", "<f4", (STRUCT_CHANNELS, STRUCT_TX)),
    ("tax_dist", "<f4"),
    ("amp_ok", "<u4"), ("pos_ok", "<u4"), ("sens_is_ref", "<u4"),
    ("reserved", "<u4", (6,)),
    ("pos", "<f4", (STRUCT_CHANNELS, 7)),
    ("head", "<f4", (STRUCT_CHANNELS, 7)),
])
DATA_SIZE = DATA_DTYPE.itemsize
assert DATA_SIZE == 3120

#: No status or payload line is longer than this; a longer one is not text.
MAX_LINE = 4096
#: No payload is longer than this.
MAX_PAYLOAD = 1 << 16
_MAX_POSITION_MM = 1e5  # a plausible struct holds no larger coordinate
_MAX_SWEEP = 1 << 20  # nor a larger sweep number

_STATUS = re.compile(rb"[0-9]{3}[ \-\r\n]")
_TEXT = bytes([9, 10, 13, *range(32, 127)])
_PAYLOAD_END = re.compile(rb"(?:^|\n)\.\r?\n")
_BITS = np.uint32(1) << np.arange(STRUCT_CHANNELS, dtype=np.uint32)
_HIGH_BITS = np.uint32(~((1 << STRUCT_CHANNELS) - 1) & 0xFFFFFFFF)


@dataclass
class Reply:
    """One text reply.

    ``code`` is the final status line's code, ``text`` its text; ``lines`` holds
    every status line as received (no line end); ``payload`` is the text payload
    (lines joined by ``\\n``, the ``.`` line left out) or ``None``; ``offset``
    the stream offset of its first byte.
    """

    code: int
    text: str
    lines: list[str] = field(default_factory=list)
    payload: str | None = None
    offset: int = 0

    @property
    def ok(self) -> bool:
        return 200 <= self.code < 300

    @property
    def status_line(self) -> str:
        return f"{self.code} {self.text}".rstrip()


@dataclass(frozen=True)
class DataStruct:
    """One data struct as received (``DATA_SIZE`` bytes) and its stream offset."""

    data: bytes = field(repr=False)
    offset: int = 0


def encode_command(command: str) -> bytes:
    """A command line, e.g. ``encode_command("data") == b"data\\n"``."""
    return command.encode("ascii") + b"\n"


def encode_reply(code: int, text: str, payload: str | None = None,
                 more: Sequence[tuple[int, str]] = ()) -> bytes:
    """A text reply: ``more`` continuation lines (code, text), the final line, the payload."""
    out = [f"{c:03d}-{t}\r\n" for c, t in more]
    out.append(f"{code:03d} {text}\r\n")
    if payload is not None:
        out += [line + "\r\n" for line in payload.split("\n")] if payload else []
        out.append(".\r\n")
    return "".join(out).encode("ascii")


def _is_text(data: bytes | bytearray) -> bool:
    return not bytes(data).translate(None, _TEXT)


class Cs5Parser:
    """Turns the bytes from cs5recorder into :class:`Reply` s and :class:`DataStruct` s.

    Fed in pieces of any size, it gives the same items (tested). The client
    tells it each command it sends (:meth:`sent`), since what is due next (a
    reply or a struct) decides how bytes are read; the welcome is due on connect.

    Attributes
    ----------
    bytes_skipped : int
        Bytes that began no reply or struct where one was due, and partial
        answers dropped by :meth:`discard`.
    """

    def __init__(self, source: str = "cs5") -> None:
        self.source = source
        self._buf = bytearray()
        self._pos = 0  # stream offset of self._buf[0]
        self._due: deque[str] = deque(["reply"])  # the welcome
        self._pending: Reply | None = None
        self.bytes_skipped = 0
        #: stream offset of the first byte skipped or discarded (None: none so far)
        self.first_skipped: int | None = None

    @property
    def buffered(self) -> int:
        return len(self._buf)

    @property
    def pending(self) -> Reply | None:
        """A reply whose final status line has come, not yet known to carry a payload."""
        return self._pending

    @property
    def due(self) -> tuple[str, ...]:
        """What is due next, in order: ``"reply"`` or ``"struct"`` per outstanding command."""
        return tuple(self._due)

    def sent(self, command: str) -> None:
        """The client sent ``command``: its answer (a struct for ``data``) is now due."""
        self._due.append("struct" if command.strip() == "data" else "reply")

    def finish(self) -> Reply | None:
        """The link has gone quiet: the pending reply ends without a payload."""
        reply, self._pending = self._pending, None
        return reply

    def discard(self) -> int:
        """Drop the bytes buffered (a struct cut short, and the answer it began); their count."""
        n = len(self._buf)
        self._skipped(self._pos, n)
        self._pos += n
        self._buf.clear()
        if n and self._pending is None and self._due:
            self._due.popleft()
        return n

    def reset(self) -> None:
        """Forget everything buffered and due (a resynchronisation)."""
        self.discard()
        self._pending = None
        self._due.clear()

    def feed(self, data: bytes) -> list[Reply | DataStruct]:
        """Append bytes; every reply and struct now complete, in stream order."""
        self._buf += data
        out: list[Reply | DataStruct] = []
        start = 0
        while True:
            step = self._pending_step(start) if self._pending is not None else self._step(start)
            if step is None:
                break
            start, item = step
            if item is not None:
                out.append(item)
        del self._buf[:start]
        self._pos += start
        return out

    # --- the state machine ---------------------------------------------------
    def _pending_step(self, start: int) -> tuple[int, Reply | None] | None:
        """Bytes after a final status line: its payload, or the next answer (rules 1-5)."""
        buf = self._buf
        head = bytes(buf[start:start + 4])
        if not head:
            return None
        if self._due and self._due[0] == "struct":
            return start, self._close()  # rule 1
        if self._due:
            if len(head) == 4 and _STATUS.match(head):
                return start, self._close()  # rule 2
            if len(head) < 4 and head.isdigit():
                return None  # may still begin a status line
        chunk = bytes(buf[start:start + MAX_PAYLOAD])
        n_text = len(chunk) - len(chunk.lstrip(_TEXT))
        m = _PAYLOAD_END.search(chunk, 0, n_text)
        if m is not None:  # rule 3
            reply = self._close()
            body = chunk[:m.start()].decode("ascii").split("\n") if m.start() else []
            reply.payload = "\n".join(line.rstrip("\r") for line in body)
            return start + m.end(), reply
        if n_text < len(chunk) or n_text >= MAX_PAYLOAD:
            return start, self._close()  # rule 4
        return None  # rule 5: wait

    def _close(self) -> Reply:
        reply, self._pending = self._pending, None
        assert reply is not None
        return reply

    def _step(self, start: int) -> tuple[int, Reply | DataStruct | None] | None:
        """From ``start`` between answers: status lines, a struct, or a skipped byte."""
        buf = self._buf
        if len(buf) - start < 4:
            return None
        if _STATUS.match(buf, start):
            end = self._status_lines(start)
            if end == _NEED:
                return None
            if end != _NOT_TEXT:
                return end, None  # a reply is pending from here on
        if self._due and self._due[0] == "struct":
            if len(buf) - start < DATA_SIZE:
                return None
            self._due.popleft()
            return start + DATA_SIZE, DataStruct(bytes(buf[start:start + DATA_SIZE]),
                                                 self._pos + start)
        self._skipped(self._pos + start, 1)  # nothing begins here
        return start + 1, None

    def _skipped(self, offset: int, n: int) -> None:
        if n and self.first_skipped is None:
            self.first_skipped = offset
        self.bytes_skipped += n

    def _status_lines(self, start: int) -> int:
        """The end of a reply's status lines from ``start`` (the reply is then pending),
        ``_NEED`` (more bytes), or ``_NOT_TEXT`` (no reply begins at ``start``)."""
        buf = self._buf
        lines: list[str] = []
        at = start
        while at - start <= MAX_PAYLOAD:
            nl = buf.find(b"\n", at, at + MAX_LINE)
            line = bytes(buf[at:nl if nl >= 0 else at + MAX_LINE])
            if not _is_text(line) or (nl < 0 and len(line) >= MAX_LINE):
                return _NOT_TEXT
            if nl < 0:
                return _NEED
            text = line.rstrip(b"\r").decode("ascii")
            lines.append(text)
            at = nl + 1
            m = _FINAL.match(text)
            if m:  # the status is this line's code, whatever the lines before said
                if self._due:
                    self._due.popleft()
                self._pending = Reply(int(m.group(1)), m.group(2) or "", lines, None, self._pos + start)
                return at
        return _NOT_TEXT


_NEED, _NOT_TEXT = -1, -2
_FINAL = re.compile(r"([0-9]{3})(?: (.*)|$)")


def read_replies(data: bytes, commands: Sequence[str] = (),
                 source: str | None = None) -> list[Reply | DataStruct]:
    """Every reply and struct of a complete exchange (a capture, a test script).

    ``data`` is what came after connecting; ``commands`` what a client sent, each
    once the answer before was complete, as :mod:`emacap.devices.cs5` does (a
    pending reply followed by a status line is taken as ended by the quiet a
    client waits for, and so is one followed by binary bytes). Bytes left over or skipped raise
    :class:`~emacap.errors.FormatError` with the offset of the first of them.
    """
    parser = Cs5Parser(source or "cs5")
    todo = list(commands)[::-1]
    items: list[Reply | DataStruct] = []
    for i in range(len(data)):
        if not parser.due and not parser.buffered and (
                parser.pending is None or _STATUS.match(data, i) or not _is_text(data[i:i + 1])):
            last = parser.finish()
            items += [last] if last is not None else []
            if todo:
                parser.sent(todo.pop())
        items += parser.feed(data[i:i + 1])
    last = parser.finish()
    items += [last] if last is not None else []
    if parser.buffered or parser.bytes_skipped:
        raise FormatError(f"{parser.buffered} byte(s) left over, {parser.bytes_skipped} "
                          "skipped: not a complete cs5recorder exchange", source,
                          parser.first_skipped if parser.bytes_skipped else parser._pos)
    return items


# --- data structs ------------------------------------------------------------
def decode_structs(buf: bytes | bytearray | memoryview, source: str | None = None,
                   offset: int = 0) -> np.ndarray:
    """``(n,)`` :data:`DATA_DTYPE` records over ``n`` consecutive structs (no copy).

    A length that is no multiple of :data:`DATA_SIZE` raises
    :class:`~emacap.errors.FormatError` naming the offset of the cut struct.
    """
    n, rest = divmod(len(buf), DATA_SIZE)
    if rest:
        raise FormatError(f"data struct cut short: {rest} of {DATA_SIZE} bytes", source,
                          offset + n * DATA_SIZE)
    return np.frombuffer(buf, DATA_DTYPE, count=n)


def plausible(recs: np.ndarray) -> np.ndarray:
    """``(n,)`` bool: the struct could be real: no channel bits above 24, a sweep
    number below 2²⁰, coordinates below 100 m.

    A struct read at a shifted offset fails this nearly always (tested for
    shifts of 1 to 2,000 bytes): its masks or its sweep number are then bits of floats.
    """
    masks = np.stack([recs["amp_ok"], recs["pos_ok"], recs["sens_is_ref"]], axis=1)
    ok = ~(masks & _HIGH_BITS).any(axis=1) & (recs["sweep"] < _MAX_SWEEP)
    for name in ("pos", "head"):
        xyz = recs[name][:, :, :3]
        with np.errstate(invalid="ignore"):
            ok &= ~(np.abs(xyz) > _MAX_POSITION_MM).any(axis=(1, 2))
    return ok


def channel_bits(mask: np.ndarray, n_channels: int = STRUCT_CHANNELS) -> np.ndarray:
    """``(..., n_channels)`` bool of a u32 channel mask (bit ``i`` = channel ``i``)."""
    return (np.asarray(mask, np.uint32)[..., None] & _BITS[:n_channels]) != 0


def channel_mask(bits: np.ndarray) -> np.ndarray:
    """The u32 mask of ``(..., ch)`` bool channel bits (``ch`` ≤ 24)."""
    b = np.asarray(bits, bool)
    return (b * _BITS[:b.shape[-1]]).sum(axis=-1, dtype=np.uint32)


def structs_to_block(recs: np.ndarray, seq: np.ndarray, n_channels: int, rate_hz: float,
                     frame: str = "device", host_time_ns: np.ndarray | None = None,
                     flags: np.ndarray | None = None) -> FrameBlock:
    """Data structs as a :class:`FrameBlock` of their first ``n_channels`` channels.

    ``frame="head"`` takes the ``head`` copy, else ``pos``. A channel whose
    ``posOK`` bit is clear gets NaN positions (its angles, rms and extra are
    kept as sent). ``device_time_ns`` is ``seq / rate_hz`` (the struct carries
    no time).
    """
    values = np.array(recs["head" if frame == "head" else "pos"][:, :n_channels, :])
    values[:, :, :3][~channel_bits(recs["pos_ok"], n_channels)] = np.nan
    seq = np.asarray(seq, np.int64)
    n = len(recs)
    return FrameBlock(
        seq=seq,
        device_time_ns=np.round(seq * (1e9 / rate_hz)).astype(np.int64),
        host_time_ns=np.zeros(n, np.int64) if host_time_ns is None else host_time_ns,
        positions=values[:, :, 0:3], angles=values[:, :, 3:5], rms=values[:, :, 5],
        flags=np.zeros(n, np.uint16) if flags is None else flags, extra=values[:, :, 6],
    )


def block_to_structs(block: FrameBlock, cnt: np.ndarray, sweep: int,
                     head: np.ndarray | None = None, references: Sequence[int] = (),
                     tax_dist: float = 0.0) -> np.ndarray:
    """``(n,)`` :data:`DATA_DTYPE` records of a block (what a recorder would send).

    ``head`` is the ``(n, ch, 7)`` head-corrected copy (default: ``pos``);
    ``posOK`` and ``ampOK`` are set for channels with finite positions,
    ``SensIsRef`` for ``references``. Amplitudes are left zero.
    """
    n, ch = len(block), block.n_channels
    if ch > STRUCT_CHANNELS:
        raise ValueError(f"{ch} channels do not fit a data struct of {STRUCT_CHANNELS}")
    recs = np.zeros(n, DATA_DTYPE)
    recs["cnt"] = np.asarray(cnt, np.int64) & 0xFFFFFFFF
    recs["sweep"] = sweep
    recs["tax_dist"] = tax_dist
    pos = block.to_pos_array()
    recs["pos"][:, :ch] = pos
    recs["head"][:, :ch] = pos if head is None else head
    ok = channel_mask(block.valid())
    recs["pos_ok"] = ok
    recs["amp_ok"] = ok
    refs = np.zeros(ch, bool)
    refs[list(references)] = True
    recs["sens_is_ref"] = channel_mask(refs)
    return recs


# --- what replies say ----------------------------------------------------------
_STATE = re.compile(r"\brs(Off|Preparing|Prepared|[A-Z][A-Za-z]*)\b")
_RATE = re.compile(r"(?i)(?:SamplingFrequencyHz|sampling\s*rate|rate)\s*[=:]?\s*"
                   r"([0-9]+(?:\.[0-9]+)?)|\b([0-9]+(?:\.[0-9]+)?)\s*Hz\b")


def _reply_text(reply: Reply) -> str:
    return "\n".join([*reply.lines, reply.payload or ""])


def recorder_state(reply: Reply) -> str | None:
    """The recorder state a reply names (``rsOff``, ``rsPreparing``, ``rsPrepared``, …)."""
    m = _STATE.search(_reply_text(reply))
    return None if m is None else "rs" + m.group(1)


def rate_from_reply(reply: Reply) -> float | None:
    """A sampling rate (Hz) a reply names (``SamplingFrequencyHz=250``, ``250 Hz``), if any."""
    for m in _RATE.finditer(_reply_text(reply)):
        rate = float(m.group(1) or m.group(2))
        if 0 < rate <= 10000:
            return rate
    return None
