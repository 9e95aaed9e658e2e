"""What a file says about its recording beyond the numbers, shared by the formats.

* :func:`description_fields` / :func:`parse_description`: the header keys that
  carry a recording's layout and :class:`~emacap.recording_info.RecordingInfo`
  (``.pos`` V003 ``key=value`` lines, EST ``key value`` lines, the mview
  ``emacap_info`` variable): ``ChannelNames``, ``ChannelRoles``,
  ``CoordinateFrame`` for other tools to read, and ``EmacapInfo``, the whole
  description as one line of JSON.
* :func:`warn_lost`: the one :class:`~emacap.recording_info.MetadataLossWarning`
  of a write, naming what the target format cannot hold.
* :func:`check_positions` and :func:`check_rate`: a reader refuses values no
  articulograph produces (``docs/formats.md``, "Plausible or refused").
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Callable, Collection, Iterator, Mapping
from typing import Union

import numpy as np

from ..errors import FormatError, UsageError
from ..model import Channel, ChannelRole, SensorLayout, builtin_layouts
from ..recording_info import CoordinateFrame, RecordingInfo, warn_dropped
from ..sensors import SILENT
from .sidecar import to_jsonable

PathLike = Union[str, "os.PathLike[str]"]

KEY_NAMES = "ChannelNames"
KEY_ROLES = "ChannelRoles"
KEY_FRAME = "CoordinateFrame"
KEY_INFO = "EmacapInfo"
DESCRIPTION_KEYS = (KEY_NAMES, KEY_ROLES, KEY_FRAME, KEY_INFO)

#: Largest |x|, |y|, |z| a reader accepts, mm. An AG501 measures within about
#: 150 mm of its centre, an NDI Wave within a 300-500 mm cube; garbage read as
#: float32 (random bytes, a wrong format) is mostly far beyond 1e3. 2 m rather than
#: 1 m: artk's AG501 reference file (synthetic counting values up to 1116 mm),
#: which emacap reads and writes byte-exactly, stays readable.
MAX_ABS_MM = 2000.0
#: Sampling rates a file or parameter may name, Hz (AG500 200, AG501 up to 1250,
#: NDI Wave 100-400; mview/EST tracks are often resampled to 100-500).
MIN_RATE_HZ = 1.0
MAX_RATE_HZ = 10_000.0
#: Largest |angle| a reader accepts, degrees. A device gives ±180°; 2000 rather than
#: 360 for the reason of MAX_ABS_MM (artk's reference files count up to 1118 in
#: every column). Garbage read as float32 (1e30, random bytes) is far beyond.
MAX_ABS_DEG = 2000.0
#: Largest |rms| a reader accepts (the device's fit residual, in its own units). A
#: device's is >= 0 and mostly below 100; small negative values are let through
#: (test generators and converters write them), not a float32 of garbage (±1e30, inf).
MAX_ABS_RMS = 100_000.0
#: Values per plausibility block (2 MiB of float32, about 4700 frames of 16 sensors):
#: the block and its byte masks stay in cache (L3; measured as fast as 512 KiB
#: blocks in L2, with a quarter of the per-block calls), and a file is never
#: loaded whole.
_CHECK_VALUES = 1 << 19
_ORIENTATION_LIMITS = np.array([MAX_ABS_DEG, MAX_ABS_DEG, MAX_ABS_RMS], np.float32)

# --- the description in header keys ----------------------------------------------


def description_fields(
    layout: SensorLayout, info: RecordingInfo, *, ascii: bool = False
) -> dict[str, str]:
    """Header values that describe ``layout`` and ``info``, in the order written.

    ``ChannelNames`` is left out when a name holds a comma (the list's separator);
    ``EmacapInfo`` holds those names anyway. ``ascii`` escapes non-ASCII text in
    the JSON (formats whose header is not UTF-8).
    """
    record = {**info.to_dict(), "layout": layout.to_dict()}
    out: dict[str, str] = {}
    if not any("," in n for n in layout.names):
        out[KEY_NAMES] = ",".join(layout.names)
    out[KEY_ROLES] = ",".join(c.role.value for c in layout.channels)
    out[KEY_FRAME] = info.frame.value
    out[KEY_INFO] = json.dumps(
        to_jsonable(record), ensure_ascii=ascii, allow_nan=False, separators=(",", ":")
    )
    return out


def parse_description(
    fields: Mapping[str, str],
    n_channels: int,
    path: PathLike,
    offset_of: Callable[[str], int | None],
    names: list[str] | None = None,
) -> tuple[SensorLayout | None, RecordingInfo]:
    """The layout (None if the header names none) and info the header keys describe.

    ``names`` are the channel names a format holds itself (EST channel names);
    they take the place of ``ChannelNames``. ``ChannelNames``/``ChannelRoles``/
    ``CoordinateFrame`` win over ``EmacapInfo`` where they disagree (another tool
    may have edited them); the layout's name and descriptions come from
    ``EmacapInfo`` when its names and roles agree, else from a built-in layout
    with these names and roles.

    Raises
    ------
    FormatError
        Names or roles that do not fit ``n_channels`` (wrong count, repeated or
        empty names, unknown roles), an unknown frame, or malformed ``EmacapInfo``;
        it names ``path`` and the byte offset ``offset_of(key)`` of the value.
    """

    def fail(key: str, msg: str) -> FormatError:
        return FormatError(f"{key}={fields[key][:60]!r}: {msg}", path, offset_of(key))

    info = RecordingInfo()
    stored: SensorLayout | None = None
    if KEY_INFO in fields:
        try:
            record = json.loads(fields[KEY_INFO])
        except json.JSONDecodeError as e:
            raise fail(KEY_INFO, f"not JSON ({e.msg})") from None
        try:
            info = RecordingInfo.from_dict(record, os.fspath(path))
            if isinstance(record.get("layout"), dict):
                stored = SensorLayout.from_dict(record["layout"], os.fspath(path))
        except (FormatError, UsageError) as e:
            raise fail(KEY_INFO, str(getattr(e, "message", e))) from None
    if names is None and stored is not None:
        names = stored.names
    if KEY_NAMES in fields:
        names = [n.strip() for n in fields[KEY_NAMES].split(",")]
        if len(names) != n_channels:
            raise fail(KEY_NAMES, f"names {len(names)} channels, the file has {n_channels}")
        if not all(names) or len(set(names)) != len(names):
            raise fail(KEY_NAMES, "names must be non-empty and distinct")
    if names is not None and len(names) != n_channels:
        raise fail(KEY_INFO, f"its layout has {len(names)} channels, the file has {n_channels}")
    roles: list[ChannelRole] | None = None
    if KEY_ROLES in fields:
        try:
            roles = [ChannelRole(r.strip().lower()) for r in fields[KEY_ROLES].split(",")]
        except ValueError:
            known = ", ".join(r.value for r in ChannelRole)
            raise fail(KEY_ROLES, f"unknown role (known: {known})") from None
        if len(roles) != n_channels:
            raise fail(KEY_ROLES, f"gives {len(roles)} roles, the file has {n_channels} channels")
    if KEY_FRAME in fields:
        try:
            info = info.replace(frame=CoordinateFrame.parse(fields[KEY_FRAME], KEY_FRAME))
        except UsageError as e:
            raise fail(KEY_FRAME, str(e).partition(": ")[2]) from None
    if names is None:
        if roles is not None:
            raise FormatError(f"{KEY_ROLES} without {KEY_NAMES}", path, offset_of(KEY_ROLES))
        return None, info
    return _layout(names, roles, stored), info


def _layout(
    names: list[str], roles: list[ChannelRole] | None, stored: SensorLayout | None
) -> SensorLayout:
    def fits(lay: SensorLayout) -> bool:
        return lay.names == names and (roles is None or [c.role for c in lay] == roles)

    if stored is not None and fits(stored):
        return stored
    for name in builtin_layouts():
        lay = SensorLayout.builtin(name)
        if fits(lay):
            return lay
    rs = roles or [ChannelRole.ARTICULATOR] * len(names)
    return SensorLayout(KEY_NAMES, tuple(Channel(n, r) for n, r in zip(names, rs, strict=True)))


# --- what a format cannot hold ---------------------------------------------------

#: What :func:`lost_items` can report; a format says which of these it holds.
ITEMS = ("names", "roles", "frame", "steps", "text", "words", "phones", "sync",
         "calibration", "sync_channel")  # fmt: skip


def lost_items(layout: SensorLayout, info: RecordingInfo, holds: Collection[str]) -> list[str]:
    """The parts of the description that a format holding ``holds`` (of :data:`ITEMS`) loses.

    Source file names and the reading tool are not counted: the written file is
    the new source. Names are lost only if they are not ``Ch1 … ChN``, roles only
    if some channel is not an articulator (or a silent one, unused again when read).
    """
    lost: dict[str, bool] = {
        "names": layout.names != SensorLayout.generic(layout.n_channels).names,
        # a silent channel is unused again when read back (emacap.sensors.SILENT)
        "roles": any(
            c.role is not ChannelRole.ARTICULATOR
            and not (c.role is ChannelRole.UNUSED and SILENT in c.description)
            for c in layout
        ),
        "frame": info.frame is not CoordinateFrame.DEVICE,
        "steps": bool(info.provenance.steps),
        "text": bool(info.text),
        "words": bool(info.words),
        "phones": bool(info.phones),
        "sync": info.sync is not None,
        "calibration": info.calibration is not None,
        "sync_channel": info.sync_channel is not None,
    }
    label = {
        "names": f"channel names ({_short(layout.names)})",
        "roles": "channel roles",
        "frame": f"the coordinate frame ({info.frame.value})",
        "steps": f"provenance steps ({_short([s.name for s in info.provenance.steps])})",
        "text": "the text",
        "words": f"{len(info.words)} word labels",
        "phones": f"{len(info.phones)} phone labels",
        "sync": "the sync record",
        "calibration": "the calibration record",
        "sync_channel": "the sync channel",
    }
    return [label[k] for k in ITEMS if lost[k] and k not in holds]


def _short(items: list[str], n: int = 4) -> str:
    return ", ".join(items[:n]) + (", …" if len(items) > n else "")


def warn_lost(
    target: PathLike,
    layout: SensorLayout,
    info: RecordingInfo,
    holds: Collection[str],
    also: Collection[str] = (),
) -> None:
    """One warning naming what ``target``'s format loses (``also``: format-specific items)."""
    warn_dropped(os.fspath(target), [*lost_items(layout, info, holds), *also], stacklevel=4)


# --- plausible or refused --------------------------------------------------------


def check_rate(rate_hz: float, path: PathLike | None, offset: int | None = None) -> None:
    """A ``FormatError`` for a file's rate outside 1–10 000 Hz (``UsageError``
    naming ``rate_hz`` when ``path`` is None: a caller's parameter)."""
    if math.isfinite(rate_hz) and MIN_RATE_HZ <= rate_hz <= MAX_RATE_HZ:
        return
    msg = f"sampling rate {rate_hz:g} Hz is outside {MIN_RATE_HZ:g}-{MAX_RATE_HZ:g} Hz"
    if path is None:
        raise UsageError(f"rate_hz: {msg}")
    raise FormatError(msg, path, offset)


def first_implausible(positions: np.ndarray) -> tuple[int, int, int] | None:
    """``(frame, channel, axis)`` of the first implausible position, or None.

    ``positions`` is ``(n, ch, 3)`` mm. Plausible: all of x, y, z finite with
    ``|v| <= MAX_ABS_MM``, or all three NaN (a sensor not tracked). Checked in
    blocks, so a memory-mapped file is never loaded whole.
    """
    return _first_implausible(_array_blocks(positions), positions.shape, orientation=False)


def first_implausible_sample(values: np.ndarray) -> tuple[int, int, int] | None:
    """``(frame, channel, value)`` of the first implausible value of ``.pos`` samples, or None.

    ``values`` is ``(n, ch, k >= 6)`` float32 in a ``.pos`` sample's order: x, y, z
    (mm), the angles phi and theta (degrees), the fit residual rms; further
    columns (extra) are not checked. The first implausible position in file order
    (:func:`first_implausible`) wins; without one, the first implausible angle
    (NaN or within ±``MAX_ABS_DEG``) or rms (NaN or within ±``MAX_ABS_RMS``).
    """
    return _first_implausible(_array_blocks(values), values.shape, orientation=True)


def first_implausible_in_file(
    path: PathLike, at: int, shape: tuple[int, int, int]
) -> tuple[int, int, int] | None:
    """:func:`first_implausible_sample` of the ``shape`` little-endian float32 samples
    stored in ``path`` from byte ``at``, read through a buffer of one block.

    Reading costs what the kernel's copy costs, about ``numpy.fromfile`` without its
    new array, and leaves the file's pages out of the process's memory (a memory
    map of them would count them in its resident set).
    """
    return _first_implausible(_file_blocks(path, at, shape), shape, orientation=True)


def _block_frames(shape: tuple[int, ...]) -> int:
    n, ch, k = shape
    return min(n, max(1, _CHECK_VALUES // max(1, ch * k)))


def _array_blocks(values: np.ndarray) -> Iterator[np.ndarray]:
    values = np.asarray(values)  # a plain view: a memmap's slices cost more
    step = _block_frames(values.shape)
    for s in range(0, len(values), step):
        yield np.ascontiguousarray(values[s : s + step], np.float32)


def _file_blocks(path: PathLike, at: int, shape: tuple[int, int, int]) -> Iterator[np.ndarray]:
    n = shape[0]
    step = _block_frames(shape)
    buf = np.empty((step, *shape[1:]), "<f4")
    try:
        with open(path, "rb", buffering=0) as f:
            f.seek(at)
            for s in range(0, n, step):
                block = buf[: min(step, n - s)]
                got, want = 0, block.nbytes
                raw = block.data.cast("B")
                while got < want:
                    more = f.readinto(raw[got:])
                    if not more:
                        raise FormatError("shorter than when it was opened", path, at + got)
                    got += more
                yield block
    except OSError as e:
        raise FormatError(f"cannot read: {e.strerror}", path) from None


def _first_implausible(
    blocks: Iterator[np.ndarray], shape: tuple[int, ...], orientation: bool
) -> tuple[int, int, int] | None:
    """The first implausible value of the ``shape`` samples that ``blocks`` hold, one
    C-contiguous float32 block of :func:`_block_frames` frames after another."""
    n, ch, k = shape
    if n * ch * k == 0:
        return None
    screen = min(MAX_ABS_MM, MAX_ABS_DEG, MAX_ABS_RMS) if orientation else MAX_ABS_MM
    size = _block_frames(shape) * ch * k
    glance = _Glance(size, k, screen)
    later = None  # the first implausible angle or rms: reported if no position is
    s = 0
    for block in blocks:
        if block.size != glance.size:  # the last, shorter block
            glance = _Glance(block.size, k, screen)
        if not glance.plausible(block.reshape(-1)):
            pos, orient = _first_in_block(block, orientation)
            if pos is not None:
                return s + pos[0], pos[1], pos[2]
            if later is None and orient is not None:
                later = s + orient[0], orient[1], orient[2]
        s += len(block)
    return later


class _Glance:
    """A look at a block of ``size`` values (``k`` per sensor sample) at a glance; its
    buffers and their views are made once, since a scan looks at hundreds of blocks."""

    def __init__(self, size: int, k: int, screen: float) -> None:
        self.size = size
        self.screen = screen
        self.nan = np.empty(size, bool)
        byte = self.nan.view(np.uint8)
        self.left, self.right = byte[:-1], byte[1:]
        self.differ = np.empty(size - 1, np.uint8)
        self.differ_any = self.differ.view(bool)  # 0 or 1: bool's any is the fast one
        # x, y and y, z of each sample: the neighbours whose NaN must agree
        self.xy_yz = (np.arange(size - 1) % k < 2).view(np.uint8)

    def plausible(self, flat: np.ndarray) -> bool:
        """True if every value of ``flat`` (C-contiguous float32, whole samples) is
        NaN or within ±``screen``, and each position is all NaN or none.

        False means "look closer" (:func:`_first_in_block`), not "implausible": an
        unchecked column (extra) or an rms beyond ``screen`` fails it too. Two
        reductions, a NaN mask and three byte passes over the block, which stays in
        cache; no per-NaN work, so dropouts cost nothing extra.
        """
        # NaN compares False: an all-NaN block is looked at closer
        if not (np.fmin.reduce(flat) >= -self.screen and np.fmax.reduce(flat) <= self.screen):
            return False
        np.isnan(flat, out=self.nan)
        # a value's NaN-ness against its next one's, kept where that pair is x, y or y, z
        np.bitwise_xor(self.left, self.right, out=self.differ)
        np.bitwise_and(self.differ, self.xy_yz, out=self.differ)
        return not self.differ_any.any()


def _first_in_block(
    block: np.ndarray, orientation: bool
) -> tuple[tuple[int, int, int] | None, tuple[int, int, int] | None]:
    """The plain rule on one block: ``(frame, channel, value)`` of its first implausible
    position and (with ``orientation``) of its first implausible angle or rms."""
    p = block[..., :3]
    nan = np.isnan(p)
    with np.errstate(invalid="ignore"):
        bad = (nan & ~nan.all(axis=2, keepdims=True)) | (~nan & ~(np.abs(p) <= MAX_ABS_MM))
        # NaN compares False: an angle or rms may be NaN
        wrong = np.abs(block[..., 3:6]) > _ORIENTATION_LIMITS if orientation else None
    return _first(bad, 0), None if wrong is None else _first(wrong, 3)


def _first(mask: np.ndarray, column: int) -> tuple[int, int, int] | None:
    if not mask.any():
        return None
    f, c, k = np.unravel_index(int(np.argmax(mask)), mask.shape)
    return int(f), int(c), column + int(k)


class ImplausibleDataError(FormatError):
    """A file holds positions no articulograph produces (``lenient`` reads them)."""


def check_positions(
    positions: np.ndarray,
    path: PathLike,
    lenient: bool,
    offset_of: Callable[[int, int, int], int | None],
) -> None:
    """Refuse implausible positions (:func:`first_implausible`) with a ``FormatError``
    naming ``path`` and ``offset_of(frame, channel, axis)``; with ``lenient``, warn once
    and keep them."""
    _refuse(_implausible(positions, first_implausible(positions), path, offset_of), lenient)


def check_samples(
    values: np.ndarray,
    path: PathLike,
    lenient: bool,
    offset_of: Callable[[int, int, int], int | None],
    at: int | None = None,
) -> None:
    """:func:`check_positions` of ``.pos``-ordered samples, their angles and rms too
    (:func:`first_implausible_sample`, one pass): one error, or with ``lenient`` one
    warning, for the first thing wrong. ``at``: ``values`` are the little-endian
    float32 stored in ``path`` from that byte (a memory map), read rather than
    touched (:func:`first_implausible_in_file`)."""
    where = (
        first_implausible_sample(values)
        if at is None
        else first_implausible_in_file(path, at, values.shape)
    )
    _refuse(_implausible(values, where, path, offset_of), lenient)


def _refuse(err: FormatError | None, lenient: bool) -> None:
    if err is None:
        return
    if not lenient:
        raise err
    warnings.warn(f"{err}; kept as read (lenient)", stacklevel=4)


def _implausible(
    values: np.ndarray,
    where: tuple[int, int, int] | None,
    path: PathLike,
    offset_of: Callable[[int, int, int], int | None],
) -> ImplausibleDataError | None:
    """The error for the implausible ``values[where]`` (a position, angle or rms)."""
    if where is None:
        return None
    f, c, k = where
    v = float(values[f, c, k])
    if k < 3:
        why = "a partly NaN position" if math.isnan(v) else f"{v:.6g} mm"
        what = (
            f", {'xyz'[k]}: {why} is no articulograph's value (|x|, |y|, |z| <= "
            f"{MAX_ABS_MM:g} mm, or all three NaN for an untracked sensor)"
        )
    elif k == 5:
        what = f": rms {v:.6g} is no articulograph's value (|rms| <= {MAX_ABS_RMS:g}, or NaN)"
    else:
        what = (
            f": angle {'phi' if k == 3 else 'theta'} {v:.6g}° is no articulograph's "
            f"value (|angle| <= {MAX_ABS_DEG:g}°, or NaN)"
        )
    return ImplausibleDataError(
        f"sample {f}, channel {c + 1}{what}; not a positions file, or corrupt",
        path,
        offset_of(f, c, k),
    )
