"""The sensor data model: layouts, frame blocks and audio blocks.

Units and coordinate frames (see ``docs/units.md``):

* positions are millimetres, float32, in the *device frame* unless a block's
  metadata says otherwise (head-corrected blocks are in the head or occlusal
  frame, see :mod:`emacap.calibration`);
* angles are degrees, float32: ``phi`` (azimuth) and ``theta`` (elevation) of the
  sensor coil axis, as AG50x ``.pos`` files store them;
* ``rms`` is the device's fit residual per sensor and frame (AG501: digits of the
  amplitude fit; larger is worse);
* times are integer nanoseconds; ``host_time_ns`` is ``time.monotonic_ns()`` of
  the host when the frame was received, ``device_time_ns`` the device clock at the
  sampling instant;
* ``seq`` is the device frame counter, unwrapped to int64 (for ``.pos`` files it is
  the sample index, from 0).

A sensor that is not tracked in a frame has NaN x, y, z.
"""

from __future__ import annotations

import enum
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from .errors import UsageError
from .recording_info import CoordinateFrame, RecordingInfo
from .sensors import Channel, ChannelRole, SensorLayout, builtin_layouts

__all__ = [
    "ChannelRole",
    "Channel",
    "SensorLayout",
    "builtin_layouts",
    "FrameFlag",
    "FrameBlock",
    "AudioBlock",
    "Recording",
    "POS_FIELDS",
]

#: The seven float32 values per channel and sample of an AG50x ``.pos`` file.
POS_FIELDS: tuple[str, ...] = ("x", "y", "z", "phi", "theta", "rms", "extra")


class FrameFlag(enum.IntFlag):
    """Per-frame flag bits (uint16). Bits 0–1 come from the device (``EMA1``)."""

    NONE = 0
    SYNC = 1 << 0  #: the device's sync output is high at this frame
    CALIB = 1 << 1  #: the device is not ready (calibrating)
    GAP_BEFORE = 1 << 2  #: frames are missing between the previous frame and this one
    HEAD_INVALID = 1 << 3  #: head correction impossible (fewer than 3 valid references)
    INTERPOLATED = 1 << 4  #: some values were filled in by interpolation
    CLOCK_JUMP = 1 << 5  #: the device clock jumped before this frame


def _as(a: npt.ArrayLike, dtype: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=dtype)  # no copy when dtype already matches (memmap views stay)
    if arr.shape != shape:
        raise UsageError(f"FrameBlock.{name}: shape {arr.shape}, expected {shape}")
    return arr


