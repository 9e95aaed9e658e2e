"""MATLAB v5 files: a structural check before scipy reads them, and a streamed writer.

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

The writer (:func:`write_mat5`) lays out the same elements as
``scipy.io.savemat(..., do_compression=False)`` does for char, double, single
and struct values, byte for byte but the header's date, without holding the
big arrays: every element's size is known before its data, so a
:class:`Single` is written from its columns (views of a memory-mapped file,
say) a block at a time. Nothing is compressed: a compressed element's size is
only known once it is whole.
"""

from __future__ import annotations

import os
import struct
import time
import zlib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np

from ..errors import FormatError, UsageError

HEADER_LEN = 128
MI_INT8, MI_INT32, MI_UINT32, MI_MATRIX, MI_COMPRESSED = 1, 5, 6, 14, 15
MI_SINGLE, MI_DOUBLE, MI_UTF8 = 7, 9, 16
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


# --- writing ---------------------------------------------------------------------

MX_DOUBLE, MX_SINGLE = 6, 7
MAX_ELEMENT = (1 << 32) - 1  # an element's byte count is a uint32
#: Values of a :class:`Single` column converted and written per write call.
BLOCK = 1 << 16


def _element_len(nbytes: int) -> int:
    """Bytes a data element of ``nbytes`` takes: 4 or fewer share the tag's 8 bytes."""
    return 8 if nbytes <= 4 else 8 + nbytes + -nbytes % 8


def _element(mdtype: int, data: bytes) -> bytes:
    if len(data) <= 4:
        return struct.pack("<I", len(data) << 16 | mdtype) + data.ljust(4, b"\0")
    return struct.pack("<II", mdtype, len(data)) + data + b"\0" * (-len(data) % 8)


class MatValue:
    """A value of a MATLAB v5 file: a matrix of class ``mx_class`` and ``dims``."""

    mx_class: int
    dims: tuple[int, ...]

    def data_len(self) -> int:
        """Bytes of what follows the matrix's name."""
        raise NotImplementedError

    def write_data(self, out: IO[bytes]) -> None:
        raise NotImplementedError

    def _head(self, name: bytes) -> bytes:
        return (
            _element(MI_UINT32, struct.pack("<II", self.mx_class, 0))
            + _element(MI_INT32, struct.pack(f"<{len(self.dims)}i", *self.dims))
            + _element(MI_INT8, name)
        )

    def payload_len(self, name: bytes = b"") -> int:
        """Bytes of the matrix element after its own 8-byte tag."""
        return len(self._head(name)) + self.data_len()

    def write(self, out: IO[bytes], name: bytes = b"") -> None:
        """The whole miMATRIX element: tag, flags, dims, name, data."""
        out.write(struct.pack("<II", MI_MATRIX, self.payload_len(name)) + self._head(name))
        self.write_data(out)


class Text(MatValue):
    """A char row ``(1, len(text))`` stored as UTF-8 (``""``: a ``(0, 0)`` char)."""

    mx_class = 4

    def __init__(self, text: str) -> None:
        self.encoded = text.encode("utf-8")
        self.dims = (1, len(text)) if text else (0, 0)

    def data_len(self) -> int:
        return _element_len(len(self.encoded))

    def write_data(self, out: IO[bytes]) -> None:
        out.write(_element(MI_UTF8, self.encoded))


class Double(MatValue):
    """A small 2-D double matrix, held whole (a rate, a [start end] pair, ``zeros((1, 0))``)."""

    mx_class = MX_DOUBLE

    def __init__(self, value: float | np.ndarray) -> None:
        a = np.asarray(value, "<f8")
        self.values = a.reshape(1, 1) if a.ndim == 0 else a
        self.dims = self.values.shape

    def data_len(self) -> int:
        return _element_len(self.values.nbytes)

    def write_data(self, out: IO[bytes]) -> None:
        out.write(_element(MI_DOUBLE, self.values.tobytes(order="F")))


class Single(MatValue):
    """A ``(rows, len(columns))`` single matrix written a column at a time.

    Each column is an array-like of ``rows`` values (a strided view of a mapped
    file is fine): :data:`BLOCK` of them are converted to little-endian float32
    per write, so the matrix is never whole in memory.
    """

    mx_class = MX_SINGLE

    def __init__(self, rows: int, columns: Sequence[np.ndarray]) -> None:
        for c in columns:
            if len(c) != rows:
                raise UsageError(f"columns: one has {len(c)} values, the matrix {rows} rows")
        self.columns = columns
        self.dims = (rows, len(columns))
        self.nbytes = 4 * rows * len(columns)

    def data_len(self) -> int:
        return _element_len(self.nbytes)

    def _blocks(self) -> Iterator[bytes]:
        for c in self.columns:
            for a in range(0, self.dims[0], BLOCK):
                yield np.asarray(c[a : a + BLOCK], "<f4").tobytes()

    def write_data(self, out: IO[bytes]) -> None:
        if self.nbytes <= 4:  # a (1, 1) single lives in its tag
            out.write(_element(MI_SINGLE, b"".join(self._blocks())))
            return
        out.write(struct.pack("<II", MI_SINGLE, self.nbytes))
        for b in self._blocks():
            out.write(b)
        out.write(b"\0" * (-self.nbytes % 8))


class Struct(MatValue):
    """A ``(1, n)`` struct array: ``fields`` and, per element, a value for each."""

    mx_class = 2

    def __init__(self, fields: Sequence[str], elements: Sequence[Mapping[str, MatValue]]) -> None:
        self.fields = tuple(fields)
        self.elements = elements
        self.dims = (1, len(elements))
        self.name_len = max(len(f) for f in self.fields) + 1
        if self.name_len > 32:
            raise UsageError("fields: MATLAB v5 field names have at most 31 characters")

    def _names(self) -> bytes:
        field_len = struct.pack("<i", self.name_len)
        names = b"".join(f.encode("ascii").ljust(self.name_len, b"\0") for f in self.fields)
        return _element(MI_INT32, field_len) + _element(MI_INT8, names)

    def _items(self) -> Iterator[MatValue]:
        for e in self.elements:
            for f in self.fields:
                yield e[f]

    def data_len(self) -> int:
        return len(self._names()) + sum(8 + v.payload_len() for v in self._items())

    def write_data(self, out: IO[bytes]) -> None:
        out.write(self._names())
        for v in self._items():
            v.write(out)


def write_mat5(out: IO[bytes], variables: Mapping[str, MatValue], path: Path) -> None:
    """Write a MATLAB v5 file (little-endian, uncompressed) of ``variables`` to ``out``.

    Raises
    ------
    UsageError
        A variable is 4 GiB or more, which a v5 element cannot hold (``path``
        named in the message).
    """
    sizes = {name: v.payload_len(name.encode("latin-1")) for name, v in variables.items()}
    for name, size in sizes.items():
        if size > MAX_ELEMENT:
            raise UsageError(
                f"{path}: variable {name} is {size / 2**30:.1f} GiB; a MATLAB v5 file "
                "holds at most 4 GiB per variable (write .pos or EST instead)"
            )
    text = f"MATLAB 5.0 MAT-file Platform: {os.name}, Created on: {time.asctime()}"
    out.write(text.encode("ascii").ljust(116, b"\0") + bytes(8) + struct.pack("<H", 0x0100) + b"IM")
    for name, v in variables.items():
        v.write(out, name.encode("latin-1"))
