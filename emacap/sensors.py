"""Sensor identity: the one vocabulary of sensor names, and the one rule that gives
a device or a file its layout.

A sensor is known by its **name**, never by its channel position: a lab's AG501
has its own channel assignment, and a session may even order channels differently
from one trial to the next. This module holds

* the vocabulary (:data:`SENSORS`): canonical names (``TD``, ``UI``, ``LMA`` …),
  the aliases labs use for them (Haskins ``TR`` is the tongue dorsum, ``JAW`` the
  lower incisor, ``REF`` the upper incisor, ``NOSE`` the nasion …), the role each
  usually has and its side (subject's left or right, or the midline);
* :class:`SensorLayout`: the ordered channels of one recording (channel ``i`` is
  AG501 ``Ch{i+1}``), each with a name, a :class:`ChannelRole`, a description and
  the lab's own aliases; read from ``.toml``/``.json`` files (``docs/formats.md``)
  whose entries may name their 1-based ``channel``;
* :func:`decide_layout`, the one rule every reader, recorder, viewer, QA step and
  export uses: a lab's layout if one is given, else a built-in layout with exactly
  these names, else each channel's role from the device (where it states one) or
  the vocabulary; and, where the data is at hand, ``unused`` for a channel that
  carries nothing over the whole recording (:func:`silent_channels`).
"""

from __future__ import annotations

import enum
import functools
import json
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .atomic import write_text_atomic
from .errors import FormatError, UsageError

__all__ = [
    "ChannelRole",
    "Side",
    "Sensor",
    "SENSORS",
    "canonical_name",
    "sensor",
    "Channel",
    "SensorLayout",
    "builtin_layouts",
    "decide_layout",
    "silent_channels",
    "carries_signal",
    "mark_silent_unused",
    "SILENT",
]


class ChannelRole(str, enum.Enum):
    """What a sensor channel is glued to.

    ``BITEPLATE``: a sensor on the biteplate, tracked only in calibration trials.
    ``UNUSED``: nothing, or nothing this recording can use (unplugged, all zeros).
    """

    ARTICULATOR = "articulator"
    REFERENCE = "reference"
    BITEPLATE = "biteplate"
    UNUSED = "unused"


class Side(str, enum.Enum):
    """Where a sensor sits, seen from the subject: the midline, their left or right."""

    MIDLINE = "midline"
    LEFT = "left"
    RIGHT = "right"


@dataclass(frozen=True)
class Sensor:
    """One entry of the vocabulary: a placement, its canonical name and aliases."""

    name: str
    role: ChannelRole
    side: Side
    description: str
    aliases: tuple[str, ...] = ()


_A, _R, _B = ChannelRole.ARTICULATOR, ChannelRole.REFERENCE, ChannelRole.BITEPLATE
_M, _L, _RS = Side.MIDLINE, Side.LEFT, Side.RIGHT