@dataclass(eq=False)
class FrameBlock:
    """A block of ``n`` consecutive EMA frames of ``ch`` channels.

    Attributes
    ----------
    seq : (n,) int64
        Device frame counter, unwrapped (``.pos`` files: sample index from 0).
    device_time_ns : (n,) int64
        Device clock at each sampling instant, ns.
    host_time_ns : (n,) int64
        Host ``time.monotonic_ns()`` at reception, ns.
    positions : (n, ch, 3) float32
        x, y, z in mm (device frame unless stated in metadata). NaN = not tracked.
    angles : (n, ch, 2) float32
        phi, theta in degrees.
    rms : (n, ch) float32
        Fit residual per sensor.
    flags : (n,) uint16
        :class:`FrameFlag` bits.
    extra : (n, ch) float32
        The seventh ``.pos`` value per channel, kept for exact round trips.
    """

    seq: np.ndarray
    device_time_ns: np.ndarray
    host_time_ns: np.ndarray
    positions: np.ndarray
    angles: np.ndarray
    rms: np.ndarray
    flags: np.ndarray
    extra: np.ndarray = None  # type: ignore[assignment]  # None → zeros

    def __post_init__(self) -> None:
        pos = np.asarray(self.positions, dtype=np.float32)
        if pos.ndim != 3 or pos.shape[2] != 3:
            raise UsageError(f"FrameBlock.positions: shape {pos.shape}, expected (n, ch, 3)")
        n, ch = pos.shape[:2]
        self.positions = pos
        self.seq = _as(self.seq, np.int64, (n,), "seq")
        self.device_time_ns = _as(self.device_time_ns, np.int64, (n,), "device_time_ns")
        self.host_time_ns = _as(self.host_time_ns, np.int64, (n,), "host_time_ns")
        self.angles = _as(self.angles, np.float32, (n, ch, 2), "angles")
        self.rms = _as(self.rms, np.float32, (n, ch), "rms")
        self.flags = _as(self.flags, np.uint16, (n,), "flags")
        if self.extra is None:
            self.extra = np.zeros((n, ch), np.float32)
        else:
            self.extra = _as(self.extra, np.float32, (n, ch), "extra")

    # --- shape ----------------------------------------------------------
    def __len__(self) -> int:
        return int(self.positions.shape[0])

    @property
    def n_frames(self) -> int:
        return len(self)

    @property
    def n_channels(self) -> int:
        return int(self.positions.shape[1])

    def __getitem__(self, index: slice | np.ndarray | Sequence[int]) -> FrameBlock:
        """Frames selected by a slice, an index array or a boolean mask."""
        if isinstance(index, int):
            index = slice(index, index + 1 if index != -1 else None)
        return FrameBlock(
            self.seq[index],
            self.device_time_ns[index],
            self.host_time_ns[index],
            self.positions[index],
            self.angles[index],
            self.rms[index],
            self.flags[index],
            self.extra[index],
        )

    def select_channels(self, channels: Sequence[int]) -> FrameBlock:
        """A block with only the given 0-based channels, in that order."""
        c = list(channels)
        return FrameBlock(
            self.seq,
            self.device_time_ns,
            self.host_time_ns,
            self.positions[:, c],
            self.angles[:, c],
            self.rms[:, c],
            self.flags,
            self.extra[:, c],
        )

    def copy(self) -> FrameBlock:
        return FrameBlock(
            *(np.array(getattr(self, f), copy=True) for f in _FIELDS)  # type: ignore[arg-type]
        )

    # --- construction ---------------------------------------------------
    @classmethod
    def empty(cls, n_channels: int) -> FrameBlock:
        return cls.from_pos_array(np.zeros((0, n_channels, 7), np.float32))

    @classmethod
    def from_pos_array(
        cls,
        data: np.ndarray,
        rate_hz: float | None = None,
        first_seq: int = 0,
        host_time_ns: np.ndarray | None = None,
    ) -> FrameBlock:
        """Wrap ``(n, ch, 7)`` ``.pos`` samples without copying them.

        ``seq`` counts from ``first_seq``; ``device_time_ns`` is ``seq / rate_hz``
        (zeros if no rate is given); ``host_time_ns`` defaults to zeros.
        """
        data = np.asarray(data, dtype=np.float32)
        if data.ndim != 3 or data.shape[2] != 7:
            raise UsageError(f"pos array: shape {data.shape}, expected (n, ch, 7)")
        n = data.shape[0]
        seq = np.arange(first_seq, first_seq + n, dtype=np.int64)
        if rate_hz:
            dev = np.round(seq * (1e9 / rate_hz)).astype(np.int64)
        else:
            dev = np.zeros(n, np.int64)
        return cls(
            seq=seq,
            device_time_ns=dev,
            host_time_ns=np.zeros(n, np.int64) if host_time_ns is None else host_time_ns,
            positions=data[:, :, 0:3],
            angles=data[:, :, 3:5],
            rms=data[:, :, 5],
            flags=np.zeros(n, np.uint16),
            extra=data[:, :, 6],
        )

    def to_pos_array(self) -> np.ndarray:
        """``(n, ch, 7)`` float32 in ``.pos`` value order (x y z phi theta rms extra)."""
        out = np.empty((len(self), self.n_channels, 7), np.float32)
        out[:, :, 0:3] = self.positions
        out[:, :, 3:5] = self.angles
        out[:, :, 5] = self.rms
        out[:, :, 6] = self.extra
        return out

    @staticmethod
    def concat(blocks: Iterable[FrameBlock]) -> FrameBlock:
        bl = list(blocks)
        if not bl:
            raise UsageError("FrameBlock.concat: no blocks")
        chans = {b.n_channels for b in bl}
        if len(chans) != 1:
            raise UsageError(f"FrameBlock.concat: channel counts differ: {sorted(chans)}")
        return FrameBlock(*(np.concatenate([getattr(b, f) for b in bl]) for f in _FIELDS))  # type: ignore[arg-type]

    # --- derived --------------------------------------------------------
    def valid(self) -> np.ndarray:
        """(n, ch) bool: the sensor was tracked (finite x, y, z)."""
        return np.isfinite(self.positions).all(axis=2)

    def gaps(self) -> np.ndarray:
        """Indices ``i`` where ``seq[i] - seq[i-1] > 1`` (frames were lost before ``i``)."""
        if len(self) < 2:
            return np.zeros(0, np.int64)
        return np.flatnonzero(np.diff(self.seq) > 1) + 1


