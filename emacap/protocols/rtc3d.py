"""The NDI Wave real-time protocol (RTC3D): a codec over bytes, no sockets.

Every packet is big-endian::

    u32 size        total packet length in bytes, header included
    u32 type        0 error, 1 command/ok, 2 XML, 3 data frame, 4 no data, 5 C3D file
    payload         size - 8 bytes: ASCII for types 0, 1, 2, 4

A data frame's payload is a list of components::

    u32 component count
    per component:
        u32 component size   bytes of this component, its 20-byte header included
        u32 component type   1 3D, 2 analog, 3 force, 4 6D, 5 event
        u32 frame            the Wave's frame counter
        u64 timestamp        microseconds
        data                 6D: u32 n_tools, then n_tools x
                             (f32 q0, qx, qy, qz, x, y, z (mm), u32 error)

Quirks of real captures (``tests/data/ndi_wave``, from ematoblender) that the
decoder copes with, content before header:

* *legacy layout*: ``rtc3d_df.bin`` has no component count or component size;
  the component type, frame, timestamp and tools follow the outer header
  directly, and its size field is 4 less than the packet's real length;
* *bare payload*: ``rtc3d_streamdf*.bin`` hold a data frame's payload without the
  outer header (component count 1, component size 504), which reads as the
  header words ``1, 504``; :func:`read_capture` accepts it;
* *garbage*: ``rtc3d_b.bin`` is structurally plausible but its floats are
  misaligned. Every tracked tool must carry a unit quaternion and finite,
  in-range values, so such a frame is rejected, never returned.

Type-5 packets (C3D files) are not accepted: they are binary, so a false header
inside garbage could not be told from a real one, and the Wave sends them only
on request.

A data frame's true length is computed from its content (tool counts,
component sizes). The size field is only accepted when it agrees with that, or
is 4 short (the legacy quirk). After a header that does not validate, the
decoder scans forward byte by byte and counts what it skipped, as the EMA1
decoder does.

Missing tools (not tracked) are reported by the Wave as all seven values zero,
NaN, or huge sentinel values (NDI's ``BAD_FLOAT`` is -3.697314e28); all of
these become NaN. A tool with such markers in only some of its values is
corruption.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..errors import FormatError
from ..model import FrameBlock

__all__ = [
    "DEFAULT_PORT",
    "PacketType",
    "COMPONENT_6D",
    "MAX_PACKET",
    "Packet",
    "Frame6D",
    "encode_packet",
    "encode_command",
    "encode_data_frame",
    "parse_data_frame",
    "Rtc3dDecoder",
    "read_capture",
    "quaternion_to_angles",
    "angles_to_quaternion",
    "iter_frames",
    "frames_to_block",
    "block_to_frames",
]


class PacketType:
    """Outer packet types of RTC3D."""

    ERROR = 0
    COMMAND = 1
    XML = 2
    DATA = 3
    NO_DATA = 4
    C3D = 5


_TEXT_TYPES = (PacketType.ERROR, PacketType.COMMAND, PacketType.XML, PacketType.NO_DATA)
# C3D files (type 5) are binary and cannot be validated; a client only gets one when
# it asks (emacap never does), so in a stream a type-5 header is taken for garbage
_KNOWN_TYPES = (*_TEXT_TYPES, PacketType.DATA)
COMPONENT_6D = 4
_COMPONENT_TYPES = range(1, 6)

#: The TCP port the Wave's real-time server listens on.
DEFAULT_PORT = 3030

#: No packet may be longer than this; a size field above it is corruption.
MAX_PACKET = 1 << 20
#: No data frame carries more tools than this (the Wave has 16 sensor ports).
MAX_TOOLS = 64
_MAX_COMPONENTS = 16

_Buf = bytes | bytearray | memoryview
_HEADER = struct.Struct(">II")
_COMP_HEADER = struct.Struct(">IIIQ")  # size, type, frame, timestamp µs
_LEGACY_HEADER = struct.Struct(">IIQI")  # type, frame, timestamp µs, n_tools
_U32 = struct.Struct(">I")
_TOOL = np.dtype([("f", ">f4", (7,)), ("error", ">u4")])  # q0 qx qy qz x y z, error

_SENTINEL = 1e10  # |value| above this is a "not tracked" marker, not a measurement
_MAX_POSITION_MM = 1e4  # the Wave's field is < 1 m; anything up to the sentinel is corrupt
_QUAT_TOLERANCE = 1e-2  # float32 unit quaternions are good to ~1e-6
_TEXT_BYTES = bytes([0, 9, 10, 13, *range(32, 127)])  # what a text packet may contain


@dataclass(frozen=True)
class Frame6D:
    """One 6D component: the pose of every tool at one Wave frame.

    Attributes
    ----------
    frame : int
        The Wave's u32 frame counter.
    timestamp_us : int
        Device time of the frame, microseconds.
    quaternions : (n_tools, 4) float32
        Orientation q0, qx, qy, qz (scalar first) of each tool in the Wave's
        frame; NaN for tools not tracked.
    positions : (n_tools, 3) float32
        x, y, z in mm in the Wave's frame; NaN for tools not tracked.
    error : (n_tools,) float32
        The Wave's per-tool error word (0 when the fit is good); NaN when not tracked.
    """

    frame: int
    timestamp_us: int
    quaternions: np.ndarray
    positions: np.ndarray
    error: np.ndarray

    @property
    def n_tools(self) -> int:
        return int(self.positions.shape[0])


@dataclass(frozen=True)
class Packet:
    """One decoded RTC3D packet.

    ``offset`` is the packet's first byte in the stream; ``frames`` holds the 6D
    components of a data frame (empty for other types).
    """

    type: int
    payload: bytes
    offset: int = 0
    frames: tuple[Frame6D, ...] = field(default=())

    @property
    def text(self) -> str:
        """The payload of a text packet (error, command/ok, XML), NULs stripped."""
        return self.payload.decode("ascii", "replace").rstrip("\x00")


# --- encoding ----------------------------------------------------------------
def encode_packet(ptype: int, payload: bytes) -> bytes:
    """A packet: header (size including itself, type) and payload."""
    return _HEADER.pack(len(payload) + _HEADER.size, ptype) + payload


def encode_command(text: str, ptype: int = PacketType.COMMAND) -> bytes:
    """A text packet, e.g. ``encode_command("streamframes frequency:100")``."""
    return encode_packet(ptype, text.encode("ascii"))


def encode_data_frame(frames: Iterable[Frame6D]) -> bytes:
    """A data-frame packet (standard layout) carrying the given 6D components.

    NaN tools are sent as all zeros, as the Wave sends missing tools.
    """
    comps = []
    for f in frames:
        tools = np.zeros(f.n_tools, _TOOL)
        vals = np.concatenate([f.quaternions, f.positions], axis=1)
        ok = np.isfinite(vals).all(axis=1)
        tools["f"][ok] = vals[ok]
        tools["error"][ok] = np.nan_to_num(f.error[ok]).astype(np.uint32)
        body = _U32.pack(f.n_tools) + tools.tobytes()
        comps.append(
            _COMP_HEADER.pack(_COMP_HEADER.size + len(body), COMPONENT_6D, f.frame & 0xFFFFFFFF,
                              f.timestamp_us) + body
        )
    return encode_packet(PacketType.DATA, _U32.pack(len(comps)) + b"".join(comps))


# --- decoding a data frame ---------------------------------------------------
def _tools(buf: _Buf, start: int, n: int, frame: int, ts: int,
           where: tuple[str | None, int]) -> Frame6D:
    raw = np.frombuffer(buf, _TOOL, count=n, offset=start)
    vals = raw["f"].astype(np.float32)
    err = raw["error"].astype(np.float32)
    absv = np.abs(vals)
    marker = ~(absv <= _SENTINEL)  # NaN, inf and sentinels; no FP warnings on NaN
    # a tool that is not tracked is marked as a whole; a marker in only some
    # of its values is corruption
    missing = marker.all(axis=1) | (absv == 0).all(axis=1)
    checked = np.asarray(~marker.any(axis=1))
    q = np.where(checked[:, None], vals[:, :4], 0).astype(np.float64)
    norm = np.sqrt(np.einsum("ij,ij->i", q, q))
    partial = ~missing & ~checked
    bad_q = checked & ~missing & (np.abs(norm - 1.0) > _QUAT_TOLERANCE)
    bad_p = checked & ~missing & (absv[:, 4:] > _MAX_POSITION_MM).any(axis=1)
    bad = partial | bad_q | bad_p
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        if partial[i]:
            what = f"values {vals[i].tolist()} mix measurements with not-tracked markers"
        elif bad_q[i]:
            what = f"quaternion norm {norm[i]:.4g} is not 1"
        else:
            what = f"position {vals[i, 4:].tolist()} mm out of range"
        raise FormatError(
            f"RTC3D 6D frame {frame}: tool {i}: {what} (corrupt or misaligned data)",
            where[0], where[1] + start + i * _TOOL.itemsize,
        )
    if missing.any():
        vals[missing] = np.nan
        err[missing] = np.nan
    return Frame6D(frame, ts, vals[:, :4].copy(), vals[:, 4:].copy(), err)


_NEED_MORE = -1


def _standard_length(buf: _Buf, start: int, end: int) -> int | None:
    """Length of a standard-layout payload at ``buf[start:end]``, or None if it is not one.

    Checks the component count, every component's size and type, and for 6D
    components that the size matches the tool count. Returns ``_NEED_MORE``
    when everything so far is consistent but a component header lies beyond
    ``end``.
    """
    if end - start < 4:
        return _NEED_MORE
    (count,) = _U32.unpack_from(buf, start)
    if not 1 <= count <= _MAX_COMPONENTS:
        return None
    pos = start + 4
    for _ in range(count):
        if end - pos < _COMP_HEADER.size + 4:
            return _NEED_MORE
        size, ctype, _frame, _ts = _COMP_HEADER.unpack_from(buf, pos)
        if ctype not in _COMPONENT_TYPES or not _COMP_HEADER.size <= size <= MAX_PACKET:
            return None
        if ctype == COMPONENT_6D:
            (n,) = _U32.unpack_from(buf, pos + _COMP_HEADER.size)
            if n > MAX_TOOLS or size != _COMP_HEADER.size + 4 + n * _TOOL.itemsize:
                return None
        pos += size
    return pos - start


def _legacy_length(buf: _Buf, start: int, end: int) -> int | None:
    """Length of a legacy-layout payload (no component count/size), or None."""
    if end - start < _LEGACY_HEADER.size:
        return _NEED_MORE
    ctype, _frame, _ts, n = _LEGACY_HEADER.unpack_from(buf, start)
    if ctype != COMPONENT_6D or n > MAX_TOOLS:
        return None
    return _LEGACY_HEADER.size + n * _TOOL.itemsize


def _payload_length(buf: _Buf, start: int, end: int) -> tuple[int, bool] | None:
    """(length, is_legacy) of the data-frame payload at ``start``, from its content.

    ``(_NEED_MORE, False)`` when the bytes up to ``end`` do not yet tell.
    """
    n = _standard_length(buf, start, end)
    if n is not None:
        return n, False
    n = _legacy_length(buf, start, end)
    return None if n is None else (n, True)


def parse_data_frame(
    payload: bytes | memoryview,
    path: str | os.PathLike[str] | None = None,
    offset: int = 0,
) -> tuple[Frame6D, ...]:
    """The 6D components of a data-frame payload (the bytes after the outer header).

    Accepts the standard and the legacy layout (see the module docstring).
    Components other than 6D are skipped.

    Raises
    ------
    FormatError
        The payload is not a data frame, is truncated, has trailing bytes, or a
        tracked tool has no unit quaternion or an out-of-range position.
        ``path``/``offset`` locate the payload in its file or stream.
    """
    buf = memoryview(payload)
    where = (None if path is None else os.fspath(path), offset)
    found = _payload_length(buf, 0, len(buf))
    if found is None:
        raise FormatError("not an RTC3D data frame (bad component count, size or type)",
                          path, offset)
    if found[0] == _NEED_MORE:
        raise FormatError("RTC3D data frame truncated in its component headers",
                          path, offset + len(buf))
    length, legacy = found
    if length > len(buf):
        raise FormatError(f"RTC3D data frame truncated (content says {length} bytes, "
                          f"payload has {len(buf)})", path, offset + len(buf))
    out = []
    if legacy:
        _ctype, frame, ts, n = _LEGACY_HEADER.unpack_from(buf, 0)
        out.append(_tools(buf, _LEGACY_HEADER.size, n, frame, ts, where))
    else:
        (count,) = _U32.unpack_from(buf, 0)
        pos = 4
        for _ in range(count):
            size, ctype, frame, ts = _COMP_HEADER.unpack_from(buf, pos)
            if ctype == COMPONENT_6D:
                start = pos + _COMP_HEADER.size
                (n,) = _U32.unpack_from(buf, start)
                out.append(_tools(buf, start + 4, n, frame, ts, where))
            pos += size
    # checked after the tools: misaligned floats are the more telling diagnosis
    if length < len(buf):
        raise FormatError(f"RTC3D data frame: {len(buf) - length} trailing bytes after "
                          f"{length} bytes of content", path, offset + length)
    return tuple(out)


# --- the incremental stream decoder ------------------------------------------
class Rtc3dDecoder:
    """Turns a byte stream into :class:`Packet` s, resynchronizing after garbage.

    Parameters
    ----------
    source:
        Name of the stream for error messages (``ndiwave://host:3030``).
    strict:
        Raise :class:`FormatError` (with the stream offset) instead of skipping
        bytes: for files, where garbage is an error rather than line noise.

    Attributes
    ----------
    bytes_skipped : int
        Bytes discarded while looking for a valid header, or in rejected packets.
    rejected : int
        Data frames dropped because their content failed validation.
    size_quirks : int
        Data frames whose size field was 4 short (the legacy quirk).
    """

    def __init__(self, source: str = "rtc3d", strict: bool = False) -> None:
        self.source = source
        self.strict = strict
        self._buf = bytearray()
        self._pos = 0  # stream offset of self._buf[0]
        self.bytes_skipped = 0
        self.rejected = 0
        self.size_quirks = 0

    @property
    def buffered(self) -> int:
        return len(self._buf)

    def reset(self) -> None:
        """Drop the incomplete packet (the connection it came on is gone); count it as skipped."""
        self.bytes_skipped += len(self._buf)
        self._pos += len(self._buf)
        self._buf.clear()

    def feed(self, data: bytes) -> list[Packet]:
        """Append bytes and return every packet now complete."""
        self._buf += data
        out: list[Packet] = []
        start = 0
        while True:
            result = self._next(start)
            if result is None:
                break
            start, packet = result
            if packet is not None:
                out.append(packet)
        del self._buf[:start]
        self._pos += start
        return out

    def _skip(self, start: int, n: int) -> int:
        if self.strict:
            self._raise_at(start)
        self.bytes_skipped += n
        return start + n

    def _raise_at(self, start: int) -> None:
        """Re-parse the packet at ``start`` strictly, to report why it was refused."""
        offset = self._pos + start
        size, ptype = _HEADER.unpack_from(self._buf, start)
        if ptype == PacketType.DATA:
            parse_data_frame(bytes(self._buf[start + _HEADER.size:]), self.source,
                             offset + _HEADER.size)
        raise FormatError(f"not an RTC3D packet header (size {size}, type {ptype})",
                          self.source, offset)

    def _next(self, start: int) -> tuple[int, Packet | None] | None:
        """(new start, packet or None if bytes were skipped), or None: need more bytes."""
        buf = self._buf
        end = len(buf)
        if end - start < _HEADER.size:
            return None
        size, ptype = _HEADER.unpack_from(buf, start)
        if ptype not in _KNOWN_TYPES or not _HEADER.size <= size <= MAX_PACKET:
            return self._skip(start, 1), None
        length = size
        quirk = False
        if ptype == PacketType.DATA:
            found = _payload_length(buf, start + _HEADER.size, end)
            if found is None:
                return self._skip(start, 1), None
            if found[0] == _NEED_MORE:
                return None
            length = _HEADER.size + found[0]
            quirk = size == length - 4
            if size != length and not quirk:
                return self._skip(start, 1), None
        if ptype in _TEXT_TYPES and bytes(
            buf[start + _HEADER.size:min(end, start + length)]
        ).translate(None, _TEXT_BYTES):
            # not text: a header that only looks valid inside garbage. Checked on
            # what has arrived so far, so a false size field cannot stall the stream.
            return self._skip(start, 1), None
        if end - start < length:
            return None
        payload = bytes(buf[start + _HEADER.size:start + length])
        offset = self._pos + start
        if ptype != PacketType.DATA:
            return start + length, Packet(ptype, payload, offset)
        try:
            frames = parse_data_frame(payload, self.source, offset + _HEADER.size)
        except FormatError:
            if self.strict:
                raise
            self.rejected += 1
            return self._skip(start, length), None
        self.size_quirks += quirk
        return start + length, Packet(ptype, payload, offset, frames)


def _plausible_header(data: bytes) -> bool:
    if len(data) < _HEADER.size:
        return False
    size, ptype = _HEADER.unpack_from(data, 0)
    return ptype in _KNOWN_TYPES and _HEADER.size <= size <= MAX_PACKET


def read_capture(path: str | os.PathLike[str]) -> list[Packet]:
    """Every packet of a captured RTC3D byte stream (a ``.bin`` file).

    A file that is one bare data-frame payload (no outer header, as
    ``rtc3d_streamdf.bin``) is accepted too.

    Raises
    ------
    FormatError
        Naming the file and the byte offset: bytes that are not a valid packet,
        a rejected data frame, or a truncated last packet.
    """
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise FormatError(f"cannot read RTC3D capture: {e.strerror}", path) from None
    bare = _payload_length(data, 0, len(data))
    if bare is not None and not bare[1] and bare[0] != _NEED_MORE and not _plausible_header(data):
        return [Packet(PacketType.DATA, data, 0, parse_data_frame(data, path, 0))]
    dec = Rtc3dDecoder(os.fspath(path), strict=True)
    packets = dec.feed(data)
    if dec.buffered:
        raise FormatError(f"truncated RTC3D packet ({dec.buffered} bytes left)", path,
                          len(data) - dec.buffered)
    return packets


# --- orientation -------------------------------------------------------------
def quaternion_to_angles(q: np.ndarray) -> np.ndarray:
    """phi, theta (degrees) of the sensor axis of unit quaternions.

    The sensor axis is the tool's local z axis, ``R(q) · (0, 0, 1)`` — NDI's
    convention for 5DOF sensors, whose roll about that axis is undefined.
    ``phi = atan2(u_y, u_x)`` is the azimuth in the x–y plane and
    ``theta = asin(u_z)`` the elevation above it, so the axis is
    ``(cos θ cos φ, cos θ sin φ, sin θ)``.

    Parameters
    ----------
    q : (..., 4) float
        q0, qx, qy, qz, scalar first. NaN in, NaN out.

    Returns
    -------
    (..., 2) float32
        phi in (-180, 180], theta in [-90, 90], degrees.
    """
    q = np.asarray(q, np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    ux = 2 * (x * z + w * y)
    uy = 2 * (y * z - w * x)
    uz = 1 - 2 * (x * x + y * y)
    phi = np.degrees(np.arctan2(uy, ux))
    # atan2 rather than asin(u_z): well conditioned near the poles
    theta = np.degrees(np.arctan2(uz, np.hypot(ux, uy)))
    return np.stack([phi, theta], axis=-1).astype(np.float32)


def angles_to_quaternion(angles: np.ndarray) -> np.ndarray:
    """The shortest-arc unit quaternion turning z onto the axis of (phi, theta).

    Inverse of :func:`quaternion_to_angles` for the axis (roll is set to zero
    about the rotation that takes z to the axis). ``angles`` is ``(..., 2)``
    degrees; the result is ``(..., 4)`` float32, q0 first.
    """
    a = np.radians(np.asarray(angles, np.float64))
    phi, theta = a[..., 0], a[..., 1]
    u = np.stack([np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi), np.sin(theta)], -1)
    # half-way vector between z and u gives the shortest-arc rotation
    h = u + np.array([0.0, 0.0, 1.0])
    n = np.linalg.norm(h, axis=-1, keepdims=True)
    flip = n[..., 0] < 1e-9  # u = -z: any axis perpendicular to z, take x
    h = np.where(flip[..., None], np.array([1.0, 0.0, 0.0]), h / np.where(n == 0, 1, n))
    z = np.array([0.0, 0.0, 1.0])
    w = np.sum(h * z, axis=-1)
    v = np.cross(z, h)
    return np.concatenate([w[..., None], v], axis=-1).astype(np.float32)


def iter_frames(packets: Iterable[Packet]) -> Iterator[Frame6D]:
    """The 6D frames of a packet sequence, in order."""
    for p in packets:
        yield from p.frames


# --- mapping to and from frame blocks ----------------------------------------
def frames_to_block(frames: Sequence[Frame6D], seq: np.ndarray) -> tuple[FrameBlock, np.ndarray]:
    """Frame block and quaternions of consecutive 6D frames of the same tools.

    Parameters
    ----------
    frames:
        ``n`` frames, all with ``ch`` tools.
    seq : (n,) int64
        The frame counters, already unwrapped by the caller.

    Returns
    -------
    block : FrameBlock
        positions (mm, Wave frame), angles from :func:`quaternion_to_angles`,
        ``rms`` = the Wave's error word, ``extra`` = 0, ``device_time_ns`` =
        timestamp µs × 1000, ``host_time_ns`` = 0 (stamped by the device).
    quaternions : (n, ch, 4) float32
        q0, qx, qy, qz; NaN for tools not tracked.
    """
    tools = {f.n_tools for f in frames}
    if len(tools) != 1:
        raise FormatError(f"RTC3D: tool count changed within a block ({sorted(tools)})")
    quats = np.stack([f.quaternions for f in frames])
    block = FrameBlock(
        seq=seq,
        device_time_ns=np.array([f.timestamp_us for f in frames], np.int64) * 1000,
        host_time_ns=np.zeros(len(frames), np.int64),
        positions=np.stack([f.positions for f in frames]),
        angles=quaternion_to_angles(quats),
        rms=np.stack([f.error for f in frames]),
        flags=np.zeros(len(frames), np.uint16),
    )
    return block, quats


def block_to_frames(block: FrameBlock, rate_hz: float) -> list[Frame6D]:
    """6D frames carrying a frame block, as a simulated Wave sends it.

    The frame counter is ``seq`` (mod 2³²), the timestamp ``seq / rate_hz`` in
    µs, the quaternion the shortest-arc rotation onto the (phi, theta) axis and
    the error word ``round(rms)``. Untracked sensors (NaN x) are sent as missing.
    """
    quats = angles_to_quaternion(block.angles)
    tracked = block.valid()
    quats[~tracked] = np.nan
    err = np.where(tracked, np.round(np.nan_to_num(block.rms)), np.nan).astype(np.float32)
    out = []
    for i in range(len(block)):
        seq = int(block.seq[i])
        out.append(Frame6D(seq & 0xFFFFFFFF, round(seq * 1e6 / rate_hz), quats[i],
                           block.positions[i], err[i]))
    return out
