"""The trial file, ``NNNN.h5``: raw EMA frames and audio blocks, crash-safe.

While a trial records, :class:`TrialWriter` appends to an HDF5 file in SWMR
mode (single writer, multiple readers: a viewer may read it live, and a killed
writer leaves it readable). Every dataset is chunked and resizable along its
first axis. The writer keeps what arrives in memory and appends it to the
datasets and flushes the file whenever ``flush_interval_s`` (0.25 s) has passed
since the last flush, so a crash loses at most the frames and samples of the
last interval (and a few HDF5 calls per interval, not per block, keep the cost
at real time near 1% of a core, ``docs/benchmarks.md``).

Layout (``docs/session-format.md`` is the reference)::

    /                 attrs: format="emacap-trial", format_version, state
                      ("recording" | "final" | "recovered"), rate_hz, audio_rate_hz,
                      layout (JSON), info (RecordingInfo JSON); once final also
                      sync (JSON or "null"), qa (JSON), counts (JSON)
    /ema/seq            (n,)       int64    device frame counter, no holes
    /ema/device_time_ns (n,)       int64    device clock, ns
    /ema/host_time_ns   (n,)       int64    host monotonic_ns at reception (0: filled frame)
    /ema/positions      (n, ch, 3) float32  x, y, z, mm, device frame; NaN = not tracked
    /ema/angles         (n, ch, 2) float32  phi, theta, degrees
    /ema/rms            (n, ch)    float32  device fit residual
    /ema/flags          (n,)       uint16   FrameFlag bits
    /ema/extra          (n, ch)    float32  the seventh .pos value
    /ema/gaps           (g, 2)     int64    first missing seq, frames missing
    /audio/samples      (m, ach)   float32  full scale ±1, as captured
    /audio/blocks       (k,)       compound first_sample, offset, length, host_time_ns
                                        (int64), adc_time (float64), overflow (uint8):
                                        one row per AudioBlock

Lost frames are filled before they are stored: :class:`~emacap.gaps.GapFiller`
puts a NaN frame at every missing ``seq`` (``GAP_BEFORE`` on the next delivered
frame), so frame ``i`` of the file is ``seq[0] + i`` and the ``.pos`` copy keeps
its timing; ``/ema/gaps`` lists the holes. Audio is stored as delivered, block
by block: ``offset`` is the block's position in ``/audio/samples`` and
``first_sample`` the device's count, so an overflow shows as a jump between them.

At stop, :func:`finalize_trial` reads the file back, fits the sync model
(:func:`emacap.sync.align.synchronize`: pulses, else host time), runs the QA
report, stores both as attributes, and writes the AG501-compatible ``.pos``
(V003, with layout and info) and ``.wav`` copies. Everything ``synchronize``
needs is in the file, so sync can be redone from it (:meth:`TrialData.synchronize`).
Nothing is pickled: every attribute is a number or JSON text.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FormatError, SessionError, SyncError, UsageError
from ..formats._describe import MAX_ABS_MM, check_rate
from ..formats.sidecar import dumps_json, to_jsonable
from ..gaps import GapFiller
from ..model import AudioBlock, FrameBlock, Recording, SensorLayout
from ..recording_info import RecordingInfo

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "TrialWriter",
    "TrialData",
    "read_trial_file",
    "finalize_trial",
    "Finalized",
    "sha256_file",
    "hdf5_shortfall",
]

FORMAT = "emacap-trial"
FORMAT_VERSION = 1

#: The file's name for each FrameBlock field: dtype and shape after the frame axis
#: (``ch`` = channels). ``seq`` is written last: recovery keeps a frame once its seq is on disk.
_EMA: dict[str, tuple[Any, Callable[[int], tuple[int, ...]]]] = {
    "device_time_ns": (np.int64, lambda ch: ()),
    "host_time_ns": (np.int64, lambda ch: ()),
    "positions": (np.float32, lambda ch: (ch, 3)),
    "angles": (np.float32, lambda ch: (ch, 2)),
    "rms": (np.float32, lambda ch: (ch,)),
    "flags": (np.uint16, lambda ch: ()),
    "extra": (np.float32, lambda ch: (ch,)),
    "seq": (np.int64, lambda ch: ()),
}
BLOCK_DTYPE = np.dtype([
    ("first_sample", np.int64), ("offset", np.int64), ("length", np.int64),
    ("adc_time", np.float64), ("host_time_ns", np.int64), ("overflow", np.uint8),
])  # fmt: skip
#: seq of a frame whose extent reached the disk before its data did (see recovery).
SEQ_UNWRITTEN = np.iinfo(np.int64).min
_FRAME_CHUNK = 250  # one second at 250 Hz
_AUDIO_CHUNK = 12_000  # a quarter second at 48 kHz
_BLOCK_CHUNK = 512


def _h5py() -> Any:
    import h5py

    return h5py


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class TrialWriter:
    """Append one trial's frames and audio blocks to ``path`` as they come.

    Parameters
    ----------
    path:
        The ``.h5`` file to create (an existing one is an error).
    layout:
        The sensor layout; its channel count is the frames'.
    rate_hz:
        Nominal EMA frame rate, Hz.
    audio_rate_hz, audio_channels:
        Nominal audio rate, Hz, and channels per sample (speech, sync, …).
    info:
        The trial's :class:`~emacap.recording_info.RecordingInfo` (frame,
        ``sync_channel``, prompt text, provenance).
    flush_interval_s:
        Longest time, s of ``clock``, between flushes while data arrives.
    clock:
        Monotonic seconds; the benchmark passes the data's own time.

    Raises
    ------
    SessionError
        Any write to the file failed (a full disk, an I/O error). The writer is
        then closed; what was flushed before stays readable.

    Notes
    -----
    Not thread-safe: one writer thread calls every method (the live pipeline's
    reader thread and audio callback hand their blocks to it through queues).
    Blocks are copied when written, so callers may reuse their buffers.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        layout: SensorLayout,
        *,
        rate_hz: float,
        audio_rate_hz: float = 48000.0,
        audio_channels: int = 2,
        info: RecordingInfo | None = None,
        flush_interval_s: float = 0.25,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not rate_hz > 0 or not audio_rate_hz > 0:
            raise UsageError(f"rate_hz={rate_hz}, audio_rate_hz={audio_rate_hz}: must be positive")
        if audio_channels < 1:
            raise UsageError(f"audio_channels={audio_channels}: must be at least 1")
        if not flush_interval_s > 0:
            raise UsageError(f"flush_interval_s={flush_interval_s}: must be positive")
        h5py = _h5py()
        self.path = Path(path)
        self.layout = layout
        self.n_channels = layout.n_channels
        self.audio_channels = int(audio_channels)
        self.flush_interval_s = float(flush_interval_s)
        self._clock = clock
        self._filler = GapFiller()
        self.n_frames = 0
        self.n_samples = 0
        self.n_blocks = 0
        self.closed = False
        self.error: str | None = None
        self.info = info or RecordingInfo()
        self._info_changed = False  # steps noted while recording: rewritten at close()
        ch = self.n_channels
        with self._guard("create"):
            f = h5py.File(self.path, "w-", libver="latest")
            self._file = f
            f.attrs.update({
                "format": FORMAT,
                "format_version": FORMAT_VERSION,
                "state": "recording",
                "rate_hz": float(rate_hz),
                "audio_rate_hz": float(audio_rate_hz),
                "layout": json.dumps(layout.to_dict(), ensure_ascii=False),
                "info": json.dumps(to_jsonable(self.info.to_dict()),
                                   ensure_ascii=False, allow_nan=False),
            })  # fmt: skip
            ema = f.create_group("ema")
            self._ema = {}
            for name, (dtype, tail) in _EMA.items():
                fill = SEQ_UNWRITTEN if name == "seq" else (np.nan if dtype == np.float32 else 0)
                self._ema[name] = ema.create_dataset(
                    name, (0, *tail(ch)), dtype, maxshape=(None, *tail(ch)),
                    chunks=(_FRAME_CHUNK, *tail(ch)), fillvalue=fill,
                )  # fmt: skip
            self._gaps = ema.create_dataset(
                "gaps", (0, 2), np.int64, maxshape=(None, 2), chunks=(64, 2)
            )
            audio = f.create_group("audio")
            self._samples = audio.create_dataset(
                "samples", (0, self.audio_channels), np.float32,
                maxshape=(None, self.audio_channels),
                chunks=(_AUDIO_CHUNK, self.audio_channels), fillvalue=np.nan,
            )  # fmt: skip
            self._blocks = audio.create_dataset(
                "blocks", (0,), BLOCK_DTYPE, maxshape=(None,), chunks=(_BLOCK_CHUNK,)
            )
            f.swmr_mode = True
        self._columns = {ds: _Column(ds) for ds in (*self._ema.values(), self._gaps,
                                                    self._samples, self._blocks)}
        # what the next flush writes: rows copied in as they come (the caller may reuse
        # its arrays), the audio blocks' stamps (first sample, length, ADC, host, overflow)
        self._frames = _Rows({name: (dtype, tail(ch)) for name, (dtype, tail) in _EMA.items()})
        self._audio = _Rows({"samples": (np.float32, (self.audio_channels,))})
        self._stamps: list[tuple[int, int, float, int, bool]] = []
        self._new_gaps: list[np.ndarray] = []
        self._last_flush = self._clock()

    # --- writing --------------------------------------------------------
    def write_frames(self, block: FrameBlock) -> None:
        """Append a block of frames; seq holes become NaN frames (``GapFiller``)."""
        self._check_open()
        if block.n_channels != self.n_channels:
            raise UsageError(
                f"block: {block.n_channels} channels, the trial's layout has {self.n_channels}"
            )
        before = self._filler.filled
        expected = self._filler.next_seq
        filled = self._filler(block)
        if self._filler.filled > before:
            self._new_gaps.append(_holes(block.seq, expected))
        if len(filled):
            self._frames.add(len(filled), lambda name: getattr(filled, name))
            self.n_frames += len(filled)
        with self._guard("write frames to"):
            self._flush_if_due()

    def write_audio(self, block: AudioBlock) -> None:
        """Append an audio block with its stamps (first sample, ADC and host time, overflow)."""
        self._check_open()
        if block.n_channels != self.audio_channels:
            raise UsageError(
                f"block: {block.n_channels} audio channels, the trial has {self.audio_channels}"
            )
        self._audio.add(len(block), lambda name: block.samples)
        self._stamps.append((block.first_sample, len(block), block.adc_time, block.host_time_ns,
                             block.overflow))  # fmt: skip
        self.n_samples += len(block)
        self.n_blocks += 1
        with self._guard("write audio to"):
            self._flush_if_due()

    def flush_if_due(self) -> bool:
        """Flush if ``flush_interval_s`` has passed; a writer thread calls it when idle."""
        self._check_open()
        with self._guard("flush"):
            return self._flush_if_due()

    def _flush_if_due(self) -> bool:
        if self._clock() - self._last_flush < self.flush_interval_s:
            return False
        self._flush()
        return True

    def flush(self) -> None:
        """Make everything written so far readable after a crash."""
        self._check_open()
        with self._guard("flush"):
            self._flush()

    def _flush(self) -> None:
        if self._frames.n:
            frames = self._frames.take()
            for name, ds in self._ema.items():  # in order: seq last
                self._columns[ds].append(frames[name])
        if self._new_gaps:
            self._columns[self._gaps].append(np.concatenate(self._new_gaps))
            self._new_gaps.clear()
        if self._stamps:
            rows = np.zeros(len(self._stamps), BLOCK_DTYPE)
            samples = self._columns[self._samples]
            offset = samples.rows
            for i, (first, n, adc, host, overflow) in enumerate(self._stamps):
                rows[i] = (first, offset, n, adc, host, overflow)
                offset += n
            samples.append(self._audio.take()["samples"])
            self._columns[self._blocks].append(rows)
            self._stamps.clear()
        self._file.flush()
        self._last_flush = self._clock()

    def note_step(self, name: str, params: dict[str, Any]) -> None:
        """Add a provenance step to the trial's info (the recorder's ``device_seq``).

        A file in SWMR mode cannot change its attributes, so the info is
        rewritten by :meth:`close`. After close (a failed write) it does nothing.
        """
        if self.closed:
            return
        self.info = self.info.with_step(name, params)
        self._info_changed = True

    def close(self) -> None:
        """Flush and close the SWMR file (idempotent); :func:`finalize_trial` comes next."""
        if self.closed:
            return
        with self._guard("write"):
            self._flush()
        self.closed = True
        try:
            self._file.close()
        except (OSError, RuntimeError) as e:
            if self.error is None:
                self.error = _why(e)
                raise SessionError(f"{self.path}: cannot close: {self.error}") from None
        if self._info_changed:
            try:
                with _h5py().File(self.path, "r+", libver="latest") as f:
                    f.attrs["info"] = json.dumps(to_jsonable(self.info.to_dict()),
                                                 ensure_ascii=False, allow_nan=False)
            except (OSError, RuntimeError) as e:
                self.error = _why(e)
                raise SessionError(f"{self.path}: cannot write the trial's info: "
                                   f"{self.error}") from None

    def __enter__(self) -> TrialWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check_open(self) -> None:
        if self.closed:
            why = f" after a write failure ({self.error})" if self.error else ""
            raise SessionError(f"{self.path}: the trial writer is closed{why}")

    @contextmanager
    def _guard(self, what: str) -> Iterator[None]:
        """Turn a failing write into one SessionError and close the file."""
        try:
            yield
        except (OSError, RuntimeError) as e:
            self.error = _why(e)
            self.closed = True
            try:
                if hasattr(self, "_file"):
                    self._file.close()
            except (OSError, RuntimeError):
                pass  # the file is already failing; what was flushed stays readable
            raise SessionError(
                f"{self.path}: cannot {what} the trial file: {self.error}; the trial is stopped"
            ) from None


