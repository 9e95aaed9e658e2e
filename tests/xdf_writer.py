"""A small XDF 1.0 writer (and chunk lister) for tests, written from the XDF specification.

File: the magic ``XDF:`` then chunks. A chunk is ``[NumLengthBytes: u8 1|4|8]
[Length: uint of that many bytes, little-endian, counting the tag and the
content] [Tag: u16] [Content]``. Tags: 1 FileHeader (XML), 2 StreamHeader
(u32 stream id + XML), 3 Samples (u32 stream id, a variable-length sample
count, then per sample ``[TimestampBytes: u8 0|8][f64 timestamp]`` and the
values: little-endian numbers, or per string a variable-length byte count and
the UTF-8 bytes), 4 ClockOffset (u32 stream id, f64 collection time, f64
offset value), 5 Boundary (a fixed 16-byte UUID), 6 StreamFooter (u32 stream
id + XML). A variable-length int is ``[n: u8 1|4|8][n-byte uint]``.

LabRecorder's order is what :class:`XdfWriter` writes: the file header, the
stream headers, then samples and clock offsets as they come, boundaries every
so often, the footers last. :func:`chunks` lists any file's chunks (tag,
stream id, size), so a test can hold the writer's structure against real files'.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, BinaryIO
from xml.sax.saxutils import escape

import numpy as np

FILE_HEADER, STREAM_HEADER, SAMPLES, CLOCK_OFFSET, BOUNDARY, STREAM_FOOTER = range(1, 7)
BOUNDARY_UUID = bytes([0x43, 0xA5, 0x46, 0xDC, 0xCB, 0xF5, 0x41, 0x0F,
                       0xB3, 0x0E, 0xD5, 0x46, 0x73, 0x83, 0xCB, 0xE4])  # fmt: skip
_FORMATS = {"float32": "<f4", "double64": "<f8", "int8": "<i1", "int16": "<i2",
            "int32": "<i4", "int64": "<i8"}  # fmt: skip


def varlen(n: int) -> bytes:
    """A variable-length uint: the shortest of 1, 4 or 8 bytes."""
    if n < 0x100:
        return struct.pack("<BB", 1, n)
    if n < 0x1_0000_0000:
        return struct.pack("<BI", 4, n)
    return struct.pack("<BQ", 8, n)


def _read_varlen(f: BinaryIO) -> int:
    width = f.read(1)[0]
    return int.from_bytes(f.read(width), "little")


def chunk(tag: int, content: bytes) -> bytes:
    return varlen(len(content) + 2) + struct.pack("<H", tag) + content


def xml_element(tag: str, value: Any) -> str:
    """``<tag>…</tag>`` of a str/number, a dict (children) or a list (repeated ``tag``)."""
    if isinstance(value, list):
        return "".join(xml_element(tag, v) for v in value)
    if isinstance(value, dict):
        return f"<{tag}>" + "".join(xml_element(k, v) for k, v in value.items()) + f"</{tag}>"
    return f"<{tag}>{escape(str(value))}</{tag}>"


class XdfWriter:
    """Write an XDF file stream by stream (module docstring). Use as a context manager."""

    def __init__(self, path: str | Path) -> None:
        self._f = open(path, "wb")  # noqa: SIM115 - closed by close()
        self._f.write(b"XDF:")
        self._f.write(chunk(FILE_HEADER, b'<?xml version="1.0"?><info><version>1.0</version>'
                                         b"</info>"))  # fmt: skip
        self._streams: dict[int, dict[str, Any]] = {}

    def add_stream(self, stream_id: int, name: str, type_: str, channel_count: int,
                   nominal_srate: float, channel_format: str,
                   desc: dict[str, Any] | None = None) -> None:  # fmt: skip
        info = {"name": name, "type": type_, "channel_count": channel_count,
                "nominal_srate": repr(float(nominal_srate)), "channel_format": channel_format,
                "source_id": name, "version": "1.1", "created_at": "0",
                "uid": f"test-{stream_id}"}  # fmt: skip
        body = xml_element("info", info)[: -len("</info>")]
        body += xml_element("desc", desc) if desc else "<desc/>"
        xml = '<?xml version="1.0"?>' + body + "</info>"
        self._f.write(chunk(STREAM_HEADER, struct.pack("<I", stream_id) + xml.encode()))
        self._streams[stream_id] = {"format": channel_format, "n": channel_count, "count": 0,
                                    "first": None, "last": None, "offsets": []}  # fmt: skip

    def samples(self, stream_id: int, values: Sequence[Any] | np.ndarray,
                stamps: Sequence[float | None]) -> None:  # fmt: skip
        """One Samples chunk; a stamp of None is left out (deduced by the reader)."""
        st = self._streams[stream_id]
        out = [struct.pack("<I", stream_id), varlen(len(stamps))]
        for row, t in zip(values, stamps, strict=True):
            out.append(b"\x00" if t is None else b"\x08" + struct.pack("<d", t))
            if st["format"] == "string":
                for s in row:
                    b = str(s).encode()
                    out.append(varlen(len(b)) + b)
            else:
                out.append(np.asarray(row, _FORMATS[st["format"]]).reshape(st["n"]).tobytes())
            if t is not None:
                st["first"] = t if st["first"] is None else st["first"]
                st["last"] = t
        st["count"] += len(stamps)
        self._f.write(chunk(SAMPLES, b"".join(out)))

    def clock_offset(self, stream_id: int, time_s: float, offset_s: float) -> None:
        self._f.write(chunk(CLOCK_OFFSET, struct.pack("<Idd", stream_id, time_s, offset_s)))
        self._streams[stream_id]["offsets"].append((time_s, offset_s))

    def boundary(self) -> None:
        self._f.write(chunk(BOUNDARY, BOUNDARY_UUID))

    def close(self) -> None:
        if self._f.closed:
            return
        for sid, st in self._streams.items():
            footer = {"first_timestamp": repr(st["first"] or 0.0),
                      "last_timestamp": repr(st["last"] or 0.0), "sample_count": st["count"],
                      "clock_offsets": {"offset": [{"time": repr(t), "value": repr(v)}
                                                   for t, v in st["offsets"]]}}  # fmt: skip
            xml = '<?xml version="1.0"?>' + xml_element("info", footer)
            self._f.write(chunk(STREAM_FOOTER, struct.pack("<I", sid) + xml.encode()))
        self._f.close()

    def __enter__(self) -> XdfWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def chunks(path: str | Path) -> Iterator[tuple[int, int | None, int]]:
    """``(tag, stream id or None, content bytes)`` of every chunk of an XDF file."""
    with open(path, "rb") as f:
        assert f.read(4) == b"XDF:", "not an XDF file"
        while True:
            head = f.read(1)
            if not head:
                return
            f.seek(-1, 1)
            length = _read_varlen(f)
            tag = struct.unpack("<H", f.read(2))[0]
            content = f.read(length - 2)
            sid = struct.unpack("<I", content[:4])[0] if tag in (2, 3, 4, 6) else None
            if tag == BOUNDARY:
                assert content == BOUNDARY_UUID
            yield tag, sid, len(content)
