"""Edinburgh Speech Tools (EST) track files, as used by mngu0 and MOCHA-TIMIT.

::

    EST_File Track                 magic line
    DataType ascii | binary
    ByteOrder 01 | 10              binary only: 01 little-endian, 10 big-endian
    NumFrames 10
    NumChannels 84
    NumAuxChannels 0
    EqualSpace 1
    BreaksPresent true
    Channel_0 Ch1_X                one name per channel
    ...
    EST_Header_End
    data: per frame the time (s), the break flag if BreaksPresent (1 = value,
          0 = break, i.e. missing), then the channels; ascii is one line per
          frame, binary float32 in that order.

As a :class:`~emacap.model.Recording`, channels named ``<sensor>_<value>`` are
grouped into sensors; ``<value>`` is one of X Y Z phi theta RMS Extra (any case;
mngu0's ``px py pz`` also count as x y z). Frames with a break have NaN x, y, z.
The rate is taken from the frame times. Written tracks name their channels
``<sensor>_X … <sensor>_Extra`` and time frame ``i`` at ``offset + i / rate``,
where ``offset`` is the source track's first time, or ``1 / rate`` as the artk
toolkit writes it.

The recording's description goes into header lines (EST keeps any ``key value``
line): ``ChannelRoles``, ``CoordinateFrame`` and ``EmacapInfo`` (JSON, ASCII),
as in a ``.pos`` V003 header (:mod:`emacap.formats._describe`); the sensor
names are in the channel names. A track holds everything of the description.
"""

from __future__ import annotations

import functools
import os
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Union

import numpy as np

from ..atomic import atomic_output
from ..errors import FormatError, UsageError
from ..model import POS_FIELDS, Channel, FrameBlock, Recording, SensorLayout
from ._describe import (
    DESCRIPTION_KEYS,
    KEY_NAMES,
    check_positions,
    check_rate,
    description_fields,
    parse_description,
)
from ._io import parse_floats
from .pos import LayoutSpec, resolve_layout

__all__ = [
    "EstTrack",
    "read_est",
    "write_est",
    "write_est_recording",
    "track_to_recording",
    "recording_to_track",
    "read_est_recording",
    "is_est",
]

PathLike = Union[str, "os.PathLike[str]"]
MAGIC = b"EST_File Track"
HEADER_END = b"EST_Header_End\n"
#: Channel-name suffix → index in :data:`~emacap.model.POS_FIELDS`.
SUFFIXES = {
    "x": 0, "px": 0, "y": 1, "py": 1, "z": 2, "pz": 2,
    "phi": 3, "theta": 4, "rms": 5, "extra": 6,
}  # fmt: skip
#: The names written, artk style.
WRITE_SUFFIXES = ("X", "Y", "Z", "phi", "theta", "RMS", "Extra")
_CHANNEL_KEY = re.compile(r"Channel_(\d+)")


@dataclass(eq=False)
class EstTrack:
    """An EST track.

    Attributes
    ----------
    times : (n,) float64
        Frame times, seconds.
    values : (n, c) float32
        Channel values.
    breaks : (n,) bool
        True where the frame is a break (no value).
    channel_names : list[str]
        ``c`` names, in column order.
    fields : dict[str, str]
        Every other header line (``DataType``, ``EqualSpace`` …) verbatim, in order.
    row_offsets : (n,) int64 or None
        Byte offset of each frame in the file read (None for a track made in memory).
    """

    times: np.ndarray
    values: np.ndarray
    breaks: np.ndarray
    channel_names: list[str]
    fields: dict[str, str] = field(default_factory=dict)
    row_offsets: np.ndarray | None = None

    @property
    def n_frames(self) -> int:
        return int(self.values.shape[0])


def is_est(head: bytes) -> bool:
    """Whether a file's first bytes are an EST track's magic."""
    return head.startswith(MAGIC)


def _parse_header(path: Path, blob: bytes) -> tuple[dict[str, str], list[str], int]:
    if not blob.startswith(MAGIC + b"\n"):
        if MAGIC.startswith(blob[: len(MAGIC)]):
            raise FormatError("truncated: file ends inside the magic", path, len(blob))
        raise FormatError(f"wrong magic {blob[:14]!r} (expected b'EST_File Track')", path, 0)
    end = blob.find(HEADER_END)
    if end < 0:
        raise FormatError("truncated: no EST_Header_End line", path, len(blob))
    fields: dict[str, str] = {}
    names: dict[int, str] = {}
    pos = len(MAGIC) + 1
    for raw in blob[pos:end].split(b"\n"):
        line = raw.decode("latin-1").strip()
        if line:
            key, _, value = line.partition(" ")
            m = _CHANNEL_KEY.fullmatch(key)
            if m:
                names[int(m.group(1))] = value.strip()
            else:
                fields[key] = value.strip()
        pos += len(raw) + 1
    n_ch = _int_field(path, fields, "NumChannels", blob)
    if n_ch > len(blob):  # every channel takes bytes in every frame; stop absurd counts early
        raise FormatError(
            f"NumChannels {n_ch} is more than the file can hold", path, blob.find(b"NumChannels")
        )
    if sorted(names) != list(range(len(names))) or (names and len(names) != n_ch):
        raise FormatError(f"Channel_N lines do not number 0..{n_ch - 1}", path, len(MAGIC) + 1)
    return fields, [names.get(i, f"ch{i}") for i in range(n_ch)], end + len(HEADER_END)