def _as_numbered_from_zero(info: RecordingInfo, frames: FrameBlock) -> RecordingInfo:
    """``info`` for the ``.pos`` copy, whose samples count from 0: its sync model moved
    by the trial's first ``seq`` (the device counter runs across trials)."""
    from ..sync.result import renumbered_record

    if info.sync is None or not len(frames) or int(frames.seq[0]) == 0:
        return info
    return info.replace(sync=renumbered_record(dict(info.sync), int(frames.seq[0])))


def _why(e: BaseException) -> str:
    if isinstance(e, OSError) and e.strerror:
        return e.strerror
    return str(e) or type(e).__name__


class _Rows:
    """Rows of named arrays waiting for the next flush, copied into buffers that grow:
    one copy per block, none to join them at the flush."""

    def __init__(self, fields: dict[str, tuple[Any, tuple[int, ...]]]) -> None:
        self.n = 0
        self.buffers = {name: np.empty((256, *tail), dtype) for name, (dtype, tail) in fields.items()}

    def add(self, n: int, field: Callable[[str], np.ndarray]) -> None:
        """``n`` rows, ``field(name)`` of each field."""
        end = self.n + n
        for name, buf in self.buffers.items():
            if end > len(buf):
                grown = np.empty((max(end, 2 * len(buf)), *buf.shape[1:]), buf.dtype)
                grown[: self.n] = buf[: self.n]
                buf = self.buffers[name] = grown
            buf[self.n:end] = field(name)
        self.n = end

    def take(self) -> dict[str, np.ndarray]:
        """The rows so far (views, valid until the next :meth:`add`); empties the buffers."""
        out = {name: buf[: self.n] for name, buf in self.buffers.items()}
        self.n = 0
        return out


