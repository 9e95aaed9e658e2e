"""Carstens AG50x ``.pos`` files (AG500 V001, AG501 V002 and V003).

Layout (see ``docs/formats.md``)::

    V002/V003:  b"AG50xDATA_V00y\\n"            15 bytes, the magic and version
                b"00000070\\n"                   8 ASCII digits: total header size in bytes
                b"NumberOfChannels=16\\n"        key=value lines, in order; V003 adds more
                b"SamplingFrequencyHz=250\\n"
                b"\\x00\\x1a"                      padding up to the header size
                data                             little-endian float32, (n, ch, 7)
    V001:       data only, 12 channels at 200 Hz

Each sample holds, for each channel in turn (channel-major), the seven values
x, y, z (mm), phi, theta (degrees), rms and an extra value (AG501: unused or a
status word), as :data:`emacap.model.POS_FIELDS` names them.

The header parser is shared with :mod:`emacap.formats.amp` (same header, nine
values per channel). Header text is UTF-8 (the AG501 software writes ASCII, which
is UTF-8 too); bytes that are not UTF-8 are kept as surrogate escapes, so every
byte of a foreign header round-trips and ``PosHeader.fields`` keeps every line
verbatim.

V003 files written by emacap describe their recording in four more lines
(:mod:`emacap.formats._describe`): ``ChannelNames=TT,TB,…``,
``ChannelRoles=articulator,…,reference``, ``CoordinateFrame=occlusal`` and
``EmacapInfo={…}`` (the :class:`~emacap.recording_info.RecordingInfo` and layout
as one line of JSON). V002 and V001 hold none of it: writing a described
recording there names what is lost in one warning.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, Union

import numpy as np

from ..atomic import atomic_output
from ..errors import FormatError, UsageError
from ..model import FrameBlock, Recording, SensorLayout
from ..recording_info import RecordingInfo, Step
from ..sensors import decide_layout
from ._describe import (
    DESCRIPTION_KEYS,
    KEY_INFO,
    check_rate,
    check_samples,
    description_fields,
    parse_description,
    warn_lost,
)
from ._io import IncrementalWriter

__all__ = [
    "PosHeader",
    "PosFile",
    "PosWriter",
    "read_pos",
    "read_header",
    "read_pos_header",
    "value_offset",
    "probe",
    "write_pos",
    "build_header",
    "resolve_layout",
    "device_fields",
    "device_header",
    "HEADER_STEP",
    "MAX_CHANNELS",
    "POS_VALUES",
]

PathLike = Union[str, "os.PathLike[str]"]
LayoutSpec = Union[SensorLayout, str, "os.PathLike[str]", None]

MAGIC = b"AG50xDATA_V"
MAGIC_LEN = 15  # b"AG50xDATA_V002\n"
SIZE_FIELD_LEN = 9  # b"00000070\n"
FIXED_LEN = MAGIC_LEN + SIZE_FIELD_LEN
HEADER_VERSIONS = ("V002", "V003")
VERSIONS = ("V001", *HEADER_VERSIONS)
V001_CHANNELS = 12
V001_RATE_HZ = 200.0
MAX_CHANNELS = 64
POS_VALUES = 7  # x y z phi theta rms extra
KEY_CHANNELS = "NumberOfChannels"
KEY_RATE = "SamplingFrequencyHz"
HEADER_ENCODING = "utf-8"
_ERRORS = "surrogateescape"  # a foreign header's non-UTF-8 bytes survive a read and write
AMP_KEY_PREFIX = "Calf_Channel_"  # calibration lines: only .amp headers have them
_PADDING = b"\x00\x1a"  # what the AG501 software writes after the last line
#: The first padding byte (a regex: a Python loop over a 5 KB header took 0.9 ms a file).
_PAD_RE = re.compile(b"[" + re.escape(_PADDING) + b"]")
_VALUE_FORBIDDEN = frozenset("\n\x00\x1a")
_KEY_FORBIDDEN = _VALUE_FORBIDDEN | {"="}
_FLOAT = np.dtype("<f4")
# ASCII blanks only: re's \s also matches 0x1c-0x1f, which int() and float() reject.
_WS = r"[ \t\r\f\v]*"
_INT_RE = re.compile(rf"{_WS}[0-9]+{_WS}")
_RATE_RE = re.compile(rf"{_WS}[0-9]+(\.[0-9]*)?([eE][+-]?[0-9]+)?{_WS}")
_KEY_LINE_RE = re.compile(rb"[A-Za-z_][A-Za-z0-9_]*=")


@dataclass(frozen=True)
class PosHeader:
    """The parsed header of an AG50x ``.pos``/``.amp`` file.

    Attributes
    ----------
    version : str
        ``"V001"`` (no header), ``"V002"`` or ``"V003"``.
    n_channels : int
        Sensor channels per sample, 1..64.
    rate_hz : float
        Sampling rate, Hz.
    header_size : int
        Bytes before the first sample (0 for V001).
    fields : dict[str, str]
        Every ``key=value`` line verbatim, in file order (V003 extras included).
    offsets : dict[str, int]
        The byte offset of each field's value, for error messages.
    """

    version: str
    n_channels: int
    rate_hz: float
    header_size: int
    fields: dict[str, str] = field(default_factory=dict)
    offsets: dict[str, int] = field(default_factory=dict, compare=False)


def _rate_text(rate_hz: float) -> str:
    r = float(rate_hz)
    return str(int(r)) if r.is_integer() else repr(r)


def build_header(version: str, fields: Mapping[str, str]) -> bytes:
    """The bytes of a V002/V003 header holding ``fields`` verbatim, in order.

    The total size written into the header counts the magic, the size line,
    the ``key=value`` lines and the two padding bytes ``NUL 0x1A`` that the
    AG501 software writes.
    """
    if version not in HEADER_VERSIONS:
        raise UsageError(
            f"version: {version!r} has no header (choose {', '.join(HEADER_VERSIONS)})"
        )
    body = bytearray()
    for key, value in fields.items():
        if not key or set(key) & _KEY_FORBIDDEN or set(value) & _VALUE_FORBIDDEN:
            raise UsageError(
                f"pos header line {key!r}={value!r} cannot be written: keys must be non-empty "
                "without '=', and neither may hold newline, NUL or 0x1A"
            )
        try:
            body += f"{key}={value}\n".encode(HEADER_ENCODING, _ERRORS)
        except UnicodeEncodeError:
            raise UsageError(f"pos header line {key}={value!r} is not UTF-8 text") from None
    size = FIXED_LEN + len(body) + len(_PADDING)
    if size > 99_999_999:
        raise UsageError("pos header too large for its 8-digit size field")
    return MAGIC + version[1:].encode() + b"\n" + b"%08d\n" % size + bytes(body) + _PADDING


def _looks_like_text(head: bytes) -> bool:
    """True if ``head`` is plainly text, not float32 samples (V001 has no magic to check)."""
    return len(head) >= 8 and all(32 <= b < 127 or b in (9, 10, 13) for b in head[:16])


def read_header(path: PathLike, head: bytes, file_size: int) -> PosHeader:
    """Parse the header of an AG50x file.

    Parameters
    ----------
    path:
        The file, for error messages only.
    head:
        The file's first bytes: the whole header and, to check that the size
        field does not cut a line short, up to 64 bytes after it (:func:`probe`).
    file_size:
        Size of the whole file in bytes.

    Raises
    ------
    FormatError
        Truncated header, wrong magic, header size past the end of the file or
        smaller than its own lines, missing/invalid channel count or rate.
    """
    if file_size == 0:
        raise FormatError("truncated: empty file", path, 0)
    if not head.startswith(MAGIC):
        if MAGIC.startswith(head):
            raise FormatError("truncated: file ends inside the magic", path, len(head))
        if _looks_like_text(head) or head[:2] == b"AG":
            raise FormatError(
                f"wrong magic {head[:MAGIC_LEN]!r} (expected b'AG50xDATA_V002' or V003)", path, 0
            )
        return PosHeader("V001", V001_CHANNELS, V001_RATE_HZ, 0, {})
    version, header_size = _fixed_part(path, head, file_size)
    fields, offsets = _header_lines(path, head, header_size)
    for key in (KEY_CHANNELS, KEY_RATE):
        if key not in fields:
            raise FormatError(f"header has no {key}= line", path, FIXED_LEN)
    n_text, r_text = fields[KEY_CHANNELS], fields[KEY_RATE]
    if not _INT_RE.fullmatch(n_text) or not 1 <= int(n_text) <= MAX_CHANNELS:
        raise FormatError(
            f"{KEY_CHANNELS}={n_text!r}: expected a whole number 1..{MAX_CHANNELS}",
            path,
            offsets[KEY_CHANNELS],
        )
    rate = float(r_text) if _RATE_RE.fullmatch(r_text) else math.nan
    if not (math.isfinite(rate) and rate > 0):
        raise FormatError(
            f"{KEY_RATE}={r_text!r}: expected a positive number", path, offsets[KEY_RATE]
        )
    check_rate(rate, path, offsets[KEY_RATE])
    return PosHeader(version, int(n_text), rate, header_size, fields, offsets)


def _fixed_part(path: PathLike, head: bytes, file_size: int) -> tuple[str, int]:
    """Version and header size from the first 24 bytes, checked against the file."""
    if len(head) < FIXED_LEN:
        raise FormatError("truncated: file ends inside the header", path, len(head))
    version = head[len(MAGIC) - 1 : MAGIC_LEN - 1].decode("ascii", "replace")
    if version not in HEADER_VERSIONS or head[MAGIC_LEN - 1] != 0x0A:
        raise FormatError(
            f"wrong magic {head[:MAGIC_LEN]!r} (supported versions: {', '.join(HEADER_VERSIONS)})",
            path,
            0,
        )
    size_text = head[MAGIC_LEN : FIXED_LEN - 1]
    if not size_text.isdigit() or head[FIXED_LEN - 1] != 0x0A:
        raise FormatError(f"header size {size_text!r} is not 8 digits", path, MAGIC_LEN)
    header_size = int(size_text)
    if header_size > file_size:
        raise FormatError(
            f"header size {header_size} past end of file ({file_size} bytes)", path, MAGIC_LEN
        )
    if header_size < FIXED_LEN:
        raise FormatError(
            f"header size {header_size} smaller than its own lines ({FIXED_LEN} bytes at least)",
            path,
            MAGIC_LEN,
        )
    if len(head) < header_size:
        raise FormatError("truncated: file ends inside the header", path, len(head))
    return version, header_size


def _header_lines(
    path: PathLike, head: bytes, header_size: int
) -> tuple[dict[str, str], dict[str, int]]:
    """The ``key=value`` lines verbatim, and the byte offset of each value."""
    region = head[FIXED_LEN:header_size]
    pad = _PAD_RE.search(region)
    pad_at = pad.start() if pad else len(region)
    text = region[:pad_at]
    if pad_at == len(region):
        # No padding: the header must end with a whole line and the data must not
        # continue a key=value line (a size field that cuts the header short).
        follow = head[header_size : header_size + 64]
        if (text and not text.endswith(b"\n")) or _KEY_LINE_RE.match(follow):
            raise FormatError(
                f"header size {header_size} smaller than its own lines", path, header_size
            )
    fields: dict[str, str] = {}
    offsets: dict[str, int] = {}
    pos = FIXED_LEN
    for raw in text.split(b"\n"):
        if raw:
            raw_key, eq, raw_value = raw.partition(b"=")
            key = raw_key.decode(HEADER_ENCODING, _ERRORS)
            if not eq or not key:
                line = raw.decode(HEADER_ENCODING, "replace")
                raise FormatError(f"header line {line[:40]!r} is not key=value", path, pos)
            if key in fields:
                raise FormatError(f"header key {key!r} repeated", path, pos)
            fields[key] = raw_value.decode(HEADER_ENCODING, _ERRORS)
            offsets[key] = pos + len(raw_key) + 1
        pos += len(raw) + 1
    return fields, offsets


def probe(path: Path) -> tuple[bytes, int]:
    """The file's first bytes (the whole header, if it has one) and its size."""
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            head = f.read(min(size, 4096))
            size_text = head[MAGIC_LEN : FIXED_LEN - 1]
            if head.startswith(MAGIC) and len(head) >= FIXED_LEN and size_text.isdigit():
                want = min(int(size_text) + 64, size)  # + 64: what follows, for read_header
                if want > len(head):
                    head += f.read(want - len(head))
    except OSError as e:
        raise FormatError(f"cannot read: {e.strerror}", path) from None
    return head, size