#: Every sensor placement emacap knows, by canonical name. ``LC`` is the right lip
#: corner, as in Medina et al. (CVPR 2022), "the final sensor was placed at the right
#: lip corner apex"; the left corner is ``LCL`` (Haskins ``ML``, mouth left).
SENSORS: dict[str, Sensor] = {s.name: s for s in (
    Sensor("TD", _A, _M, "tongue dorsum", ("TR", "TBACK", "T3")),
    Sensor("TB", _A, _M, "tongue blade (midline)", ("TM", "TBODY", "T2")),
    Sensor("BR", _A, _RS, "tongue blade, right of midline", ("TBR",)),
    Sensor("BL", _A, _L, "tongue blade, left of midline", ("TBL",)),
    Sensor("TT", _A, _M, "tongue tip", ("TTIP", "T1")),
    Sensor("UL", _A, _M, "upper lip (vermilion border, midline)", ("ULIP",)),
    Sensor("LL", _A, _M, "lower lip (vermilion border, midline)", ("LLIP",)),
    Sensor("LC", _A, _RS, "lip corner (right)", ("RC", "MR", "RLC")),
    Sensor("LCL", _A, _L, "lip corner (left)", ("ML", "LLC")),
    Sensor("LI", _A, _M, "jaw: lower medial incisors", ("JAW", "LIN", "MAND")),
    Sensor("LJ", _A, _L, "jaw: left lower canine / first premolar", ("JAWL",)),
    Sensor("RJ", _A, _RS, "jaw: right lower canine / first premolar", ("JAWR",)),
    Sensor("UI", _R, _M, "upper incisor (gingiva above the medial incisors)", ("REF", "UIN", "UPI")),
    Sensor("LMA", _R, _L, "left mastoid process", ("LM", "LMAS", "LEAR")),
    Sensor("RMA", _R, _RS, "right mastoid process", ("RM", "RMAS", "REAR")),
    Sensor("NAS", _R, _M, "nasion (bridge of the nose)", ("NOSE", "NA", "NASION")),
    Sensor("BPF", _B, _M, "biteplate, front", ("BP1",)),
    Sensor("BPL", _B, _L, "biteplate, left", ("BP2",)),
    Sensor("BPR", _B, _RS, "biteplate, right", ("BP3",)),
)}  # fmt: skip

_BY_ANY_NAME: dict[str, str] = {
    key: s.name for s in SENSORS.values() for key in (s.name, *s.aliases)
}


def canonical_name(name: str, aliases: Sequence[str] = ()) -> str | None:
    """The canonical name of a channel label (case-insensitive), or ``None``.

    ``aliases`` are the channel's own other names (from a lab's layout file), tried
    after ``name``.
    """
    for key in (name, *aliases):
        found = _BY_ANY_NAME.get(str(key).strip().upper())
        if found is not None:
            return found
    return None


def sensor(name: str) -> Sensor | None:
    """The vocabulary entry for a channel label or alias, or ``None``."""
    key = canonical_name(name)
    return None if key is None else SENSORS[key]


_GENERIC = re.compile(r"ch(\d+)", re.IGNORECASE)


@dataclass(frozen=True)
class Channel:
    """One sensor channel of a layout.

    ``name`` is a short label (``TT``, ``UI``); ``description`` a human-readable
    placement (``tongue tip, 1 cm behind the apex``); ``aliases`` the lab's other
    names for it (``aliases = ["TD"]`` makes a channel named ``T3`` the tongue dorsum).
    """

    name: str
    role: ChannelRole = ChannelRole.ARTICULATOR
    description: str = ""
    aliases: tuple[str, ...] = ()

    @property
    def canonical(self) -> str | None:
        """The vocabulary's name for this channel (by its name, then its aliases)."""
        return canonical_name(self.name, self.aliases)

    @property
    def side(self) -> Side | None:
        s = self.canonical
        return None if s is None else SENSORS[s].side

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"name": self.name, "role": self.role.value,
                             "description": self.description}  # fmt: skip
        if self.aliases:
            d["aliases"] = list(self.aliases)
        return d


def _is_generic(c: Channel, i: int) -> bool:
    """A channel the layout says nothing about: named ``Ch{i+1}``, no description."""
    m = _GENERIC.fullmatch(c.name)
    return m is not None and int(m.group(1)) == i + 1 and not c.description and not c.aliases