def _int_field(path: Path, fields: dict[str, str], key: str, blob: bytes) -> int:
    text = fields.get(key)
    if text is None or not (text.isascii() and text.isdigit()):
        at = blob.find(key.encode())
        raise FormatError(f"{key} {text!r}: expected a whole number", path, max(at, 0))
    return int(text)


def read_est(path: PathLike) -> EstTrack:
    """Read an ascii or binary EST track.

    Raises
    ------
    FormatError
        Wrong magic, missing header end, bad counts, aux channels, or data that
        does not hold ``NumFrames`` whole frames.
    """
    p = Path(path)
    try:
        blob = p.read_bytes()
    except OSError as e:
        raise FormatError(f"cannot read: {e.strerror}", p) from None
    fields, names, data_at = _parse_header(p, blob)
    n = _int_field(p, fields, "NumFrames", blob)
    if fields.get("NumAuxChannels", "0") != "0":
        raise FormatError("aux channels are not supported", p, blob.find(b"NumAuxChannels"))
    breaks_col = fields.get("BreaksPresent", "false").lower() == "true"
    cols = 1 + int(breaks_col) + len(names)
    kind = fields.get("DataType", "ascii")
    if kind == "binary":
        order = {"01": "<", "10": ">"}.get(fields.get("ByteOrder", ""))
        if order is None:
            raise FormatError(
                f"ByteOrder {fields.get('ByteOrder')!r}: expected 01 or 10",
                p,
                blob.find(b"ByteOrder"),
            )
        want = n * cols * 4
        have = len(blob) - data_at
        if have != want:
            raise FormatError(
                f"binary data is {have} bytes, {n} frames x {cols} float32 need {want}",
                p,
                data_at + min(have, want),
            )
        table = np.frombuffer(blob, f"{order}f4", n * cols, data_at).reshape(n, cols)
        rows = data_at + np.arange(n, dtype=np.int64) * cols * 4
    elif kind == "ascii":
        table, rows = _ascii_table(p, blob, data_at, n, cols)
    else:
        raise FormatError(f"DataType {kind!r}: expected ascii or binary", p, blob.find(b"DataType"))
    times = table[:, 0].astype(np.float64)
    breaks = table[:, 1] == 0 if breaks_col else np.zeros(n, bool)
    values = np.ascontiguousarray(table[:, 1 + int(breaks_col) :], dtype=np.float32)
    return EstTrack(times, values, breaks, names, fields, rows)


def _ascii_table(
    path: Path, blob: bytes, at: int, n: int, cols: int
) -> tuple[np.ndarray, np.ndarray]:
    lines = blob[at:].split(b"\n")
    if lines and lines[-1].strip() == b"":
        lines.pop()
    if len(lines) != n:
        raise FormatError(f"{len(lines)} data lines, NumFrames says {n}", path, len(blob))
    out = np.empty((n, cols), np.float64)
    rows = np.empty(n, np.int64)
    pos = at
    for i, line in enumerate(lines):
        out[i] = parse_floats(line.split(), cols, f"frame {i} {line[:40]!r}", path, pos)
        rows[i] = pos
        pos += len(line) + 1
    return out, rows


ASCII_BLOCK = 8192  # frames formatted per write (and per progress step)


def _ascii_rows(times: np.ndarray, flags: np.ndarray, values: np.ndarray) -> str:
    """``time<TAB>flag <TAB>v v v …`` lines: times to 1 µs, values to 9 significant digits."""
    row = "%.6f\t%d \t" + " ".join(["%.9g"] * values.shape[1]) + "\n"
    table = np.column_stack([times, flags, values.astype(np.float64)])
    return "".join(row % tuple(r) for r in table.tolist())


_Rows = Callable[[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]]