def map_samples(
    path: PathLike, header: PosHeader, file_size: int, values: int, lenient: bool
) -> np.ndarray:
    """Memory-map the samples after ``header`` as ``(n, ch, values)`` little-endian float32.

    A trailing partial sample raises :class:`FormatError`, or with ``lenient``
    gives a warning and is left out.
    """
    sample_bytes = header.n_channels * values * _FLOAT.itemsize
    data_bytes = file_size - header.header_size
    n, rest = divmod(data_bytes, sample_bytes)
    if rest:
        where = header.header_size + n * sample_bytes
        msg = (
            f"data is {data_bytes} bytes, not a whole number of {sample_bytes}-byte samples "
            f"({header.n_channels} channels x {values} float32); {rest} bytes left over"
        )
        if not lenient:
            raise FormatError(msg, path, where)
        warnings.warn(f"{FormatError(msg, path, where)}; dropping the partial sample", stacklevel=3)
    shape = (n, header.n_channels, values)
    if n == 0:
        return np.zeros(shape, _FLOAT)
    return np.memmap(path, dtype=_FLOAT, mode="r", offset=header.header_size, shape=shape)


def resolve_layout(
    layout: LayoutSpec, n_channels: int, source: PathLike | None = None
) -> SensorLayout:
    """A :class:`SensorLayout` for ``n_channels`` from a layout, a built-in name or a file,
    by the one rule (:func:`emacap.sensors.decide_layout`).

    ``None`` gives ``Ch1 … ChN``. A layout naming channels beyond ``n_channels``
    is a ``UsageError`` naming the ``layout`` parameter and ``source`` (the file
    read); channels it leaves out are ``ChN``.
    """
    try:
        return decide_layout(n_channels, layout=layout, source=source, name="generic")
    except UsageError as e:
        msg = str(e)
        raise UsageError(msg if msg.startswith("layout") else f"layout: {msg}") from None