@dataclass(frozen=True)
class SensorLayout:
    """Ordered sensor channels of a recording; channel ``i`` is AG501 ``Ch{i+1}``."""

    name: str
    channels: tuple[Channel, ...]
    description: str = ""

    def __post_init__(self) -> None:
        if not self.channels:
            raise UsageError(f"layout {self.name!r}: no channels")
        names = [c.name.lower() for c in self.channels]
        dupes = sorted({c.name for c in self.channels if names.count(c.name.lower()) > 1})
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

    def find(self, name: str) -> int | None:
        """0-based channel of sensor ``name``: the same name (case-insensitive), else
        the same sensor under another name or alias (``TR`` finds ``TD``); ``None``
        if the layout has no such sensor. Never a position."""
        low = str(name).strip().lower()
        for i, c in enumerate(self.channels):
            if c.name.lower() == low:
                return i
        canon = canonical_name(name)
        if canon is None:
            return None
        hits = [i for i, c in enumerate(self.channels) if c.canonical == canon]
        return hits[0] if len(hits) == 1 else None

    def index(self, channel: str | int) -> int:
        """0-based index of ``channel``: a name (or the vocabulary's name of the same
        sensor), an AG501 label ``ChN`` (N 1-based, as the device names them), or a
        0-based index.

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
        found = self.find(key)
        if found is not None:
            return found
        m = _GENERIC.fullmatch(key)
        if m and 1 <= int(m.group(1)) <= len(self):
            return int(m.group(1)) - 1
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

    @property
    def unused(self) -> list[int]:
        return self.indices(ChannelRole.UNUSED)

    def with_roles(self, roles: Mapping[int, ChannelRole], why: str = "") -> SensorLayout:
        """A copy with the roles of some 0-based channels changed (``why`` is appended
        to their description)."""
        chans = list(self.channels)
        for i, role in roles.items():
            c = chans[i]
            desc = f"{c.description} ({why})" if why and c.description else (why or c.description)
            chans[i] = replace(c, role=role, description=desc)
        return replace(self, channels=tuple(chans))

    def fit(self, n_channels: int, source: str | os.PathLike[str] | None = None) -> SensorLayout:
        """This layout for data of ``n_channels`` channels.

        Channels the layout leaves out (a lab's file naming only channels 1–9) are
        ``ChN`` articulators; channels beyond the data are refused, naming the first
        one the layout describes there, unless the layout says nothing about them.
        """
        n = len(self.channels)
        if n == n_channels:
            return self
        if n < n_channels:
            extra = tuple(Channel(f"Ch{i + 1}") for i in range(n, n_channels))
            return replace(self, channels=self.channels + extra)
        beyond = [i for i in range(n_channels, n) if not _is_generic(self.channels[i], i)]
        if beyond:
            c = self.channels[beyond[0]]
            what = "the data" if source is None else os.fspath(source)
            raise UsageError(
                f"layout: {self.name!r} has {n} channels, {what} has {n_channels} (channel "
                f"{beyond[0] + 1}, {c.name}, is beyond them)"
            )
        return replace(self, channels=self.channels[:n_channels])

    # --- construction ---------------------------------------------------
    @classmethod
    def generic(cls, n_channels: int, name: str = "generic") -> SensorLayout:
        """``Ch1 … ChN``, all articulators: the layout of a file with no labels."""
        return cls(name, tuple(Channel(f"Ch{i + 1}") for i in range(n_channels)))

    @classmethod
    def builtin(cls, name: str) -> SensorLayout:
        """A layout shipped with emacap, e.g. ``medina2022`` (read once per process)."""
        return _builtin(name)

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "<dict>") -> SensorLayout:
        """A layout from its JSON/TOML form: ``channels`` is a list of entries with
        ``name``, optional ``role`` (default articulator), ``description``, ``aliases``
        and ``channel`` (1-based; default: the entry's place in the list). Channels no
        entry names are ``ChN``. A bad entry is a ``FormatError`` naming ``source``
        and the entry."""
        if not isinstance(d, dict) or not isinstance(d.get("channels"), list):
            raise FormatError("not a sensor layout (no list of channels)", source)
        placed: dict[int, Channel] = {}
        for k, entry in enumerate(d["channels"], 1):
            where = f"channel entry {k}"
            if not isinstance(entry, dict):
                raise FormatError(f"{where}: not a table of name, role, …", source)
            number = entry.get("channel", k if not placed else max(placed) + 1)
            if isinstance(number, str) and _GENERIC.fullmatch(number.strip()):
                number = int(number.strip()[2:])
            if isinstance(number, bool) or not isinstance(number, int) or number < 1:
                raise FormatError(f"{where}: channel {number!r} is not a 1-based channel number",
                                  source)  # fmt: skip
            where = f"{where} (channel {number})"
            if number in placed:
                raise FormatError(f"{where}: channel {number} is already named "
                                  f"{placed[number].name!r}", source)  # fmt: skip
            name = entry.get("name")
            if not isinstance(name, str) or not name.strip():
                raise FormatError(f"{where}: no name", source)
            role_text = str(entry.get("role", "articulator")).strip().lower()
            try:
                role = ChannelRole(role_text)
            except ValueError:
                known = ", ".join(r.value for r in ChannelRole)
                raise FormatError(f"{where}: unknown role {entry.get('role')!r} "
                                  f"(known: {known})", source) from None  # fmt: skip
            aliases = entry.get("aliases", ())
            if isinstance(aliases, str):
                aliases = (aliases,)
            if not all(isinstance(a, str) for a in aliases):
                raise FormatError(f"{where}: aliases must be names", source)
            placed[number] = Channel(name.strip(), role, str(entry.get("description", "")),
                                     tuple(a.strip() for a in aliases))  # fmt: skip
        if not placed:
            raise FormatError("not a sensor layout (no channels)", source)
        chans = tuple(placed.get(i, Channel(f"Ch{i}")) for i in range(1, max(placed) + 1))
        try:
            return cls(str(d.get("name", "custom")), chans, str(d.get("description", "")))
        except UsageError as e:
            raise FormatError(str(e), source) from None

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
        for i, c in enumerate(self.channels, 1):
            lines += ["[[channels]]", f"channel = {i}", f"name = {q(c.name)}",
                      f"role = {q(c.role.value)}", f"description = {q(c.description)}"]  # fmt: skip
            if c.aliases:
                lines.append(f"aliases = [{', '.join(q(a) for a in c.aliases)}]")
            lines.append("")
        return "\n".join(lines)


@functools.cache
def _builtin(name: str) -> SensorLayout:
    # decide_layout compares every read file's names with the built-ins: parse each once
    pkg = resources.files("emacap") / "layouts" / f"{name}.toml"
    if not pkg.is_file():
        raise UsageError(f"no built-in layout {name!r} (have: {', '.join(builtin_layouts())})")
    return SensorLayout.from_dict(_parse_toml(pkg.read_text("utf-8"), f"<builtin {name}>"))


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


# --- the layout rule ---------------------------------------------------------

#: Why a channel became unused from its data (in its description).
SILENT = "no signal in this recording: positions all zero or NaN, rms 0"


def silent_channels(positions: np.ndarray, rms: np.ndarray | None = None,
                    channels: Sequence[int] | None = None) -> list[int]:
    """0-based channels that carry nothing over the whole recording: every position
    zero or NaN and every rms zero or NaN (an unplugged AG501 channel).

    ``positions`` (n, ch, 3) mm, ``rms`` (n, ch). A recording with no frames has
    none. Only channels whose first frame is silent are scanned in full, so a
    memory-mapped hour costs one row for the channels in use. ``channels``: look
    at these only (default all).
    """
    pos = np.asarray(positions)
    if pos.ndim != 3 or pos.shape[0] == 0:
        return []

    look = range(pos.shape[1]) if channels is None else channels
    r = None if rms is None else np.asarray(rms)

    def silent(c: int, rows: slice) -> bool:
        return not carries_signal(pos[rows, c:c + 1], None if r is None else r[rows, c:c + 1]).any()

    block = 1 << 15
    return [c for c in look if silent(c, slice(0, 1))
            and all(silent(c, slice(s, s + block)) for s in range(0, pos.shape[0], block))]


def carries_signal(positions: np.ndarray, rms: np.ndarray | None = None) -> np.ndarray:
    """(n, ch) bool: the channel carries something in the frame (a position that is
    finite and not zero, or an rms that is); the opposite of an unplugged channel's
    frames. ``positions`` (n, ch, 3), ``rms`` (n, ch)."""
    pos = np.asarray(positions)
    out = (np.isfinite(pos) & (pos != 0)).any(axis=2)
    if rms is not None:
        r = np.asarray(rms)
        out |= np.isfinite(r) & (r != 0)
    return out


def mark_silent_unused(layout: SensorLayout, positions: np.ndarray,
                       rms: np.ndarray | None = None) -> SensorLayout:
    """``layout`` with every silent channel (:func:`silent_channels`) made ``unused``."""
    used = [i for i, c in enumerate(layout.channels) if c.role is not ChannelRole.UNUSED]
    silent = silent_channels(positions, rms, used)
    if not silent:
        return layout
    return layout.with_roles({c: ChannelRole.UNUSED for c in silent}, SILENT)


def decide_layout(
    names: Sequence[str] | int,
    *,
    layout: SensorLayout | str | os.PathLike[str] | None = None,
    roles: Sequence[str | ChannelRole] = (),
    positions: np.ndarray | None = None,
    rms: np.ndarray | None = None,
    source: str | os.PathLike[str] | None = None,
    name: str = "device",
) -> SensorLayout:
    """The layout of a device or a file: the one rule for sensor names and roles.

    Parameters
    ----------
    names : sequence of str, or int
        The channel names the device or file gives (empty ones become ``ChN``), or
        just the channel count.
    layout : SensorLayout, built-in name or file, optional
        A lab's layout: it decides names and roles (fitted to the channel count,
        :meth:`SensorLayout.fit`).
    roles : sequence of str, optional
        Roles the device states, one per channel (cs5recorder's ``SensIsRef``).
    positions, rms : arrays, optional
        The recording's (n, ch, 3) positions and (n, ch) rms: silent channels
        become ``unused`` (:func:`mark_silent_unused`).
    source :
        What the names come from, for messages.
    name :
        The name of a layout made here.

    Without ``layout``: a built-in layout with exactly these names, if there is
    one; else each channel's stated role, else the vocabulary's role for its name
    or alias (``UI``/``REF``, ``LMA``, ``RMA``, ``NAS``/``NOSE`` are references,
    ``BPF``/``BPL``/``BPR`` biteplate sensors), else articulator.
    """
    labels = ([f"Ch{i + 1}" for i in range(names)] if isinstance(names, int)
              else [str(n).strip() or f"Ch{i + 1}" for i, n in enumerate(names)])  # fmt: skip
    n = len(labels)
    if layout is not None:
        lay = layout if isinstance(layout, SensorLayout) else _load(layout)
        lay = lay.fit(n, source)
    else:
        known = next((b for b in map(SensorLayout.builtin, builtin_layouts())
                      if b.names == labels), None)  # fmt: skip
        lay = known if known is not None else _from_names(labels, roles, name)
    if positions is not None:
        lay = mark_silent_unused(lay, positions, rms)
    return lay


def _from_names(labels: list[str], roles: Sequence[str | ChannelRole], name: str) -> SensorLayout:
    if roles and len(roles) != len(labels):
        raise UsageError(f"roles: {len(roles)} roles for {len(labels)} channels")
    chans = []
    for i, lab in enumerate(labels):
        known = sensor(lab)
        stated = ChannelRole(roles[i]) if roles and roles[i] else None
        role = stated or (known.role if known else ChannelRole.ARTICULATOR)
        chans.append(Channel(lab, role, known.description if known else ""))
    return SensorLayout(name, tuple(chans))


def _load(layout: str | os.PathLike[str]) -> SensorLayout:
    try:
        return SensorLayout.load(layout)
    except UsageError as e:  # e.g. repeated names: say which file, as the parameter
        raise UsageError(f"layout: {os.fspath(layout)}: {e}") from None