def write_est(
    path: PathLike,
    track: EstTrack,
    *,
    binary: bool = False,
    byte_order: str = "01",
    wrap: Callable[[Iterable[int], int], Iterable[int]] | None = None,
) -> None:
    """Write an EST track atomically, ascii (default) or binary float32.

    ``byte_order`` (binary only): ``"01"`` little-endian, ``"10"`` big-endian.
    Header lines in ``track.fields`` other than the ones this writer sets are
    kept, in order. ``wrap(starts, n_blocks)``, if given, wraps the loop over
    :data:`ASCII_BLOCK`-frame blocks of an ascii track (a progress bar: an hour
    of 16 sensors is ~1 GB of text).
    """
    rows = functools.partial(_slice_rows, track)
    _write_rows(path, track.n_frames, track.channel_names, track.fields, rows,
                binary=binary, byte_order=byte_order, wrap=wrap)  # fmt: skip


def _slice_rows(track: EstTrack, start: int, end: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return track.times[start:end], track.breaks[start:end], track.values[start:end]


def write_est_recording(
    path: PathLike,
    rec: Recording,
    *,
    binary: bool = False,
    byte_order: str = "01",
    wrap: Callable[[Iterable[int], int], Iterable[int]] | None = None,
) -> None:
    """Write ``rec`` as the track :func:`recording_to_track` makes, the same bytes as
    :func:`write_est` of it, but :data:`ASCII_BLOCK` frames at a time from
    ``rec.frames``: a memory-mapped recording is never copied whole."""
    names, fields, offset = _track_header(rec)
    rows = functools.partial(_track_rows, rec, offset)
    _write_rows(path, len(rec.frames), names, fields, rows,
                binary=binary, byte_order=byte_order, wrap=wrap)  # fmt: skip


def _write_rows(
    path: PathLike,
    n: int,
    channel_names: list[str],
    fields: dict[str, str],
    rows: _Rows,
    *,
    binary: bool,
    byte_order: str,
    wrap: Callable[[Iterable[int], int], Iterable[int]] | None,
) -> None:
    """The header, then ``rows(start, end)`` (times s, breaks, values) block by block."""
    if byte_order not in ("01", "10"):
        raise UsageError(f"byte_order: {byte_order!r}, expected '01' or '10'")
    own = {
        "DataType": "binary" if binary else "ascii",
        **({"ByteOrder": byte_order} if binary else {}),
        "NumFrames": str(n),
        "NumChannels": str(len(channel_names)),
        "NumAuxChannels": "0",
        "EqualSpace": fields.get("EqualSpace", "1"),
        "BreaksPresent": "true",
    }
    kept = {k: v for k, v in fields.items() if k not in own and k != "ByteOrder"}
    lines = ["EST_File Track", *(f"{k} {v}" for k, v in own.items())]
    lines += [f"Channel_{i} {name}" for i, name in enumerate(channel_names)]
    lines += [f"{k} {v}".rstrip() for k, v in kept.items()]
    starts: Iterable[int] = range(0, n, ASCII_BLOCK)
    if wrap is not None and not binary:
        starts = wrap(starts, -(-n // ASCII_BLOCK))
    with atomic_output(path) as f:
        f.write(("\n".join(lines) + "\n").encode("latin-1") + HEADER_END)
        for i in starts:
            times, breaks, values = rows(i, i + ASCII_BLOCK)
            flags = np.where(breaks, 0.0, 1.0)
            if binary:
                table = np.column_stack([times, flags, values])
                f.write(table.astype("<f4" if byte_order == "01" else ">f4").tobytes())
            else:
                f.write(_ascii_rows(times, flags, values).encode())


def _sensor_groups(track: EstTrack, source: str | None) -> tuple[list[str], np.ndarray]:
    """Sensor names and a ``(c,)`` map: column → (sensor index * 7 + value index)."""
    sensors: list[str] = []
    where = np.empty(len(track.channel_names), np.int64)
    for i, name in enumerate(track.channel_names):
        sensor, _, suffix = name.rpartition("_")
        if not sensor or suffix.lower() not in SUFFIXES:
            raise FormatError(
                f"channel {name!r} is not <sensor>_<{'|'.join(WRITE_SUFFIXES)}>: "
                "this track holds no sensor positions",
                source,
            )
        if sensor not in sensors:
            sensors.append(sensor)
        where[i] = sensors.index(sensor) * len(POS_FIELDS) + SUFFIXES[suffix.lower()]
    if len(set(where.tolist())) != len(where):
        raise FormatError("a sensor value appears in two channels", source)
    return sensors, where


def _rate(times: np.ndarray, source: str | None) -> float:
    if len(times) < 2:
        raise FormatError("fewer than 2 frames: the rate is unknown", source)
    dt = float(np.median(np.diff(times)))
    if not dt > 0:
        raise FormatError("frame times do not increase", source)
    rate = round(1.0 / dt, 3)
    check_rate(rate, source or "<EST track>")
    return rate


def track_to_recording(
    track: EstTrack, layout: LayoutSpec = None, source: str | None = None, *, lenient: bool = False
) -> Recording:
    """A :class:`Recording` from a track of ``<sensor>_<value>`` channels.

    Values a track lacks are NaN (positions, angles, rms) or 0 (extra).
    ``layout`` defaults to the layout the header describes (``ChannelRoles``,
    ``EmacapInfo``), else the sensor names found in the channel names. Positions
    no articulograph produces are a ``FormatError`` unless ``lenient``.
    """
    sensors, where = _sensor_groups(track, source)
    rate = _rate(track.times, source)
    n = track.n_frames
    flat = np.full((n, len(sensors) * len(POS_FIELDS)), np.nan, np.float32)
    flat[:, len(POS_FIELDS) - 1 :: len(POS_FIELDS)] = 0.0
    flat[:, where] = track.values
    data = flat.reshape(n, len(sensors), len(POS_FIELDS))
    data[track.breaks, :, :3] = np.nan
    where_from = source or "<EST track>"
    rows = track.row_offsets
    check_positions(_held_positions(data, where), where_from, lenient,
                    lambda f, c, a: None if rows is None else int(rows[f]))  # fmt: skip
    described, info = parse_description(
        track.fields, len(sensors), where_from, lambda k: None, names=sensors
    )
    if layout is not None:
        lay = resolve_layout(layout, len(sensors), source)
    elif described is None or described.name == KEY_NAMES:  # no stored layout to name it
        chans = described.channels if described else tuple(Channel(x) for x in sensors)
        lay = SensorLayout("est", chans, "sensors of an EST track")
    else:
        lay = described
    fb = FrameBlock.from_pos_array(data, rate_hz=rate)
    meta = {
        "format": "est",
        "est_header": {k: v for k, v in track.fields.items() if k not in DESCRIPTION_KEYS},
        "est_time_offset_s": float(track.times[0]) if n else 1.0 / rate,
    }
    if source is not None:
        info = info.with_source(source, info.provenance.tool or "EST track")
    return Recording(lay, fb, rate, metadata=meta, source=source, info=info)


def _held_positions(data: np.ndarray, where: np.ndarray) -> np.ndarray:
    """x, y, z as the plausibility check sees them: an axis the track lacks (NaN by
    construction, not in the file) copies an axis it holds, so a sensor with x and y
    only is not "partly NaN"."""
    pos = data[:, :, :3]
    held = np.zeros((data.shape[1], 3), bool)
    for w in where.tolist():
        sensor, value = divmod(w, len(POS_FIELDS))
        if value < 3:
            held[sensor, value] = True
    partial = np.flatnonzero(held.any(axis=1) & ~held.all(axis=1))
    if len(partial) == 0:
        return pos
    pos = pos.copy()
    for s in partial.tolist():
        pos[:, s, ~held[s]] = pos[:, s, [int(np.argmax(held[s]))]]
    return pos


def recording_to_track(rec: Recording) -> EstTrack:
    """An EST track of ``<name>_X … <name>_Extra`` channels for each sensor.

    Frames where no sensor is tracked are written as breaks. The track holds a
    copy of every sample; :func:`write_est_recording` writes the same file
    without one.
    """
    names, fields, offset = _track_header(rec)
    times, breaks, values = _track_rows(rec, offset, 0, len(rec.frames))
    return EstTrack(times, values, breaks, names, fields)


def _track_header(rec: Recording) -> tuple[list[str], dict[str, str], float]:
    """The channel names, header fields and first frame time (s) of ``rec``'s track."""
    offset = float(rec.metadata.get("est_time_offset_s", 1.0 / rec.rate_hz))
    names = [f"{c.name}_{s}" for c in rec.layout.channels for s in WRITE_SUFFIXES]
    own = dict(rec.metadata.get("est_header", {}))
    described = description_fields(rec.layout, rec.info, ascii=True)
    keep = {
        "EqualSpace": "1",
        **{k: v for k, v in own.items() if k not in DESCRIPTION_KEYS},
        **{k: v for k, v in described.items() if k != KEY_NAMES},  # names: in the channels
    }
    return names, keep, offset


def _track_rows(
    rec: Recording, offset: float, start: int, end: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frames ``start:end`` of ``rec`` as track rows: times (s), breaks, ``(m, ch * 7)`` values."""
    block = rec.frames[start:end]
    m, ch = len(block), block.n_channels
    breaks = np.asarray(~block.valid().any(axis=1)) if ch else np.ones(m, bool)
    times = offset + np.arange(start, start + m) / rec.rate_hz
    # not (m, -1): a header-only file has m = 0
    return times, breaks, block.to_pos_array().reshape(m, ch * len(POS_FIELDS))


def read_est_recording(
    path: PathLike, layout: LayoutSpec = None, *, lenient: bool = False
) -> Recording:
    """:func:`read_est` then :func:`track_to_recording`."""
    return track_to_recording(read_est(path), layout, source=str(path), lenient=lenient)