class SampledFile:
    """Shape and timing of a file with an AG50x header and an ``(n, ch, k)`` sample map."""

    header: PosHeader
    data: np.ndarray

    @property
    def n_samples(self) -> int:
        return int(self.data.shape[0])

    @property
    def n_channels(self) -> int:
        return self.header.n_channels

    @property
    def rate_hz(self) -> float:
        return self.header.rate_hz

    @property
    def duration_s(self) -> float:
        return self.n_samples / self.rate_hz


@dataclass(eq=False)
class PosFile(SampledFile):
    """An opened ``.pos`` file.

    Attributes
    ----------
    path : Path
    header : PosHeader
    data : (n, ch, 7) little-endian float32
        A read-only memory map of the samples (no copy), values in
        :data:`emacap.model.POS_FIELDS` order.
    layout : SensorLayout or None
        The layout given to :func:`read_pos`, else the one the header describes
        (V003 ``ChannelNames``/``ChannelRoles``), else None.
    info : RecordingInfo
        What the header says the data means (frame, provenance, labels; device
        frame and nothing else for a foreign file), with this file first among
        the provenance sources.
    """

    path: Path
    header: PosHeader
    data: np.ndarray
    layout: SensorLayout | None = None
    info: RecordingInfo = field(default_factory=RecordingInfo)

    def frames(self) -> FrameBlock:
        """All samples as a :class:`FrameBlock` of views into the map; ``seq`` = sample index."""
        return FrameBlock.from_pos_array(self.data, rate_hz=self.rate_hz)

    def to_recording(self, layout: LayoutSpec = None) -> Recording:
        """A :class:`Recording` without audio, described by :attr:`info`; the header
        lines go to ``metadata['pos_header']``.

        The layout is ``layout``, else :attr:`layout`, else ``Ch1 … ChN``.
        """
        lay = resolve_layout(layout if layout is not None else self.layout, self.n_channels,
                             self.path)  # fmt: skip
        return Recording(
            layout=lay,
            frames=self.frames(),
            rate_hz=self.rate_hz,
            info=self.info,
            metadata={
                "format": "pos",
                "pos_version": self.header.version,
                "pos_header_size": self.header.header_size,
                "pos_header": dict(self.header.fields),
            },
            source=str(self.path),
        )


