"""What a recording's numbers mean: :class:`RecordingInfo`, in the spirit of
MNE-Python's ``Info``.

A :class:`~emacap.model.Recording` holds its sensor layout (names and roles,
:class:`~emacap.model.SensorLayout`) and a :class:`RecordingInfo`:

* ``frame``: the coordinate frame of the positions (:class:`CoordinateFrame`);
* ``provenance``: the source files, the tool and version that made the data, and
  every processing step with its parameters, oldest first;
* ``text``, ``words``, ``phones``: the prompt and time-aligned labels;
* ``sync``: the sync record (``SyncResult.to_dict()``) when the trial was aligned;
* ``calibration``: the head-correction record when the data was corrected;
* ``sync_channel``: the 0-based audio channel that carries the device's sync pulse.

Every reader fills it, every writer keeps what its format can hold and names what
it drops in one :class:`MetadataLossWarning` (:func:`warn_dropped`).
"""

from __future__ import annotations

import enum
import math
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

from .errors import FormatError, UsageError

__all__ = [
    "CoordinateFrame",
    "Interval",
    "Step",
    "Provenance",
    "RecordingInfo",
    "MetadataLossWarning",
    "warn_dropped",
    "tool_name",
]


class CoordinateFrame(str, enum.Enum):
    """The frame positions are given in (``docs/units.md``).

    ``DEVICE``: the articulograph's own axes. ``HEAD``: relative to the reference
    sensors at a reference pose. ``OCCLUSAL``: x forward along the occlusal plane,
    z up, origin at the upper incisor (biteplate). ``NORMPOS``: Carstens NormPos
    (x forward, y left, z up, from the reference sensors).
    """

    DEVICE = "device"
    HEAD = "head"
    OCCLUSAL = "occlusal"
    NORMPOS = "normpos"

    @property
    def head_corrected(self) -> bool:
        return self is not CoordinateFrame.DEVICE

    @classmethod
    def parse(cls, value: str | CoordinateFrame, what: str = "frame") -> CoordinateFrame:
        """The frame named ``value`` (case-insensitive); ``UsageError`` naming ``what``."""
        if isinstance(value, CoordinateFrame):
            return value
        try:
            return cls(str(value).strip().lower())
        except ValueError:
            names = ", ".join(f.value for f in cls)
            raise UsageError(f"{what}: unknown coordinate frame {value!r} (choose {names})") from None


@dataclass(frozen=True)
class Interval:
    """A labelled stretch of time, seconds from the recording's first EMA sample."""

    start_s: float
    end_s: float
    label: str

    def __post_init__(self) -> None:
        if not (math.isfinite(self.start_s) and math.isfinite(self.end_s)):
            raise UsageError(f"Interval {self.label!r}: start_s and end_s must be finite")
        if self.end_s < self.start_s:
            raise UsageError(
                f"Interval {self.label!r}: end_s {self.end_s} is before start_s {self.start_s}"
            )

    def to_dict(self) -> dict[str, Any]:
        return {"start_s": self.start_s, "end_s": self.end_s, "label": self.label}


@dataclass(frozen=True)
class Step:
    """One processing step: its name (``head_correct``), parameters and tool version."""

    name: str
    params: Mapping[str, Any] = field(default_factory=dict)
    tool: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "params": dict(self.params), "tool": self.tool}


def tool_name() -> str:
    """``"emacap X.Y.Z"``: what provenance records as the tool."""
    from . import __version__

    return f"emacap {__version__}"


