"""A structural check of MATLAB v5 files before scipy reads them.

``scipy.io.loadmat`` is not hardened against corrupt input: a data element
whose type code is out of range, or a matrix where numbers are expected,
makes its Cython reader dereference a bad pointer and crash the interpreter
(seen here with a one-byte change to the mview test file; see scipy PRs
#25166 and #25349). This module walks the file's element tags — the 128-byte
header, then tagged elements, compressed ones inflated — and checks every tag
against what the format allows at that place, raising :class:`FormatError`
with the byte offset instead. It reads no values; scipy does that afterwards.

Offsets inside a compressed element are reported at the compressed element's
own tag, since inflated bytes have no position in the file.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from ..errors import FormatError

HEADER_LEN = 128
MI_INT8, MI_INT32, MI_UINT32, MI_MATRIX, MI_COMPRESSED = 1, 5, 6, 14, 15
#: miINT8 … miUINT64 and the UTF codes: what may hold numbers or characters.
NUMERIC_TYPES = frozenset({1, 2, 3, 4, 5, 6, 7, 9, 12, 13, 16, 17, 18})
CELL, STRUCT, OBJECT, CHAR, SPARSE = 1, 2, 3, 4, 5
NUMERIC_CLASSES = frozenset(range(6, 16))
MAX_INFLATED = 1 << 31  # refuse decompression bombs: no mview file is near 2 GiB
MAX_ELEMENTS = 1 << 40


@dataclass(frozen=True)
class _Buf:
    """Bytes and where they are: ``base`` in the file, or all at ``inflated_at``
    (the tag of the compressed element they were inflated from)."""

    data: bytes
    base: int
    inflated_at: int | None = None

    def at(self, rel: int) -> int:
        return self.inflated_at if self.inflated_at is not None else self.base + rel

    def sub(self, start: int, end: int) -> _Buf:
        return _Buf(self.data[start:end], self.base + start, self.inflated_at)


_Element = tuple[int, _Buf, int]  # type, data, file offset of the tag


class _Walker:
    def __init__(self, path: Path, order: str) -> None:
        self.path = path
        self.order = order

    def fail(self, message: str, offset: int) -> FormatError:
        return FormatError(f"corrupt MATLAB file: {message}", self.path, offset)

    def elements(self, buf: _Buf) -> Iterator[_Element]:
        """Each tagged element of ``buf``, in order."""
        data, pos = buf.data, 0
        while pos < len(data):
            at = buf.at(pos)
            if len(data) - pos < 8:
                raise self.fail("truncated element tag", at)
            first, second = struct.unpack_from(self.order + "II", data, pos)
            if first >> 16:  # small data element: type and size share the first word
                mdtype, nbytes, start, end = first & 0xFFFF, first >> 16, pos + 4, pos + 8
                if nbytes > 4:
                    raise self.fail(f"small element of {nbytes} bytes", at)
            else:
                mdtype, nbytes, start = first, second, pos + 8
                end = start + nbytes + (0 if mdtype == MI_COMPRESSED else -nbytes % 8)
            if start + nbytes > len(data):
                raise self.fail(f"element of {nbytes} bytes runs past the end", at)
            yield mdtype, buf.sub(start, start + nbytes), at
            pos = end

    def stream(self, buf: _Buf) -> None:
        """Top-level (or inflated) elements: each a matrix or a compressed matrix."""
        for mdtype, sub, at in self.elements(buf):
            if mdtype == MI_COMPRESSED:
                try:
                    z = zlib.decompressobj()
                    inner = z.decompress(sub.data, MAX_INFLATED)
                except zlib.error as e:
                    raise self.fail(f"compressed element does not inflate ({e})", at) from None
                if z.unconsumed_tail:
                    raise self.fail("compressed element inflates past 2 GiB", at)
                self.stream(_Buf(inner, 0, at))
            elif mdtype == MI_MATRIX:
                self.matrix(sub, at)
            else:
                raise self.fail(f"top-level element of type {mdtype}, expected a matrix", at)

    def matrix(self, buf: _Buf, at: int) -> None:
        """One miMATRIX: flags, dims, name, then what its class holds."""
        if not buf.data:
            return  # an empty matrix (e.g. an unset struct field)
        parts = list(self.elements(buf))
        if len(parts) < 3:
            raise self.fail("matrix lacks flags, dimensions or name", at)
        (t_flags, flags, f_at), (t_dims, dims, d_at), (t_name, _, n_at) = parts[:3]
        if t_flags != MI_UINT32 or len(flags.data) < 8:
            raise self.fail("matrix flags are not 2 uint32", f_at)
        if t_dims != MI_INT32 or not dims.data or len(dims.data) % 4:
            raise self.fail("matrix dimensions are not int32", d_at)
        size = 1
        for d in struct.unpack(f"{self.order}{len(dims.data) // 4}i", dims.data):
            if d < 0:
                raise self.fail(f"negative dimension {d}", d_at)
            size *= d
        if size > MAX_ELEMENTS:
            raise self.fail(f"absurd matrix size {size}", d_at)
        if t_name != MI_INT8:
            raise self.fail(f"matrix name of type {t_name}", n_at)
        cls = struct.unpack_from(self.order + "I", flags.data)[0] & 0xFF
        rest = parts[3:]
        if cls == OBJECT:
            rest = self._expect(rest, (MI_INT8,), "object class name", at)
        if cls in (STRUCT, OBJECT):
            rest = self._expect(rest, (MI_INT32, MI_INT8), "struct field names", at)
        if cls in (CELL, STRUCT, OBJECT):
            for t, sub, sub_at in rest:
                if t != MI_MATRIX:
                    raise self.fail(f"cell or field element of type {t}, expected a matrix", sub_at)
                self.matrix(sub, sub_at)
        elif cls == CHAR or cls == SPARSE or cls in NUMERIC_CLASSES:
            for t, _, sub_at in rest:
                if t not in NUMERIC_TYPES:
                    raise self.fail(f"data element of type {t} in a numeric matrix", sub_at)
        else:
            raise self.fail(f"unsupported matrix class {cls}", f_at)

    def _expect(
        self, rest: list[_Element], types: tuple[int, ...], what: str, at: int
    ) -> list[_Element]:
        if tuple(t for t, _, _ in rest[: len(types)]) != types:
            raise self.fail(f"{what} missing", rest[0][2] if rest else at)
        return rest[len(types) :]


def check_mat5(path: Path, blob: bytes) -> None:
    """Raise :class:`FormatError` unless ``blob`` is a structurally sound MATLAB v5 file."""
    if len(blob) < HEADER_LEN:
        raise FormatError("truncated: shorter than the 128-byte MATLAB header", path, len(blob))
    marker = blob[126:128]
    order = {b"IM": "<", b"MI": ">"}.get(marker)
    if order is None:
        raise FormatError(f"not a MATLAB v5 file (endian marker {marker!r})", path, 126)
    _Walker(path, order).stream(_Buf(blob, 0).sub(HEADER_LEN, len(blob)))