def read_pos_header(
    path: Path, head: bytes, file_size: int
) -> tuple[PosHeader, SensorLayout | None, RecordingInfo]:
    """:func:`read_header` of a ``.pos`` file (an ``.amp`` header is refused), with
    the layout and :class:`~emacap.recording_info.RecordingInfo` its V003 lines
    describe (None and the default info when it describes nothing)."""
    header = read_header(path, head, file_size)
    if AMP_KEY_PREFIX + "0" in header.fields or AMP_KEY_PREFIX + "1" in header.fields:
        raise FormatError(
            "an AG501 .amp file (it has Calf_Channel_ lines): read it with read_amp",
            path,
            head.find(AMP_KEY_PREFIX.encode()),
        )
    described, info = parse_description(header.fields, header.n_channels, path, header.offsets.get)
    return header, described, _with_header_step(info, header)


#: The provenance step that holds the lines a foreign ``.pos`` header carries beyond
#: the required two (the Carstens software's ``sweepsaver.version``, ``recorded``,
#: ``calcpos.*``, ``normpos.*``), so every format that keeps provenance keeps them.
HEADER_STEP = "pos_header"


def device_fields(fields: Mapping[str, str]) -> dict[str, str]:
    """The header lines the recording software wrote: all but ``NumberOfChannels``,
    ``SamplingFrequencyHz`` and emacap's own description lines, in file order."""
    made = (KEY_CHANNELS, KEY_RATE, *DESCRIPTION_KEYS)
    return {k: v for k, v in fields.items() if k not in made}