class _Column:
    """A dataset that grows along its first axis, written through h5py's low-level
    calls: a slice assignment costs several times more in Python (it derives the
    selection and the memory type each time), and a trial appends to eleven datasets
    at every flush. Its row count is kept here, not asked of the file."""

    def __init__(self, ds: Any) -> None:
        self.ds = ds
        self.id = ds.id
        self.dtype = ds.dtype
        self.mtype = _h5py().h5t.py_create(ds.dtype)  # h5py would derive it at every write
        self.rows = int(ds.shape[0])
        self.tail = tuple(ds.shape[1:])

    def append(self, arr: np.ndarray) -> None:
        arr = np.ascontiguousarray(arr, self.dtype)
        if arr.shape[1:] != self.tail:
            raise ValueError(f"rows of shape {arr.shape[1:]}, the dataset's are {self.tail}")
        n = len(arr)
        if not n:
            return
        h5py = _h5py()
        self.ds.resize((self.rows + n, *self.tail))
        space = self.id.get_space()
        space.select_hyperslab((self.rows, *(0,) * len(self.tail)), arr.shape)
        self.id.write(h5py.h5s.create_simple(arr.shape), space, arr, mtype=self.mtype)
        self.rows += n


def _holes(seq: np.ndarray, expected: int | None) -> np.ndarray:
    """(first missing seq, count) of each hole before or inside a delivered block."""
    prev = np.concatenate(([seq[0] - 1 if expected is None else expected - 1], seq[:-1]))
    at = np.flatnonzero(seq > prev + 1)
    return np.stack([prev[at] + 1, seq[at] - prev[at] - 1], axis=1).astype(np.int64)


