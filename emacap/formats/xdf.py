"""XDF files (LabRecorder) read through pyxdf: a MoCap stream as a recording.

An XDF file holds any number of LSL streams, each with its header XML, samples
with their timestamps, and clock offsets of its source's clock to the
recorder's. pyxdf applies the clock offsets (``synchronize_clocks``, with clock
resets handled) and, for regular streams, replaces jittery stamps by a fitted
grid (``dejitter_timestamps``); :func:`read_xdf_streams` returns every stream
so, on the recorder's clock, in seconds.

:func:`read_xdf` opens the file's MoCap stream (type ``MoCap``, or ``EMA`` of
``EMA-LSL-1``) as a :class:`~emacap.model.Recording`:

* sensors and fields from the channel meta-data in the stream's
  ``desc/channels/channel`` (the XDF MoCap conventions: ``marker``, ``type``
  ``PositionX/Y/Z``, ``OrientationH/P``, ``unit``), as emacap's LSL outlet
  writes them (``EMA-LSL-2``, :mod:`emacap.protocols.lsl`); sensor names from
  ``desc/emacap/sensors`` when present, else the markers, else the label
  stems. Positions in meters or centimeters are scaled to mm; a field a stream
  has no channel for is NaN (angles, rms) or 0 (extra);
* the stamps are read with pyxdf's clock sync but without its dejitter: that
  fits a line over the sample index, which would squeeze a sample the source
  never sent (an upstream loss, stamped by emacap's outlet at its real instant)
  out of the time line. Instead ``seq`` is each stamp on the nominal rate's
  grid (first sample 0; the grid's origin the median over all stamps, so a
  jittered first stamp does not shift it), a missing seq a NaN frame
  (:func:`emacap.gaps.fill_gaps`); ``device_time_ns`` and ``host_time_ns`` are
  the synchronized stamps, ns;
* the audio from the first stream of type ``Audio`` (samples at its nominal
  rate, integer formats scaled to ±1, its origin found the same way), cut or zero-padded so that its
  sample 0 is at the first EMA sample's instant; a channel of type ``Sync`` is
  ``info.sync_channel``.

A file with no MoCap stream is a ``FormatError`` naming the streams it has.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, BinaryIO, Union

import numpy as np

from ..errors import FormatError
from ..gaps import fill_gaps
from ..model import POS_FIELDS, FrameBlock, Recording
from ..recording_info import RecordingInfo
from ..sensors import decide_layout
from ._describe import check_positions, check_rate

__all__ = ["XdfStream", "read_xdf_streams", "read_xdf", "MOCAP_TYPES"]

PathLike = Union[str, "os.PathLike[str]"]

#: Stream types read as EMA (case-insensitive): MoCap, and EMA-LSL-1's ``EMA``.
MOCAP_TYPES = ("mocap", "ema")
_FIELD_OF_TYPE = {"positionx": "x", "positiony": "y", "positionz": "z",
                  "orientationh": "phi", "orientationp": "theta", "rms": "rms",
                  "extra": "extra"}  # fmt: skip
_FULL_SCALE = {"int8": 128.0, "int16": 32768.0, "int32": 2147483648.0}
_MM_PER_UNIT = {"": 1.0, "mm": 1.0, "millimeters": 1.0, "millimeter": 1.0, "cm": 10.0,
                "centimeters": 10.0, "centimeter": 10.0, "m": 1000.0, "meters": 1000.0,
                "meter": 1000.0}  # fmt: skip


@dataclass
class XdfStream:
    """One stream of an XDF file, as pyxdf reads it.

    Attributes
    ----------
    stream_id : int
        The stream's id in the file.
    name, type, channel_format : str
        From the stream header.
    channel_count : int
    nominal_srate : float
        Hz; 0 for irregular streams (markers).
    time_stamps : (n,) float64
        Seconds on the recorder's clock (after clock sync and dejitter, as asked).
    time_series : (n, channel_count) array, or a list of lists of str for string streams.
    channels : list of dict
        Per channel the fields of ``desc/channels/channel`` (``label``, ``type``,
        ``unit``, ``marker`` …), as strings; empty when the header has none.
    desc : dict
        The stream's ``desc`` as pyxdf parses it (values are lists).
    footer : dict
        The stream footer (``first_timestamp``, ``last_timestamp``, ``sample_count``).
    clock_times, clock_values : (k,) float64
        The clock offset measurements: when (s, source clock) and the offset (s).
    """

    stream_id: int
    name: str
    type: str
    channel_count: int
    channel_format: str
    nominal_srate: float
    time_stamps: np.ndarray
    time_series: Any
    channels: list[dict[str, str]] = field(default_factory=list)
    desc: dict[str, Any] = field(default_factory=dict)
    footer: dict[str, Any] = field(default_factory=dict)
    clock_times: np.ndarray = field(default_factory=lambda: np.zeros(0))
    clock_values: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def n_samples(self) -> int:
        return len(self.time_stamps)


def _first(d: Any, key: str, default: str = "") -> str:
    v = d.get(key) if isinstance(d, dict) else None
    if isinstance(v, list) and v:
        v = v[0]
    return default if v is None or isinstance(v, dict) else str(v).strip()


def _desc(info: dict[str, Any]) -> dict[str, Any]:
    d = info.get("desc") or [None]
    return d[0] if isinstance(d[0], dict) else {}


def _channels(desc: dict[str, Any]) -> list[dict[str, str]]:
    chans = desc.get("channels") or [None]
    if not isinstance(chans[0], dict):
        return []
    return [{k: _first(c, k) for k in c} for c in chans[0].get("channel") or []
            if isinstance(c, dict)]  # fmt: skip


def _flat(node: Any) -> dict[str, Any]:
    return {k: (_first(node, k) if isinstance(v, list) and v and not isinstance(v[0], dict) else v)
            for k, v in node.items()} if isinstance(node, dict) else {}  # fmt: skip


def read_xdf_streams(
    path: PathLike,
    *,
    synchronize_clocks: bool = True,
    dejitter_timestamps: bool = True,
    stream_ids: Sequence[int] | None = None,
) -> list[XdfStream]:
    """Every stream of an XDF file (or those of ``stream_ids``), in stream-id order.

    Parameters
    ----------
    stream_ids:
        Load only these streams (pyxdf skips the others' samples).
    synchronize_clocks, dejitter_timestamps:
        Passed to ``pyxdf.load_xdf`` (both on: stamps on the recorder's clock,
        clock resets handled, regular streams on a fitted grid).

    Raises
    ------
    FormatError
        Not an XDF file, or one pyxdf cannot read, naming the file.
    """
    import pyxdf

    p = Path(path)
    _check_magic(p)
    # pyxdf logs benign notes (a stream without clock offsets: "Segments and
    # clock-segments differ") that would break the CLI's one-line output
    log = logging.getLogger("pyxdf.pyxdf")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        with _fast_chunks():
            streams, _ = pyxdf.load_xdf(
                str(p), select_streams=list(stream_ids) if stream_ids is not None else None,
                synchronize_clocks=synchronize_clocks, dejitter_timestamps=dejitter_timestamps)
    except Exception as e:  # noqa: BLE001 - pyxdf raises plain exceptions of many kinds
        raise FormatError(f"pyxdf cannot read it ({type(e).__name__}: {e})", p) from None
    finally:
        log.setLevel(level)
    out = []
    for s in streams:
        info = s["info"]
        desc = _desc(info)
        footer = s.get("footer", {}).get("info", {}) if isinstance(s.get("footer"), dict) else {}
        out.append(XdfStream(
            stream_id=int(info["stream_id"]),
            name=_first(info, "name"),
            type=_first(info, "type"),
            channel_count=int(_first(info, "channel_count", "0")),
            channel_format=_first(info, "channel_format"),
            nominal_srate=float(_first(info, "nominal_srate", "0") or 0),
            time_stamps=np.asarray(s["time_stamps"], np.float64),
            time_series=s["time_series"],
            channels=_channels(desc),
            desc=desc,
            footer=_flat(footer),
            clock_times=np.asarray(s.get("clock_times", []), np.float64),
            clock_values=np.asarray(s.get("clock_values", []), np.float64),
        ))  # fmt: skip
    return sorted(out, key=lambda st: st.stream_id)


def _runs(raw: np.ndarray, n: int, width: int) -> tuple[list[tuple[int, int, int]], int]:
    """The runs of samples with the same stamp flag, ``(first, count, 0|8)``, in the
    bytes of a Samples chunk after its count; and the bytes the ``n`` samples take."""
    runs = []
    pos = k = 0
    while k < n:
        if pos >= len(raw):
            raise EOFError(f"samples chunk ends after {k} of {n} samples")
        flag = int(raw[pos])
        if flag not in (0, 8):
            raise ValueError(f"timestamp size {flag} (0 or 8) at sample {k}")
        stride = 1 + flag + width
        run, window = 0, 16
        while k + run < n:  # a growing window: a long run costs few comparisons
            at = pos + run * stride
            fits = min(n - k - run, window, (len(raw) - at) // stride)
            if fits <= 0:
                raise EOFError(f"samples chunk ends inside sample {k + run} of {n}")
            other = raw[at : at + fits * stride : stride] != flag
            if other.any():
                run += int(other.argmax())
                break
            run += fits
            window *= 4
        runs.append((k, run, flag))
        pos += run * stride
        k += run
    return runs, pos


def _read_chunk3(f: BinaryIO, s: Any) -> tuple[int, np.ndarray, Any]:
    """pyxdf's ``_read_chunk3`` (one Samples chunk: count, stamps, values), vectorized.

    pyxdf reads a numeric chunk sample by sample in Python (about 4 µs a
    sample: 25 s for two minutes of 48 kHz audio). A sample is ``[0|8][f64
    stamp if 8][values]``, so a run of samples with the same stamp flag has a
    fixed stride: the runs are found with a few numpy comparisons each (a run
    per stamp LabRecorder writes, since it leaves out the stamps the nominal
    rate deduces), then every sample's values and stamp are gathered at once.
    Deduced stamps are accumulated sample by sample as pyxdf does
    (``np.add.accumulate`` adds in order), so the result is pyxdf's to the bit
    (``tests/test_xdf_fast.py``). String streams go to pyxdf's own reader. The
    file position ends just past the chunk, as pyxdf's does.
    """
    from pyxdf import pyxdf as px

    if s.fmt == "string":
        return _PYXDF_READ_CHUNK3(f, s)  # type: ignore[no-any-return]
    n = px._read_varlen_int(f)
    if n == 0:
        return 0, np.zeros(0), np.zeros((0, s.nchns), s.dtype)
    width = s.nchns * s.dtype.itemsize
    start = f.tell()
    raw = np.frombuffer(f.read(n * (9 + width)), np.uint8)
    try:
        runs, end = _runs(raw, n, width)
    except (EOFError, ValueError):
        f.seek(start)  # pyxdf scans forward for the next boundary chunk from here
        raise
    f.seek(start + end)
    first, count, flags = (np.array(c, np.int64) for c in zip(*runs, strict=True))
    strides = 1 + flags + width
    run_start = np.concatenate([[0], np.cumsum(count * strides)[:-1]])
    of_run = np.repeat(np.arange(len(runs)), count)
    offset = run_start[of_run] + (np.arange(n) - first[of_run]) * strides[of_run]
    stamped = flags[of_run] == 8
    values = raw[(offset + 1 + flags[of_run])[:, None] + np.arange(width)]
    values = values.view(s.dtype_le).reshape(n, s.nchns).astype(s.dtype)
    stamps = np.empty(n)
    stamps[stamped] = raw[(offset[stamped] + 1)[:, None] + np.arange(8)].view("<f8").ravel()
    last = s.last_timestamp
    for r0, rn, flag in runs:
        if flag:
            last = float(stamps[r0 + rn - 1])
        else:  # last + tdiff, sample by sample, as pyxdf deduces them
            acc = np.full(rn + 1, s.tdiff)
            acc[0] = last
            stamps[r0 : r0 + rn] = np.add.accumulate(acc)[1:]
            last = float(stamps[r0 + rn - 1])
    s.last_timestamp = last
    return n, stamps, values


_PYXDF_READ_CHUNK3: Any = None
_PATCH = threading.Lock()


@contextlib.contextmanager
def _fast_chunks() -> Iterator[None]:
    """pyxdf's sample reader replaced by :func:`_read_chunk3` while emacap loads a file.

    pyxdf (pinned in the lock file) has no hook for its chunk parsing; its
    ``load_xdf`` looks ``_read_chunk3`` up in its module at every chunk, so
    the module attribute is swapped, under a lock, and put back afterwards.
    """
    global _PYXDF_READ_CHUNK3
    from pyxdf import pyxdf as px

    with _PATCH:
        original = px._read_chunk3
        _PYXDF_READ_CHUNK3 = original
        px._read_chunk3 = _read_chunk3
        try:
            yield
        finally:
            px._read_chunk3 = original


def _check_magic(p: Path) -> None:
    try:
        with open(p, "rb") as f:
            magic = f.read(4)
    except OSError as e:
        raise FormatError(f"cannot read: {e.strerror}", p) from None
    if magic != b"XDF:":
        raise FormatError(f"wrong magic {magic!r} (expected b'XDF:')", p, 0)


def _headers(p: Path) -> list[dict[str, Any]]:
    """The stream headers alone (pyxdf seeks past the samples): id, name, type, format …"""
    import pyxdf

    _check_magic(p)
    try:
        return sorted(pyxdf.resolve_streams(str(p)), key=lambda h: int(h["stream_id"]))
    except Exception as e:  # noqa: BLE001 - pyxdf raises plain exceptions of many kinds
        raise FormatError(f"pyxdf cannot read it ({type(e).__name__}: {e})", p) from None


def _summary(h: dict[str, Any]) -> str:
    rate = float(h.get("nominal_srate") or 0)
    return (f"{h.get('name')!r} ({h.get('type') or 'no type'}, {h.get('channel_count')} ch "
            f"{h.get('channel_format')}" + (f" at {rate:g} Hz)" if rate else ", irregular)"))


def read_xdf(path: PathLike, *, stream: str | None = None, lenient: bool = False) -> Recording:
    """The MoCap stream of an XDF file as a recording, with its audio (module docstring).

    Parameters
    ----------
    stream:
        The name of the MoCap stream to read when the file has several (default: the first).
    lenient:
        Keep positions no articulograph produces, with a warning.

    Raises
    ------
    FormatError
        No MoCap stream (the message names the streams there are), an empty one,
        or channel meta-data that names no positions.
    """
    p = Path(path)
    headers = _headers(p)
    mocap = [h for h in headers if str(h.get("type") or "").lower() in MOCAP_TYPES
             and (stream is None or h.get("name") == stream)]  # fmt: skip
    if not mocap:
        have = "; ".join(_summary(h) for h in headers) or "none"
        which = f"named {stream!r} " if stream is not None else ""
        raise FormatError(f"no MoCap stream {which}(type MoCap or EMA); its streams: {have}", p)
    # only the MoCap and audio streams are loaded: a multimodal file's EEG or video
    # would cost pyxdf's per-sample parsing for nothing
    ids = [int(mocap[0]["stream_id"])] + [int(h["stream_id"]) for h in headers
                                          if str(h.get("type") or "").lower() == "audio"]  # fmt: skip
    streams = read_xdf_streams(p, dejitter_timestamps=False, stream_ids=ids)
    ema = next(s for s in streams if s.stream_id == ids[0])
    if ema.n_samples == 0:
        raise FormatError(f"MoCap stream {ema.name!r} has no samples", p)
    if ema.channel_format == "string":
        raise FormatError(f"MoCap stream {ema.name!r} holds strings, not numbers", p)
    rate = ema.nominal_srate
    check_rate(rate, p)
    names, index, scale = _sensor_fields(ema, p)
    data = np.asarray(ema.time_series, np.float64)
    pos = np.full((ema.n_samples, len(names), 7), np.nan, np.float64)
    pos[:, :, POS_FIELDS.index("extra")] = 0.0
    for (sensor, fi), col in index.items():
        pos[:, sensor, fi] = data[:, col] * scale.get((sensor, fi), 1.0)
    stamps = ema.time_stamps
    t0 = _grid_origin(stamps, rate)
    seq = np.rint((stamps - t0) * rate).astype(np.int64)
    seq -= seq[0]
    if np.any(np.diff(seq) <= 0):
        raise FormatError(f"MoCap stream {ema.name!r}: timestamps are not increasing on "
                          f"its {rate:g} Hz grid", p)  # fmt: skip
    ns = np.rint(stamps * 1e9).astype(np.int64)
    block = FrameBlock.from_pos_array(pos.astype(np.float32))
    block = FrameBlock(seq, ns, ns, block.positions, block.angles, block.rms, block.flags,
                       block.extra)  # fmt: skip
    if seq[-1] + 1 != len(seq):
        block = fill_gaps(block)
    check_positions(block.positions, p, lenient, lambda f, c, a: None)
    layout = replace(decide_layout(names, name=f"xdf:{ema.name}"),
                     description=f"sensors of XDF stream {ema.name!r}")
    audio, audio_rate, sync_channel, pad = _audio(streams, t0 + int(seq[0]) / rate)
    params: dict[str, Any] = {"stream": ema.name, "synchronize_clocks": True,
                              "dejitter_timestamps": False}  # fmt: skip
    if audio is not None:
        params["audio_start_samples"] = pad
    info = RecordingInfo(sync_channel=sync_channel).with_source(str(p)).with_step("read_xdf", params)
    return Recording(layout, block, rate, audio, audio_rate,
                     metadata={"xdf_stream": ema.name,
                               "xdf_first_timestamp_s": float(stamps[0]),
                               "xdf_streams": [_summary(h) for h in headers]},
                     source=str(p), info=info)  # fmt: skip


def _sensor_fields(
    s: XdfStream, path: Path
) -> tuple[list[str], dict[tuple[int, int], int], dict[tuple[int, int], float]]:
    """Sensor names, (sensor, field) → column, and the unit scales to mm."""
    chans = s.channels if len(s.channels) == s.channel_count else []
    if not chans:
        if s.channel_count % 7:
            raise FormatError(f"MoCap stream {s.name!r}: no channel meta-data and "
                              f"{s.channel_count} channels (not sensors x 7)", path)  # fmt: skip
        chans = [{"label": f"Ch{k + 1}_{f}"} for k in range(s.channel_count // 7) for f in POS_FIELDS]
    order: list[str] = []
    index: dict[tuple[int, int], int] = {}
    scale: dict[tuple[int, int], float] = {}
    for col, ch in enumerate(chans):
        label = ch.get("label", "")
        fname = _FIELD_OF_TYPE.get(ch.get("type", "").lower()) or (
            label.rsplit("_", 1)[1] if "_" in label and label.rsplit("_", 1)[1] in POS_FIELDS
            else None)  # fmt: skip
        if fname is None:
            continue  # a channel MoCap has no place for in a .pos sample
        marker = ch.get("marker") or (label.rsplit("_", 1)[0] if "_" in label else "")
        marker = marker or f"Ch{col // 7 + 1}"
        if marker not in order:
            order.append(marker)
        key = (order.index(marker), POS_FIELDS.index(fname))
        index[key] = col
        if fname in "xyz":
            unit = ch.get("unit", "").lower()
            if unit not in _MM_PER_UNIT:
                raise FormatError(f"MoCap stream {s.name!r}, channel {label or col + 1}: "
                                  f"unknown position unit {unit!r}", path)  # fmt: skip
            scale[key] = _MM_PER_UNIT[unit]
    if not any(f < 3 for _, f in index):
        raise FormatError(f"MoCap stream {s.name!r}: no channel of type PositionX/Y/Z", path)
    sensors = s.desc.get("emacap") or [None]
    given = _sensor_list(sensors[0])
    names = given if len(given) == len(order) else order
    return names, index, scale


def _sensor_list(emacap_desc: Any) -> list[str]:
    if not isinstance(emacap_desc, dict):
        return []
    sens = emacap_desc.get("sensors") or [None]
    if not isinstance(sens[0], dict):
        return []
    return [str(x).strip() for x in sens[0].get("sensor") or [] if str(x).strip()]


def _grid_origin(stamps: np.ndarray, rate_hz: float) -> float:
    """The instant of the first sample on the nominal grid that fits ``stamps`` best, s."""
    k = np.rint((stamps - stamps[0]) * rate_hz)
    return float(stamps[0] + np.median(stamps - stamps[0] - k / rate_hz))


def _audio(
    streams: Sequence[XdfStream], t0_s: float
) -> tuple[np.ndarray | None, float | None, int | None, int]:
    """The first audio stream from ``t0_s`` on: samples, rate, sync channel, and the
    samples cut (> 0) or zero-padded (< 0) at its start."""
    for s in streams:
        if s.type.lower() != "audio" or s.nominal_srate <= 0 or s.n_samples == 0:
            continue
        if s.channel_format == "string":
            continue
        rate = s.nominal_srate
        samples = np.asarray(s.time_series, np.float32).reshape(s.n_samples, -1)
        if s.channel_format in _FULL_SCALE:  # integer PCM to the float32 +-1 of emacap's audio
            samples /= _FULL_SCALE[s.channel_format]
        start = int(round((t0_s - _grid_origin(s.time_stamps, rate)) * rate))
        if start >= 0:
            samples = samples[start:]
        else:
            samples = np.concatenate([np.zeros((-start, samples.shape[1]), np.float32), samples])
        types = [c.get("type", "").lower() for c in s.channels]
        sync = types.index("sync") if len(types) == samples.shape[1] and "sync" in types else None
        return samples, rate, sync, start
    return None, None, None, 0