def device_header(info: RecordingInfo) -> dict[str, str]:
    """The foreign header lines ``info`` carries (its :data:`HEADER_STEP` step), or ``{}``."""
    for step in info.provenance.steps:
        if step.name == HEADER_STEP:
            return {str(k): str(v) for k, v in step.params.items()}
    return {}


def _with_header_step(info: RecordingInfo, header: PosHeader) -> RecordingInfo:
    """``info`` with a :data:`HEADER_STEP` step holding a foreign header's own lines.

    A header emacap wrote (``EmacapInfo``) already carries its provenance; its
    other lines are written again from the recording's metadata. Bytes that are
    not UTF-8 (kept verbatim in ``PosHeader.fields``) read as U+FFFD here.
    """
    own = device_fields(header.fields)
    if not own or KEY_INFO in header.fields:
        return info

    def text(v: str) -> str:
        return v.encode(HEADER_ENCODING, _ERRORS).decode(HEADER_ENCODING, "replace")

    params = {text(k): text(v) for k, v in own.items()}
    saver = params.get("sweepsaver.version")
    tool = f"Carstens sweepsaver {saver}" if saver else f"AG50x .pos {header.version}"
    p = info.provenance
    return info.replace(provenance=replace(p, steps=(Step(HEADER_STEP, params, tool), *p.steps)))


def value_offset(header: PosHeader, frame: int, channel: int, value: int) -> int:
    """Byte offset in the file of value ``value`` (0 = x … 6 = extra) of ``channel`` in
    sample ``frame``."""
    return header.header_size + ((frame * header.n_channels + channel) * POS_VALUES + value) * (
        _FLOAT.itemsize
    )


