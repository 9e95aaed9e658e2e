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
from collections.abc import Callable, Collection, Mapping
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
_CHECK_BLOCK = 65536  # frames per plausibility pass: bounded memory on a memory map
_DEG_BITS = np.float32(MAX_ABS_DEG).view(np.uint32)
_RMS_BITS = np.float32(MAX_ABS_RMS).view(np.uint32)
_LIMIT_BITS = np.float32(MAX_ABS_MM).view(np.uint32)
_INF_BITS = np.float32(np.inf).view(np.uint32)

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
        "roles": any(c.role is not ChannelRole.ARTICULATOR
                     and not (c.role is ChannelRole.UNUSED and SILENT in c.description)
                     for c in layout),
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
    for s in range(0, positions.shape[0], _CHECK_BLOCK):
        block = np.asarray(positions[s : s + _CHECK_BLOCK], np.float32)
        # On the float32 bits without the sign, order is magnitude order, +inf is
        # 0x7f800000 and every NaN is above it: one integer pass finds both kinds of
        # bad triple (largest beyond the limit while the smallest is not a NaN).
        m = block.view(np.uint32) & np.uint32(0x7FFFFFFF)
        x, y, z = m[..., 0], m[..., 1], m[..., 2]
        hi = np.maximum(np.maximum(x, y), z)
        if hi.max(initial=0) <= _LIMIT_BITS:
            continue
        lo = np.minimum(np.minimum(x, y), z)
        bad_triple = (hi > _LIMIT_BITS) & (lo <= _INF_BITS)
        if not bad_triple.any():
            continue
        f, c = (int(v[0]) for v in np.nonzero(bad_triple))
        v = block[f, c]
        nan = np.isnan(v)
        with np.errstate(invalid="ignore"):
            bad = (nan & ~nan.all()) | (~nan & ~(np.abs(v) <= MAX_ABS_MM))
        return s + f, c, int(np.argmax(bad))
    return None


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
    _refuse(_positions_error(positions, path, offset_of), lenient)


def check_samples(
    values: np.ndarray,
    path: PathLike,
    lenient: bool,
    offset_of: Callable[[int, int, int], int | None],
) -> None:
    """:func:`check_positions` of ``values[..., :3]``, then the angles and rms of
    ``.pos``-ordered samples (:func:`first_implausible_orientation`): one error, or
    with ``lenient`` one warning, for the first thing wrong."""
    _refuse(_positions_error(values[:, :, :3], path, offset_of)
            or _orientation_error(values, path, offset_of), lenient)


def _refuse(err: FormatError | None, lenient: bool) -> None:
    if err is None:
        return
    if not lenient:
        raise err
    warnings.warn(f"{err}; kept as read (lenient)", stacklevel=4)


def _positions_error(
    positions: np.ndarray, path: PathLike, offset_of: Callable[[int, int, int], int | None]
) -> ImplausibleDataError | None:
    where = first_implausible(positions)
    if where is None:
        return None
    f, c, a = where
    v = float(positions[f, c, a])
    why = "a partly NaN position" if math.isnan(v) else f"{v:.6g} mm"
    return ImplausibleDataError(
        f"sample {f}, channel {c + 1}, {'xyz'[a]}: {why} is no articulograph's value "
        f"(|x|, |y|, |z| <= {MAX_ABS_MM:g} mm, or all three NaN for an untracked sensor); "
        "not a positions file, or corrupt",
        path,
        offset_of(f, c, a),
    )


def first_implausible_orientation(values: np.ndarray) -> tuple[int, int, int] | None:
    """``(frame, channel, value)`` of the first implausible angle or rms, or None.

    ``values`` is ``(n, ch, k >= 6)`` float32 in a ``.pos`` sample's order: the
    angles phi and theta (degrees) in columns 3 and 4, the fit residual in 5.
    Plausible: an angle NaN or within ±``MAX_ABS_DEG``; an rms NaN or within
    ±``MAX_ABS_RMS``. One integer pass over the float32 bits without the sign (a
    NaN's are above +inf's), in blocks, like :func:`first_implausible`.
    """
    limit = np.array([_DEG_BITS, _DEG_BITS, _RMS_BITS], np.uint32)
    for s in range(0, values.shape[0], _CHECK_BLOCK):
        block = np.asarray(values[s : s + _CHECK_BLOCK, :, 3:6], np.float32)
        m = block.view(np.uint32) & np.uint32(0x7FFFFFFF)
        if m.max(initial=0) <= _DEG_BITS:  # the common block: all within, no NaN
            continue
        bad = (m > limit) & (m <= _INF_BITS)  # finite beyond the limit, or infinite
        if not bad.any():
            continue
        f, c, k = (int(v[0]) for v in np.nonzero(bad))
        return s + f, c, 3 + k
    return None


def _orientation_error(
    values: np.ndarray, path: PathLike, offset_of: Callable[[int, int, int], int | None]
) -> ImplausibleDataError | None:
    where = first_implausible_orientation(values)
    if where is None:
        return None
    f, c, k = where
    v = float(values[f, c, k])
    what = (f"rms {v:.6g} is no articulograph's value (|rms| <= {MAX_ABS_RMS:g}, "
            "or NaN)") if k == 5 else (
            f"angle {'phi' if k == 3 else 'theta'} {v:.6g}° is no articulograph's value "
            f"(|angle| <= {MAX_ABS_DEG:g}°, or NaN)")
    return ImplausibleDataError(f"sample {f}, channel {c + 1}: {what}; not a positions file, "
                                "or corrupt", path, offset_of(f, c, k))