_FIELDS = ("seq", "device_time_ns", "host_time_ns", "positions", "angles", "rms", "flags", "extra")


@dataclass(eq=False)
class AudioBlock:
    """A block of audio samples, as captured.

    Attributes
    ----------
    first_sample : int
        Index of the block's first sample since the stream started.
    samples : (n, channels) float32
        Full scale is ±1.0. Channel 0 is speech, channel 1 (by default) the sync pulse.
    rate_hz : float
        Nominal sample rate, Hz (48000 by default).
    adc_time : float
        PortAudio ``inputBufferAdcTime`` of the first sample, seconds on the
        stream's clock (may be synthesized by the host API; trust the count more).
    host_time_ns : int
        ``time.monotonic_ns()`` when the block reached the host.
    overflow : bool
        The input overflowed before this block: samples were lost.
    """

    first_sample: int
    samples: np.ndarray
    rate_hz: float = 48000.0
    adc_time: float = float("nan")
    host_time_ns: int = 0
    overflow: bool = False

    def __post_init__(self) -> None:
        s = np.asarray(self.samples, dtype=np.float32)
        if s.ndim == 1:
            s = s[:, None]
        if s.ndim != 2:
            raise UsageError(f"AudioBlock.samples: shape {s.shape}, expected (n, channels)")
        self.samples = s

    def __len__(self) -> int:
        return int(self.samples.shape[0])

    @property
    def n_channels(self) -> int:
        return int(self.samples.shape[1])

    @property
    def end_sample(self) -> int:
        return self.first_sample + len(self)


@dataclass(eq=False)
class Recording:
    """One continuous EMA recording (a trial) with optional audio.

    ``frames`` are at ``rate_hz``; ``audio`` is ``(n, channels)`` float32 at
    ``audio_rate_hz``. What the numbers mean (coordinate frame, provenance, labels,
    sync and calibration records) is ``info``, a
    :class:`~emacap.recording_info.RecordingInfo`; the sensor names and roles are
    ``layout``. ``metadata`` keeps only format-specific values verbatim (file
    headers, NDI quaternions), as plain JSON-able values.
    """

    layout: SensorLayout
    frames: FrameBlock
    rate_hz: float
    audio: np.ndarray | None = None
    audio_rate_hz: float | None = None
    metadata: dict[str, Any] = field(default_factory=dict)
    source: str | None = None
    info: RecordingInfo = field(default_factory=RecordingInfo)

    def __post_init__(self) -> None:
        if self.layout.n_channels != self.frames.n_channels:
            raise UsageError(
                f"Recording: layout {self.layout.name!r} has {self.layout.n_channels} channels, "
                f"the frames have {self.frames.n_channels}"
            )
        if not isinstance(self.info, RecordingInfo):
            raise UsageError("Recording.info: expected a RecordingInfo")

    @property
    def frame(self) -> CoordinateFrame:
        """The coordinate frame of ``frames.positions`` (``info.frame``)."""
        return self.info.frame

    @property
    def duration_s(self) -> float:
        return len(self.frames) / self.rate_hz if self.rate_hz else 0.0
