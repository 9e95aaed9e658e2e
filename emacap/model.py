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
import json
import os
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from .atomic import write_text_atomic
from .errors import FormatError, UsageError
from .recording_info import CoordinateFrame, RecordingInfo

__all__ = [
    "ChannelRole",
    "Channel",
    "SensorLayout",
    "FrameFlag",
    "FrameBlock",
    "AudioBlock",
    "Recording",
    "POS_FIELDS",
]

#: The seven float32 values per channel and sample of an AG50x ``.pos`` file.
POS_FIELDS: tuple[str, ...] = ("x", "y", "z", "phi", "theta", "rms", "extra")


class ChannelRole(str, enum.Enum):
    """What a sensor channel is glued to."""

    ARTICULATOR = "articulator"
    REFERENCE = "reference"
    UNUSED = "unused"


@dataclass(frozen=True)
class Channel:
    """One sensor channel of a layout.

    ``name`` is a short label (``TT``, ``UI``); ``description`` a human-readable
    placement (``tongue tip, 1 cm behind the apex``).
    """

    name: str
    role: ChannelRole = ChannelRole.ARTICULATOR
    description: str = ""

    def to_dict(self) -> dict[str, str]:
        return {"name": self.name, "role": self.role.value, "description": self.description}


@dataclass(frozen=True)
class SensorLayout:
    """Ordered sensor channels of a recording; channel ``i`` is AG501 ``Ch{i+1}``."""

    name: str
    channels: tuple[Channel, ...]
    description: str = ""

    def __post_init__(self) -> None:
        if not self.channels:
            raise UsageError(f"layout {self.name!r}: no channels")
        names = [c.name for c in self.channels]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise UsageError(f"layout {self.name!r}: duplicate channel names {', '.join(dupes)}")

    # --- look-ups -------------------------------------------------------
    def __len__(self) -> int:
        return len(self.channels)

    def __iter__(self) -> Iterator[Channel]:
        return iter(self.channels)

    @property
    def n_channels(self) -> int:
        return len(self.channels)

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.channels]

    def index(self, channel: str | int) -> int:
        """0-based index of ``channel``: a name (case-insensitive), an AG501 label
        ``ChN`` (N 1-based, as the device names them), or a 0-based index.

        Raises ``UsageError`` naming ``channel`` for an unknown name or an index out
        of range. Command-line text, where numbers are 1-based, goes through
        :meth:`parse_channel` instead.
        """
        if isinstance(channel, (int, np.integer)) and not isinstance(channel, bool):
            if not 0 <= int(channel) < len(self.channels):
                raise UsageError(
                    f"channel index {int(channel)} out of range 0..{len(self.channels) - 1} "
                    f"for layout {self.name!r}"
                )
            return int(channel)
        key = str(channel).strip()
        low = key.lower()
        for i, c in enumerate(self.channels):
            if c.name.lower() == low:
                return i
        if low.startswith("ch") and low[2:].isdigit() and 1 <= int(low[2:]) <= len(self):
            return int(low[2:]) - 1
        raise UsageError(
            f"no channel {channel!r} in layout {self.name!r} (has {', '.join(self.names)})"
        )

    def parse_channel(self, text: str) -> int:
        """0-based index of a channel typed by a person: a name, ``ChN`` or a 1-based
        number (``11`` is ``Ch11``), as every channel option of ``emacap`` takes them."""
        key = str(text).strip()
        if key.isdigit():
            n = int(key)
            if not 1 <= n <= len(self.channels):
                raise UsageError(
                    f"channel {n} out of range 1..{len(self.channels)} for layout {self.name!r}"
                )
            return n - 1
        return self.index(key)

    def indices(self, role: ChannelRole) -> list[int]:
        return [i for i, c in enumerate(self.channels) if c.role is role]

    @property
    def articulators(self) -> list[int]:
        return self.indices(ChannelRole.ARTICULATOR)

    @property
    def references(self) -> list[int]:
        return self.indices(ChannelRole.REFERENCE)

    # --- construction ---------------------------------------------------
    @classmethod
    def generic(cls, n_channels: int, name: str = "generic") -> SensorLayout:
        """``Ch1 … ChN``, all articulators: the layout of a file with no labels."""
        return cls(name, tuple(Channel(f"Ch{i + 1}") for i in range(n_channels)))

    @classmethod
    def builtin(cls, name: str) -> SensorLayout:
        """A layout shipped with emacap, e.g. ``medina2022``."""
        pkg = resources.files("emacap") / "layouts" / f"{name}.toml"
        if not pkg.is_file():
            raise UsageError(f"no built-in layout {name!r} (have: {', '.join(builtin_layouts())})")
        return cls.from_dict(_parse_toml(pkg.read_text("utf-8"), f"<builtin {name}>"))

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "<dict>") -> SensorLayout:
        try:
            chans = tuple(
                Channel(
                    str(c["name"]),
                    ChannelRole(str(c.get("role", "articulator")).lower()),
                    str(c.get("description", "")),
                )
                for c in d["channels"]
            )
            return cls(str(d.get("name", "custom")), chans, str(d.get("description", "")))
        except (KeyError, TypeError, ValueError) as e:
            if isinstance(e, UsageError):
                raise
            raise FormatError(f"not a sensor layout ({type(e).__name__}: {e})", source) from None

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "description": self.description,
            "channels": [c.to_dict() for c in self.channels],
        }

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> SensorLayout:
        """Load a layout from a ``.json`` or ``.toml`` file, or a built-in name."""
        p = Path(path)
        if not p.exists() and p.suffix == "" and os.sep not in str(path):
            return cls.builtin(str(path))
        try:
            text = p.read_text("utf-8")
        except OSError as e:
            raise FormatError(f"cannot read layout: {e.strerror}", p) from None
        if p.suffix.lower() == ".json":
            try:
                d = json.loads(text)
            except json.JSONDecodeError as e:
                raise FormatError(f"invalid JSON: {e.msg}", p, e.pos) from None
        else:
            d = _parse_toml(text, str(p))
        return cls.from_dict(d, str(p))

    def save(self, path: str | os.PathLike[str]) -> None:
        """Save as JSON (``.json``) or TOML (anything else), atomically."""
        p = Path(path)
        if p.suffix.lower() == ".json":
            text = json.dumps(self.to_dict(), indent=2, ensure_ascii=False) + "\n"
        else:
            text = self.to_toml()
        write_text_atomic(p, text)

    def to_toml(self) -> str:
        def q(v: str) -> str:
            # A JSON string literal is a TOML basic string, except that TOML forbids raw DEL.
            return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")

        lines = [f"name = {q(self.name)}", f"description = {q(self.description)}", ""]
        for c in self.channels:
            lines += [
                "[[channels]]",
                f"name = {q(c.name)}",
                f"role = {q(c.role.value)}",
                f"description = {q(c.description)}",
                "",
            ]
        return "\n".join(lines)


def builtin_layouts() -> list[str]:
    d = resources.files("emacap") / "layouts"
    return sorted(p.name[:-5] for p in d.iterdir() if p.name.endswith(".toml"))


def _parse_toml(text: str, source: str) -> dict[str, Any]:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib  # type: ignore[no-redef]
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise FormatError(f"invalid TOML: {e}", source) from None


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