def read_pos(path: PathLike, *, lenient: bool = False, layout: LayoutSpec = None) -> PosFile:
    """Open an AG50x ``.pos`` file and memory-map its samples.

    Parameters
    ----------
    path:
        The file. Without the ``AG50xDATA_V`` magic it is read as V001 (AG500:
        12 channels, 200 Hz, no header).
    lenient:
        Read what a strict reader refuses, with a warning: a trailing partial
        sample is dropped, implausible positions are kept.
    layout:
        Layout (or built-in name, or ``.toml``/``.json`` file) for
        :meth:`PosFile.to_recording`; it must have the file's channel count.
        Default: the layout the header describes.

    Raises
    ------
    FormatError
        A malformed file, naming the file and the byte offset: a bad header, a
        partial sample, a description (``ChannelNames`` …) that does not fit the
        file, or a value no articulograph produces (|x|, |y|, |z| > 2000 mm,
        NaN in only some of x, y, z, an angle beyond ±2000° or an rms beyond
        ±1e5; ``docs/formats.md``). The check reads every sample once, through
        a buffer of one block, not through the memory map: the file's pages
        join the process's memory only when its samples are used.
    """
    p = Path(path)
    head, size = probe(p)
    header, described, info = read_pos_header(p, head, size)
    data = map_samples(p, header, size, POS_VALUES, lenient)
    check_samples(
        data, p, lenient, lambda f, c, a: value_offset(header, f, c, a), header.header_size
    )
    lay = described if layout is None else resolve_layout(layout, header.n_channels, p)
    tool = info.provenance.tool or header.fields.get("Generator") or f"AG50x .pos {header.version}"
    return PosFile(p, header, data, lay, info.with_source(str(p), tool))


def as_samples(
    data: np.ndarray | FrameBlock, values: int = POS_VALUES, n_channels: int | None = None
) -> np.ndarray:
    """``(n, ch, values)`` C-contiguous little-endian float32, checked, ready to write."""
    arr = data.to_pos_array() if isinstance(data, FrameBlock) else np.asarray(data)
    if arr.ndim != 3 or arr.shape[2] != values:
        raise UsageError(f"AG50x data: shape {arr.shape}, expected (n, ch, {values})")
    if n_channels is not None and arr.shape[1] != n_channels:
        raise UsageError(f"AG50x data: {arr.shape[1]} channels, the file has {n_channels}")
    return np.ascontiguousarray(arr, dtype=_FLOAT)


def write_samples(f: IO[bytes], arr: np.ndarray) -> None:
    """Write what :func:`as_samples` returned, without another copy."""
    f.write(arr.reshape(-1).view(np.uint8).data)


def header_bytes(
    version: str, n_channels: int, rate_hz: float, extra_fields: Mapping[str, str] | None
) -> bytes:
    """The header of a new file (``b""`` for V001), with the options checked."""
    if version not in VERSIONS:
        raise UsageError(f"version: {version!r} is not one of {', '.join(VERSIONS)}")
    if not 1 <= n_channels <= MAX_CHANNELS:
        raise UsageError(f"pos: {n_channels} channels, expected 1..{MAX_CHANNELS}")
    check_rate(float(rate_hz), None)
    if version == "V001":
        if n_channels != V001_CHANNELS or float(rate_hz) != V001_RATE_HZ or extra_fields:
            raise UsageError(
                f"version: V001 (AG500) has no header: it holds exactly {V001_CHANNELS} "
                f"channels at {V001_RATE_HZ:g} Hz and no extra fields "
                f"(got {n_channels} channels at {rate_hz:g} Hz)"
            )
        return b""
    extra = dict(extra_fields or {})
    for key in (KEY_CHANNELS, KEY_RATE):
        if key in extra:
            raise UsageError(f"pos extra_fields: {key} is set from the data, not from extra fields")
    return build_header(
        version, {KEY_CHANNELS: str(n_channels), KEY_RATE: _rate_text(rate_hz), **extra}
    )