@dataclass(frozen=True)
class Provenance:
    """Where the data came from: source files, the tool that made it, the steps since."""

    sources: tuple[str, ...] = ()
    tool: str = ""
    steps: tuple[Step, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {
            "sources": list(self.sources),
            "tool": self.tool,
            "steps": [s.to_dict() for s in self.steps],
        }


@dataclass(frozen=True)
class RecordingInfo:
    """The typed, validated description of a recording (see the module docstring).

    Build a changed copy with :meth:`replace` or :meth:`with_step`; an info is
    immutable, so a step's output never changes its input's description.
    """

    frame: CoordinateFrame = CoordinateFrame.DEVICE
    provenance: Provenance = field(default_factory=Provenance)
    text: str | None = None
    words: tuple[Interval, ...] = ()
    phones: tuple[Interval, ...] = ()
    sync: Mapping[str, Any] | None = None
    calibration: Mapping[str, Any] | None = None
    sync_channel: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "frame", CoordinateFrame.parse(self.frame, "RecordingInfo.frame"))
        for name in ("words", "phones"):
            v = tuple(getattr(self, name))
            if not all(isinstance(i, Interval) for i in v):
                raise UsageError(f"RecordingInfo.{name}: expected Interval items")
            object.__setattr__(self, name, v)
        if self.sync_channel is not None and (
            isinstance(self.sync_channel, bool) or int(self.sync_channel) != self.sync_channel
            or self.sync_channel < 0
        ):
            raise UsageError(
                f"RecordingInfo.sync_channel: {self.sync_channel!r} is not a 0-based channel"
            )

    # --- changed copies -------------------------------------------------
    def replace(self, **changes: Any) -> RecordingInfo:
        return replace(self, **changes)

    def with_step(self, name: str, params: Mapping[str, Any] | None = None) -> RecordingInfo:
        """A copy with one more provenance step, stamped with this emacap's version."""
        p = self.provenance
        step = Step(name, dict(params or {}), tool_name())
        return replace(self, provenance=replace(p, steps=(*p.steps, step)))

    def with_source(self, source: str, tool: str | None = None) -> RecordingInfo:
        """A copy that names ``source`` (a file) first among the sources."""
        p = self.provenance
        sources = (source, *(s for s in p.sources if s != source))
        return replace(self, provenance=replace(p, sources=sources, tool=tool or p.tool))

    # --- JSON -----------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "frame": self.frame.value,
            "provenance": self.provenance.to_dict(),
            "text": self.text,
            "words": [w.to_dict() for w in self.words],
            "phones": [p.to_dict() for p in self.phones],
            "sync": None if self.sync is None else dict(self.sync),
            "calibration": None if self.calibration is None else dict(self.calibration),
            "sync_channel": self.sync_channel,
        }

    @classmethod
    def from_dict(cls, d: Any, source: str = "<recording info>") -> RecordingInfo:
        """Parse :meth:`to_dict`'s output; anything malformed is a ``FormatError``
        naming ``source``. Keys this version does not know are ignored."""
        if not isinstance(d, Mapping):
            raise FormatError("recording info is not a JSON object", source)
        try:
            prov = d.get("provenance") or {}
            steps = tuple(
                Step(str(s["name"]), dict(s.get("params") or {}), str(s.get("tool", "")))
                for s in prov.get("steps") or []
            )
            provenance = Provenance(
                tuple(str(s) for s in prov.get("sources") or []), str(prov.get("tool", "")), steps
            )
            sc = d.get("sync_channel")
            return cls(
                frame=CoordinateFrame.parse(d.get("frame", "device")),
                provenance=provenance,
                text=None if d.get("text") is None else str(d["text"]),
                words=_intervals(d.get("words")),
                phones=_intervals(d.get("phones")),
                sync=_record(d.get("sync"), "sync"),
                calibration=_record(d.get("calibration"), "calibration"),
                sync_channel=None if sc is None else int(sc),
            )
        except (UsageError, KeyError, TypeError, ValueError, AttributeError) as e:
            raise FormatError(f"malformed recording info: {e}", source) from None


def _intervals(v: Any) -> tuple[Interval, ...]:
    return tuple(
        Interval(float(i["start_s"]), float(i["end_s"]), str(i["label"])) for i in v or []
    )


def _record(v: Any, what: str) -> Mapping[str, Any] | None:
    if v is None:
        return None
    if not isinstance(v, Mapping):
        raise ValueError(f"{what} is not a JSON object")
    return dict(v)


class MetadataLossWarning(UserWarning):
    """A writer's format cannot hold part of a recording's description."""


def warn_dropped(target: str, dropped: Iterable[str], *, stacklevel: int = 3) -> None:
    """Warn once that ``target`` (a file) cannot hold the items in ``dropped``.

    Nothing is warned when ``dropped`` is empty. The message names every item, so
    a user sees in one line what the written file lost.
    """
    items = [d for d in dropped if d]
    if items:
        warnings.warn(
            f"{target}: this format cannot hold {', '.join(items)}; not written",
            MetadataLossWarning,
            stacklevel=stacklevel,
        )