# --- reading ----------------------------------------------------------------
@dataclass(eq=False)
class TrialData:
    """A trial file read back: what :func:`emacap.sync.align.synchronize` needs, and more.

    ``frames`` are gap-filled (frame ``i`` is ``seq[0] + i``); ``audio_blocks``
    are the blocks as captured, with their stamps; ``truncated`` says the file
    was cut by a crash and trailing rows written but not flushed were dropped.
    """

    path: Path
    state: str
    layout: SensorLayout
    info: RecordingInfo
    rate_hz: float
    audio_rate_hz: float
    frames: FrameBlock
    audio_blocks: list[AudioBlock]
    gaps: np.ndarray
    attrs: dict[str, Any] = field(default_factory=dict)
    truncated: bool = False
    #: frames a salvaging read dropped, by reason (``zero_filled``, ``implausible``,
    #: ``seq_not_rising``)
    dropped: dict[str, int] = field(default_factory=dict)
    #: (bytes there, bytes the superblock says) of a truncated file, else None
    shortfall: tuple[int, int] | None = None

    @property
    def audio(self) -> np.ndarray:
        """(m, channels) float32, the blocks back to back."""
        if not self.audio_blocks:
            return np.zeros((0, 1), np.float32)
        return np.concatenate([b.samples for b in self.audio_blocks], axis=0)

    @property
    def sync_channel(self) -> int | None:
        return self.info.sync_channel

    def synchronize(self, **kw: Any) -> Any:
        """:func:`emacap.sync.align.synchronize` on the stored frames and audio blocks.

        ``sync_channel`` defaults to ``info.sync_channel``; other keywords are
        ``synchronize``'s.
        """
        from ..sync.align import synchronize

        kw.setdefault("sync_channel", self.info.sync_channel)
        return synchronize(
            self.frames, self.audio_blocks, frame_rate_hz=self.rate_hz,
            audio_rate_hz=self.audio_rate_hz, **kw,
        )  # fmt: skip

    def to_recording(self) -> Recording:
        """A :class:`~emacap.model.Recording` (audio back to back) for QA and the writers."""
        return Recording(
            self.layout, self.frames, self.rate_hz,
            audio=self.audio if self.audio_blocks else None,
            audio_rate_hz=self.audio_rate_hz if self.audio_blocks else None,
            source=str(self.path), info=self.info,
        )  # fmt: skip