def described_header(
    path: PathLike,
    version: str,
    n_channels: int,
    rate_hz: float,
    extra_fields: Mapping[str, str] | None,
    layout: SensorLayout | None,
    info: RecordingInfo | None,
) -> bytes:
    """The header of a new file: :func:`header_bytes` with ``extra_fields`` plus, in
    V003, the lines that describe ``layout`` and ``info`` (``Ch1 … ChN`` and the
    default info if only one of them is given).

    Without ``layout`` and ``info``, ``extra_fields`` is written as given. With
    either, ``extra_fields`` must not hold the description keys, and V001/V002,
    which hold no extra lines, get one warning naming what is lost (after the
    options are checked, so a refused write does not warn).
    """
    if layout is None and info is None:
        return header_bytes(version, n_channels, rate_hz, extra_fields)
    extra = dict(extra_fields or {})
    clash = [k for k in DESCRIPTION_KEYS if k in extra]
    if clash:
        raise UsageError(
            f"extra_fields: {', '.join(clash)} come from layout and info, not from extra fields"
        )
    lay = layout or SensorLayout.generic(n_channels)
    if lay.n_channels != n_channels:
        raise UsageError(
            f"layout: {lay.name!r} has {lay.n_channels} channels, the data {n_channels}"
        )
    described = info or RecordingInfo()
    if version == "V003":
        return header_bytes(
            version, n_channels, rate_hz, {**extra, **description_fields(lay, described)}
        )
    header = header_bytes(version, n_channels, rate_hz, None)
    warn_lost(path, lay, described, (), [f"header lines {', '.join(extra)}"] if extra else [])
    return header


def write_pos(
    path: PathLike,
    data: np.ndarray | FrameBlock,
    rate_hz: float,
    *,
    version: str = "V002",
    extra_fields: Mapping[str, str] | None = None,
    layout: SensorLayout | None = None,
    info: RecordingInfo | None = None,
) -> None:
    """Write a whole ``.pos`` file atomically (temporary file, then rename).

    Parameters
    ----------
    data:
        ``(n, ch, 7)`` float32 in :data:`~emacap.model.POS_FIELDS` order, or a
        :class:`FrameBlock` (its positions mm, angles degrees, rms and extra).
    rate_hz:
        Sampling rate, Hz, written as ``SamplingFrequencyHz``.
    version:
        ``"V002"`` (default), ``"V003"`` or ``"V001"`` (12 channels, 200 Hz only).
    extra_fields:
        More ``key=value`` header lines, written verbatim after the two required ones.
    layout, info:
        The recording's sensor layout and description: V003 writes them as the
        lines :mod:`emacap.formats._describe` defines (read back by
        :func:`read_pos`); V002/V001 cannot hold them and warn once
        (:class:`~emacap.recording_info.MetadataLossWarning`) naming what is lost.
    """
    arr = data if isinstance(data, FrameBlock) else as_samples(data)
    n_channels = arr.n_channels if isinstance(arr, FrameBlock) else arr.shape[1]
    header = described_header(path, version, n_channels, rate_hz, extra_fields, layout, info)
    with atomic_output(path) as f:
        f.write(header)
        for a in range(0, len(arr), _WRITE_FRAMES):  # a FrameBlock is assembled a block at a time
            write_samples(f, as_samples(arr[a : a + _WRITE_FRAMES]))


#: Frames :func:`write_pos` assembles into ``.pos`` samples at a time (7 MB at 16 channels).
_WRITE_FRAMES = 16384


class PosWriter(IncrementalWriter):
    """Append samples to a ``.pos`` file as they arrive.

    The header has a fixed size, so the file is valid after every
    :meth:`write` that reached the disk: a crash loses at most the last
    partial sample (read it back with ``read_pos(..., lenient=True)``).

    Parameters
    ----------
    path, n_channels, rate_hz, version, extra_fields, layout, info:
        As for :func:`write_pos`.

    Examples
    --------
    >>> with PosWriter("0001.pos", 16, 250.0) as w:   # doctest: +SKIP
    ...     for block in device:
    ...         w.write(block)
    """

    def __init__(
        self,
        path: PathLike,
        n_channels: int,
        rate_hz: float,
        version: str = "V002",
        extra_fields: Mapping[str, str] | None = None,
        *,
        layout: SensorLayout | None = None,
        info: RecordingInfo | None = None,
    ) -> None:
        header = described_header(path, version, n_channels, rate_hz, extra_fields, layout, info)
        self.path = Path(path)
        self.n_channels = n_channels
        self.rate_hz = float(rate_hz)
        self.version = version
        self.n_samples = 0
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed by close()
        self._file.write(header)

    def _write(self, data: np.ndarray | FrameBlock) -> int:
        """Append ``(n, ch, 7)`` samples or a :class:`FrameBlock` of this file's channel count."""
        arr = as_samples(data, POS_VALUES, self.n_channels)
        write_samples(self._file, arr)
        return int(arr.shape[0])