def _json_attr(attrs: Any, key: str, path: Path) -> Any:
    raw = attrs.get(key)
    if raw is None:
        return None
    try:
        return json.loads(raw if isinstance(raw, str) else bytes(raw).decode("utf-8"))
    except (ValueError, TypeError) as e:
        raise FormatError(f"attribute {key!r} is not JSON ({e})", path) from None


def hdf5_shortfall(path: str | os.PathLike[str]) -> tuple[int, int] | None:
    """``(bytes in the file, bytes its superblock says)`` if an HDF5 file is shorter
    than its own end-of-file address (cut by a power loss or an incomplete copy), else None.

    Reads the 48-byte superblock only (versions 2 and 3, what ``libver="latest"``
    writes; other versions and non-HDF5 files give None). HDF5's SWMR reader skips
    this check, and on such a file it can fail deep inside or not return at all,
    so readers ask first. A file a live writer is still growing may be briefly
    shorter than its address: check only files no writer holds.
    """
    try:
        with open(path, "rb") as f:
            head = f.read(48)
            size = os.fstat(f.fileno()).st_size
    except OSError:
        return None
    if len(head) < 36 or head[:8] != _HDF5_SIGNATURE or head[8] not in (2, 3) or head[9] != 8:
        return None
    eoa = int.from_bytes(head[28:36], "little")
    return (size, eoa) if size < eoa else None


_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


@contextmanager
def _closed_copy(p: Path) -> Iterator[Path]:
    """A copy of trial file ``p`` that HDF5 opens without SWMR: the superblock's
    "open for writing" flags cleared and its end-of-file address set to the copy's
    length (checksum redone). HDF5's SWMR reader retries every metadata read that
    fails its checksum, with waits, so on a truncated file it seems to hang; the
    plain reader of this copy fails at once where data is missing. Yields ``p``
    itself for a file without a version 2 or 3 superblock. ``p`` is not changed."""
    import shutil

    with open(p, "rb") as f:
        head = bytearray(f.read(48))
    if len(head) < 48 or head[:8] != _HDF5_SIGNATURE or head[8] not in (2, 3) or head[9] != 8:
        yield p
        return
    tmp = p.with_name(f".{p.name}.reading")
    try:
        shutil.copyfile(p, tmp)
        head[11] = 0
        head[28:36] = tmp.stat().st_size.to_bytes(8, "little")
        head[44:48] = _lookup3(bytes(head[:44])).to_bytes(4, "little")
        with open(tmp, "r+b") as f:
            f.write(head)
        yield tmp
    finally:
        tmp.unlink(missing_ok=True)


def _lookup3(data: bytes, initval: int = 0) -> int:
    """Bob Jenkins' lookup3 ``hashlittle``, HDF5's metadata checksum (``H5_checksum_lookup3``)."""
    m = 0xFFFFFFFF

    def rot(x: int, k: int) -> int:
        return ((x << k) | (x >> (32 - k))) & m

    n, i = len(data), 0
    a = b = c = (0xDEADBEEF + n + initval) & m
    while n > 12:
        a = (a + int.from_bytes(data[i : i + 4], "little")) & m
        b = (b + int.from_bytes(data[i + 4 : i + 8], "little")) & m
        c = (c + int.from_bytes(data[i + 8 : i + 12], "little")) & m
        a = ((a - c) & m) ^ rot(c, 4)
        c = (c + b) & m
        b = ((b - a) & m) ^ rot(a, 6)
        a = (a + c) & m
        c = ((c - b) & m) ^ rot(b, 8)
        b = (b + a) & m
        a = ((a - c) & m) ^ rot(c, 16)
        c = (c + b) & m
        b = ((b - a) & m) ^ rot(a, 19)
        a = (a + c) & m
        c = ((c - b) & m) ^ rot(b, 4)
        b = (b + a) & m
        n, i = n - 12, i + 12
    if n == 0:
        return c
    tail = data[i:] + bytes(12 - n)
    a = (a + int.from_bytes(tail[0:4], "little")) & m
    b = (b + int.from_bytes(tail[4:8], "little")) & m
    c = (c + int.from_bytes(tail[8:12], "little")) & m
    c = ((c ^ b) - rot(b, 14)) & m
    a = ((a ^ c) - rot(c, 11)) & m
    b = ((b ^ a) - rot(a, 25)) & m
    c = ((c ^ b) - rot(b, 16)) & m
    a = ((a ^ c) - rot(c, 4)) & m
    b = ((b ^ a) - rot(a, 14)) & m
    c = ((c ^ b) - rot(b, 24)) & m
    return c


def read_trial_file(
    path: str | os.PathLike[str], *, salvage: bool = False, check_length: bool = True
) -> TrialData:
    """Read a trial file, finished or cut by a crash.

    A file whose writer died is read as far as its datasets agree: the shortest
    EMA dataset bounds the frames, trailing frames whose data never reached the
    disk (``seq`` still the fill value) are dropped, and audio blocks count only
    if all their samples are there.

    Parameters
    ----------
    salvage:
        Recovery's reading of a damaged file: a file shorter than its superblock
        says is read too, rows stored past its end (HDF5 reads them as zeros) are
        not read, and only frames that pass the readers' plausibility rule
        (:func:`~emacap.formats._describe.first_implausible`), are not zero-filled
        and whose ``seq`` rises strictly are kept (:attr:`TrialData.dropped` counts
        the others by reason). HDF5 may still not return on such a file: recovery
        reads it in a child process with a deadline.
    check_length:
        Refuse a file shorter than its superblock says (:func:`hdf5_shortfall`);
        False for a file a live recorder is still writing.

    Raises
    ------
    FormatError
        Not an emacap trial file, unreadable, or (without ``salvage``) truncated;
        the message names ``path``.
    """
    h5py = _h5py()
    p = Path(path)
    short = hdf5_shortfall(p) if check_length or salvage else None
    if short is not None and not salvage:
        raise FormatError(f"truncated: {short[0]} of its {short[1]} bytes are there (cut by a "
                          "power loss or an incomplete copy)", p)  # fmt: skip
    with _closed_copy(p) if salvage else nullcontext(p) as readable:
        try:
            f = h5py.File(readable, "r", swmr=readable == p, libver="latest")
        except (OSError, RuntimeError) as e:
            raise FormatError(f"not a readable HDF5 trial file ({_why(e)})", p) from None
        with f:
            return _read_open_file(f, p, salvage, short)


def _read_open_file(f: Any, p: Path, salvage: bool, short: tuple[int, int] | None) -> TrialData:
    """:func:`read_trial_file` of the open HDF5 file ``f`` (named ``p`` in errors)."""
    try:
        kind = f.attrs.get("format")
    except (KeyError, OSError, RuntimeError) as e:
        raise FormatError(f"damaged trial file ({_why(e)})", p) from None
    if kind != FORMAT:
        raise FormatError(f"not an {FORMAT} file (format attribute {kind!r})", p)
    try:
        layout = SensorLayout.from_dict(_json_attr(f.attrs, "layout", p), str(p))
        info = RecordingInfo.from_dict(_json_attr(f.attrs, "info", p) or {}, str(p))
        ema = {name: f["ema"][name] for name in _EMA}
        for ds in ema.values():
            ds.refresh()
        n_max = max(ds.shape[0] for ds in ema.values())
        n = min(ds.shape[0] for ds in ema.values())
        if salvage:
            n = min(n, *(_rows_on_disk(ds, short) for ds in ema.values()))
        arrays = {name: ds[:n] for name, ds in ema.items()}
        written = np.flatnonzero(arrays["seq"] != SEQ_UNWRITTEN)
        n_ok = int(written[-1]) + 1 if written.size else 0
        arrays = {k: v[:n_ok] for k, v in arrays.items()}
        gaps = f["ema"]["gaps"]
        gaps.refresh()
        gap_rows = np.asarray(gaps[:], np.int64).reshape(-1, 2)
        try:
            rows, samples, k_max = _read_audio(f, salvage, short)
        except (KeyError, OSError, RuntimeError):
            if not salvage:
                raise
            # the audio of a damaged file is lost; its frames may not be
            rows = {name: np.zeros(0, BLOCK_DTYPE[name]) for name in BLOCK_DTYPE.names or ()}
            samples, k_max = np.zeros((0, 1), np.float32), 1
        ends = rows["offset"] + rows["length"]
        k_ok = int(np.searchsorted(ends, samples.shape[0], side="right"))
        # a block counts if its samples reached the disk, not only the extent
        # (the fill value is NaN, which no ADC delivers)
        while k_ok and rows["length"][k_ok - 1] and np.isnan(samples[ends[k_ok - 1] - 1]).all():
            k_ok -= 1
        rate = float(f.attrs["rate_hz"])
        arate = float(f.attrs["audio_rate_hz"])
        check_rate(rate, p)
        attrs = {key: _json_attr(f.attrs, key, p) for key in ("sync", "qa", "counts")}
        state = str(f.attrs.get("state", "recording"))
    except (KeyError, OSError, RuntimeError) as e:
        raise FormatError(f"damaged trial file ({_why(e)})", p) from None
    blocks = [
        AudioBlock(
            int(rows["first_sample"][i]),
            samples[int(rows["offset"][i]) : int(ends[i])],
            arate,
            float(rows["adc_time"][i]),
            int(rows["host_time_ns"][i]),
            bool(rows["overflow"][i]),
        )
        for i in range(k_ok)
    ]
    dropped: dict[str, int] = {}
    if salvage:
        arrays, dropped = _plausible_frames(arrays)
        if dropped and len(arrays["seq"]):
            gap_rows = gap_rows[gap_rows[:, 0] < arrays["seq"][-1]]
    frames = FrameBlock(**arrays)
    kept_samples = int(ends[k_ok - 1]) if k_ok else 0
    truncated = n_ok < n_max or k_ok < k_max or (
        samples.shape[0] > kept_samples
    ) or short is not None or bool(dropped)
    return TrialData(p, state, layout, info, rate, arate, frames, blocks,
                     gap_rows, attrs, truncated, dropped, short)  # fmt: skip


def _read_audio(
    f: Any, salvage: bool, short: tuple[int, int] | None
) -> tuple[dict[str, np.ndarray], np.ndarray, int]:
    """The audio block table's columns, the samples, and the table's length."""
    samples_ds = f["audio"]["samples"]
    samples_ds.refresh()
    bds = f["audio"]["blocks"]
    bds.refresh()
    k_max = int(bds.shape[0])
    if salvage:
        table = bds[: _rows_on_disk(bds, short)]
        rows = {name: table[name] for name in BLOCK_DTYPE.names or ()}
        rows = {k: v[: _contiguous_blocks(rows, len(table))] for k, v in rows.items()}
        return rows, samples_ds[: _rows_on_disk(samples_ds, short)], k_max
    table = bds[:]
    return {name: table[name] for name in BLOCK_DTYPE.names or ()}, samples_ds[:], k_max


def _rows_on_disk(ds: Any, short: tuple[int, int] | None) -> int:
    """How many leading rows of chunked dataset ``ds`` lie in the file: every chunk
    up to there is allocated (or unallocated: the fill value) and ends before the
    file does. Rows whose chunk lies past a truncated file's end read as zeros."""
    if short is None:
        return int(ds.shape[0])
    size = short[0]
    per = int(ds.chunks[0])
    ends = {}
    for i in range(ds.id.get_num_chunks()):
        c = ds.id.get_chunk_info(i)
        ends[int(c.chunk_offset[0]) // per] = int(c.byte_offset) + int(c.size)
    for k in sorted(ends):
        if ends[k] > size:
            return min(int(ds.shape[0]), k * per)
    return int(ds.shape[0])


def _contiguous_blocks(rows: dict[str, np.ndarray], k: int) -> int:
    """The leading audio block rows (of the first ``k``) that follow one another:
    each of positive length, stored right after the one before, its device count rising."""
    off, length, first = rows["offset"][:k], rows["length"][:k], rows["first_sample"][:k]
    ok = length > 0
    ok[1:] &= (off[1:] == off[:-1] + length[:-1]) & (first[1:] > first[:-1])
    if k:
        ok[0] &= off[0] == 0
    bad = np.flatnonzero(~ok)
    return int(bad[0]) if bad.size else int(k)


def _plausible_frames(arrays: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    """The frames recovery keeps of a damaged file, and how many it dropped by reason.

    Dropped: frames whose every field is zero (rows HDF5 reads as zeros where the
    data never reached the disk: no articulograph gives exactly 0 mm on every
    sensor with no clocks), frames with a position no articulograph gives (the
    readers' rule: all of x, y, z finite and within ``MAX_ABS_MM``, or all three
    NaN), and frames whose ``seq`` does not rise above every frame kept before.
    """
    pos = arrays["positions"]
    n = len(arrays["seq"])
    zero = ((arrays["host_time_ns"] == 0) & (arrays["device_time_ns"] == 0)
            & (pos == 0).all(axis=tuple(range(1, pos.ndim))))  # fmt: skip
    with np.errstate(invalid="ignore"):
        nan = np.isnan(pos)
        triple_ok = (np.abs(pos) <= MAX_ABS_MM).all(axis=2) | nan.all(axis=2)
    implausible = ~zero & ~triple_ok.all(axis=1)
    candidate = ~zero & ~implausible
    seq = arrays["seq"]
    best = np.maximum.accumulate(np.where(candidate, seq, np.iinfo(np.int64).min))
    rising = np.ones(n, bool)
    rising[1:] = seq[1:] > best[:-1]
    keep = candidate & rising
    dropped = {"zero_filled": int(zero.sum()), "implausible": int(implausible.sum()),
               "seq_not_rising": int((candidate & ~rising).sum())}  # fmt: skip
    return {k: v[keep] for k, v in arrays.items()}, {k: v for k, v in dropped.items() if v}


# --- finalizing -------------------------------------------------------------
@dataclass
class Finalized:
    """What :func:`finalize_trial` made: the manifest's view of a finished trial."""

    sync: dict[str, Any] | None
    sync_error: str | None
    qa: dict[str, Any] | None  #: the verdict (:func:`qa_summary`); the full report is in the file
    counts: dict[str, Any]
    files: list[dict[str, Any]]


def finalize_trial(
    h5_path: str | os.PathLike[str],
    *,
    state: str = "final",
    copies: bool = True,
    dropped: dict[str, int] | None = None,
    root: str | os.PathLike[str] | None = None,
) -> Finalized:
    """Finish a closed trial file: sync model, QA, attributes, ``.pos``/``.wav`` copies.

    Parameters
    ----------
    h5_path:
        A trial file whose writer is closed (not one still open for writing).
    state:
        ``"final"`` at a normal stop, ``"recovered"`` after a crash.
    copies:
        Write ``NNNN.pos`` (V003, with the layout and info) and ``NNNN.wav``
        beside the ``.h5``.
    dropped:
        Counts of frames or blocks dropped before the writer (the live
        pipeline's), stored in ``counts``.
    root:
        File paths in the result are relative to this folder (the session's).

    A sync that cannot be fitted (no pulses and no host time) is not an error:
    ``sync`` is ``None`` and ``sync_error`` says why; the trial is still kept.
    """
    from ..calibration.qa import qa_report
    from ..formats.pos import write_pos
    from ..formats.wav import write_wav

    h5py = _h5py()
    p = Path(h5_path)
    data = read_trial_file(p)
    sync: dict[str, Any] | None = None
    sync_error = None
    try:
        if len(data.frames) >= 2 and data.audio_blocks:
            sync = data.synchronize().to_dict()
        else:
            sync_error = f"{len(data.frames)} frames and {len(data.audio_blocks)} audio blocks"
    except (SyncError, UsageError) as e:  # UsageError: a seq that goes back (a device restart)
        sync_error = str(e)
    info = data.info.replace(sync=sync)
    rec = data.to_recording()
    rec.info = info
    qa = qa_report(rec).to_dict() if len(data.frames) else None
    audio_s = sum(len(b) for b in data.audio_blocks) / data.audio_rate_hz
    counts = {
        "frames": len(data.frames),
        "filled_frames": int(data.gaps[:, 1].sum()) if data.gaps.size else 0,
        "gaps": len(data.gaps),
        "audio_samples": sum(len(b) for b in data.audio_blocks),
        "audio_blocks": len(data.audio_blocks),
        "audio_overflows": [b.first_sample for b in data.audio_blocks if b.overflow],
        "duration_s": len(data.frames) / data.rate_hz,
        "audio_duration_s": audio_s,
        "dropped": dict(dropped or {}),
    }
    try:
        with h5py.File(p, "r+", libver="latest") as f:
            f.attrs["info"] = json.dumps(to_jsonable(info.to_dict()), ensure_ascii=False)
            f.attrs["sync"] = dumps_json(sync)
            f.attrs["qa"] = dumps_json(qa)
            f.attrs["counts"] = dumps_json(counts)
            f.attrs["state"] = state
        _fsync_path(p)
    except (OSError, RuntimeError) as e:
        raise SessionError(f"{p}: cannot finalize the trial file: {_why(e)}") from None
    written = [p]
    if copies:
        pos = p.with_suffix(".pos")
        write_pos(pos, data.frames, data.rate_hz, version="V003", layout=data.layout,
                  info=_as_numbered_from_zero(info, data.frames))
        written.append(pos)
        if data.audio_blocks:
            wav = p.with_suffix(".wav")
            write_wav(wav, data.audio, data.audio_rate_hz)
            written.append(wav)
    base = Path(root) if root is not None else p.parent
    files = [
        {"path": os.path.relpath(w, base), "bytes": w.stat().st_size, "sha256": sha256_file(w)}
        for w in written
    ]
    return Finalized(sync, sync_error, qa_summary(qa), counts, files)


#: The QA report's keys the manifest keeps: the verdict and what it rests on.
QA_SUMMARY_KEYS = ("status", "issues", "head_valid_pct", "loose_sensor", "loose_at_s")


def qa_summary(report: dict[str, Any] | None) -> dict[str, Any] | None:
    """The manifest's part of a QA report (about 0.2 of 5 kB for 16 sensors).

    ``session.json`` is rewritten at every change of a session of thousands of
    trials; the per-sensor tables stay in the trial file's ``qa`` attribute.
    """
    return None if report is None else {k: report[k] for k in QA_SUMMARY_KEYS if k in report}


def _fsync_path(p: Path) -> None:
    fd = os.open(p, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def rewrite_trial_file(data: TrialData, path: str | os.PathLike[str]) -> None:
    """Write ``data`` as a new, cleanly closed trial file at ``path`` (atomically).

    Recovery's way to a finished file: one cut by a crash stays marked as open
    for SWMR writing, so it is copied rather than changed in place.
    """
    from ..atomic import atomic_path

    n_audio = data.audio_blocks[0].n_channels if data.audio_blocks else 1
    with atomic_path(path) as tmp:
        tmp.unlink(missing_ok=True)
        w = TrialWriter(tmp, data.layout, rate_hz=data.rate_hz, audio_rate_hz=data.audio_rate_hz,
                        audio_channels=n_audio, info=data.info)  # fmt: skip
        if len(data.frames):
            w.write_frames(data.frames)
        for b in data.audio_blocks:
            w.write_audio(b)
        if data.gaps.size:
            w._new_gaps.append(data.gaps)
        if len(w._new_gaps) > 1:  # a salvaged file's dropped frames are holes too
            w._new_gaps = [np.unique(np.concatenate(w._new_gaps), axis=0)]
        w.close()
