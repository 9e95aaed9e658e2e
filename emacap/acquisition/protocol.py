"""The protocol of a session: the prompts to read, at which rates, in which order.

A prompt list is a text file, one prompt per line (blank lines skipped; ids are
the line numbers, ``0001`` …), or a CSV file (``.csv``) with the columns
``id,text[,rate]`` and an optional header row naming them. A text holding a
comma is quoted (``1,"Thin sticks, thick bricks."``); a row whose unquoted text
is followed by a comma and a space (``1,hello, world``: the text "hello, world", or
"hello" at rate "world"?), a row whose third cell is no rate label (a word: letters, digits, ``-``, ``_``), or with a third cell under
an ``id,text`` header, is refused naming the file and line, never read as a
text cut at its comma. A CSV ``rate`` fixes
the rate that prompt is read at; prompts without one are read at each of the
protocol's ``rates`` (for example ``normal`` and ``fast``), ``repeats`` times
each. With a ``seed`` the prompt trials are shuffled reproducibly; calibration
trials (``biteplate``, ``palate``, ``rest``) always come first, in the order given.
"""

from __future__ import annotations

import csv
import enum
import hashlib
import io
import os
import random
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import FormatError, UsageError

__all__ = [
    "TrialKind", "Prompt", "PlannedTrial", "Protocol", "parse_prompts", "load_prompts", "prompts_csv",
]  # fmt: skip


class TrialKind(str, enum.Enum):
    """What a trial records; every kind but ``speech`` is a calibration trial."""

    SPEECH = "speech"
    BITEPLATE = "biteplate"  #: the bite plate held between the teeth: the occlusal frame
    PALATE = "palate"  #: a sensor traced along the palate
    REST = "rest"  #: head still, mouth closed: the reference sensors at rest

    @property
    def is_calibration(self) -> bool:
        return self is not TrialKind.SPEECH


#: What the operator is shown for each calibration trial.
CALIBRATION_TEXT = {
    TrialKind.BITEPLATE: "Hold the bite plate between the teeth, still",
    TrialKind.PALATE: "Trace the palate slowly, front to back, with the tongue-tip sensor",
    TrialKind.REST: "Sit still, mouth closed",
}


@dataclass(frozen=True)
class Prompt:
    """One line of a prompt list: an id, the text to read, and a fixed rate if any."""

    id: str
    text: str
    rate: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "text": self.text, "rate": self.rate}


@dataclass(frozen=True)
class PlannedTrial:
    """One trial the protocol asks for, in the order it is to be recorded.

    ``repeat`` counts from 1 among the trials of the same prompt and rate.
    """

    kind: TrialKind
    prompt_id: str
    text: str
    rate: str | None = None
    repeat: int = 1

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind.value,
            "prompt_id": self.prompt_id,
            "text": self.text,
            "rate": self.rate,
            "repeat": self.repeat,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PlannedTrial:
        return cls(
            TrialKind(d["kind"]),
            str(d["prompt_id"]),
            str(d["text"]),
            None if d.get("rate") is None else str(d["rate"]),
            int(d.get("repeat", 1)),
        )


_HEADER = ("id", "text", "rate")
#: What a CSV ``rate`` cell may be: one word (``normal``, ``fast``, ``slow-2``).
_RATE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]*")


def _prose_comma(lines: list[str], start: int, end: int) -> bool:
    """Whether a row of physical line ``start`` has an unquoted text followed by a
    comma and a space: ``1,hello, world`` is more likely the text "hello, world"
    than "hello" at rate "world", so it is not read as either."""
    if start != end or start > len(lines):
        return False  # a row over several lines has a quoted (multi-line) text
    raw = lines[start - 1]
    if raw.lstrip().startswith('"'):
        return False  # a quoted id: its commas make the split below unsafe; not prose
    rest = raw[raw.find(",") + 1 :]
    if rest.lstrip().startswith('"'):
        return False
    third = rest[rest.find(",") + 1 :]
    return third[:1].isspace()


def parse_prompts(text: str, *, csv_format: bool, source: str = "<prompts>") -> list[Prompt]:
    """The prompts of a prompt list's text.

    Raises
    ------
    FormatError
        A CSV row without text, with more than three columns, a third cell that
        is no rate label or under an ``id,text`` header (an unquoted comma in
        the text), broken quoting, or an id used twice; the message names
        ``source`` and the line.
    """
    prompts: list[Prompt] = []
    if not csv_format:
        for n, line in enumerate(text.splitlines(), 1):
            if line.strip():
                prompts.append(Prompt(f"{n:04d}", line.strip()))
        return prompts
    seen: dict[str, int] = {}
    first = True
    columns = 3  # the header's columns, once there is one
    # quotes are honoured after a space too (1, "a, b"); strict: a stray quote is an error
    reader = csv.reader(io.StringIO(text, newline=""), skipinitialspace=True, strict=True)
    rows = iter(reader)
    lines = [ln.rstrip("\r\n") for ln in io.StringIO(text, newline="")]  # as csv counts them
    n = 0
    while True:
        start = n + 1  # the physical line this row starts on
        try:
            row = next(rows)
        except StopIteration:
            break
        except csv.Error as e:
            raise FormatError(f"line {reader.line_num}: {e}", source) from None
        n = reader.line_num
        if not any(c.strip() for c in row):
            continue
        cells = [c.strip() for c in row]
        if first and tuple(c.lower() for c in cells) in (_HEADER[:2], _HEADER):
            first, columns = False, len(cells)
            continue
        first = False
        if len(cells) < 2 or not cells[1]:
            raise FormatError(f"line {n}: needs id,text[,rate]", source)
        if len(cells) > columns:
            quote = "; quote a text that holds a comma"
            raise FormatError(f"line {n}: {len(cells)} columns, expected "
                              f"{','.join(_HEADER[:columns])}{quote}", source)  # fmt: skip
        if len(cells) == 3 and cells[2] and not _RATE.fullmatch(cells[2]):
            raise FormatError(f"line {n}: {cells[2]!r} is not a rate (one word such as 'fast'); "
                              "quote a text that holds a comma", source)  # fmt: skip
        if len(cells) == 3 and cells[2] and _prose_comma(lines, start, n):
            raise FormatError(f"line {n}: is {cells[1]!r} at rate {cells[2]!r}, or the text "
                              f"{cells[1] + ', ' + cells[2]!r}? quote a text that holds a comma, "
                              "or write the rate with no space after its comma", source)  # fmt: skip
        pid = cells[0] or f"{n:04d}"
        if pid in seen:
            raise FormatError(f"line {n}: prompt id {pid!r} already used on line {seen[pid]}", source)
        seen[pid] = n
        rate = cells[2] if len(cells) == 3 and cells[2] else None
        prompts.append(Prompt(pid, cells[1], rate))
    return prompts


def load_prompts(path: str | os.PathLike[str]) -> list[Prompt]:
    """Read a prompt list: CSV if ``path`` ends in ``.csv``, else one prompt per line."""
    p = Path(path)
    try:
        text = p.read_text("utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        why = e.strerror if isinstance(e, OSError) else "not UTF-8 text"
        raise FormatError(f"cannot read prompt list: {why}", p) from None
    prompts = parse_prompts(text, csv_format=p.suffix.lower() == ".csv", source=str(p))
    if not prompts:
        raise FormatError("prompt list holds no prompts", p)
    return prompts


@dataclass(frozen=True)
class Protocol:
    """Prompts, the rates and repeats to read them at, the order, the calibration.

    Parameters
    ----------
    prompts:
        The prompt list.
    rates:
        Rate labels each prompt without its own rate is read at, in order.
    repeats:
        Trials per prompt and rate.
    seed:
        Shuffle the prompt trials with this seed; ``None`` keeps the list order
        (each prompt at every rate, then the next prompt; then the next repeat).
    calibration:
        Calibration trials recorded first, in this order.
    source:
        The prompt list's file, if any (recorded in the manifest).
    sha256:
        The hex sha256 of that file's bytes, as read (:meth:`from_file`).
    """

    prompts: tuple[Prompt, ...]
    rates: tuple[str, ...] = ("normal",)
    repeats: int = 1
    seed: int | None = None
    calibration: tuple[TrialKind, ...] = ()
    source: str | None = None
    sha256: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "prompts", tuple(self.prompts))
        object.__setattr__(self, "rates", tuple(str(r) for r in self.rates))
        object.__setattr__(self, "calibration", tuple(TrialKind(k) for k in self.calibration))
        if not self.rates:
            raise UsageError("rates: at least one rate is needed")
        if self.repeats < 1:
            raise UsageError(f"repeats: {self.repeats}, must be at least 1")
        if any(not k.is_calibration for k in self.calibration):
            raise UsageError("calibration: 'speech' is not a calibration trial")
        ids = [p.id for p in self.prompts]
        if len(set(ids)) != len(ids):
            raise UsageError("prompts: ids repeat")

    @classmethod
    def from_file(cls, path: str | os.PathLike[str], **kw: Any) -> Protocol:
        """A protocol over the prompt list at ``path`` (see :func:`load_prompts`)."""
        prompts = tuple(load_prompts(path))
        digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()
        return cls(prompts, source=str(path), sha256=digest, **kw)

    def same_plan(self, other: Protocol) -> bool:
        """Whether ``other`` asks for the same trials (prompts, rates, repeats, seed,
        calibration), wherever its file is."""
        a, b = self.to_dict(), other.to_dict()
        for d in (a, b):
            d.pop("source"), d.pop("sha256")
        return a == b

    def plan(self) -> list[PlannedTrial]:
        """Every trial to record, in recording order."""
        cal = [PlannedTrial(k, k.value, CALIBRATION_TEXT[k]) for k in self.calibration]
        speech = [
            PlannedTrial(TrialKind.SPEECH, p.id, p.text, rate, rep)
            for rep in range(1, self.repeats + 1)
            for p in self.prompts
            for rate in ((p.rate,) if p.rate else self.rates)
        ]
        if self.seed is not None:
            random.Random(self.seed).shuffle(speech)
        return cal + speech

    def to_dict(self) -> dict[str, Any]:
        return {
            "source": self.source,
            "sha256": self.sha256,
            "rates": list(self.rates),
            "repeats": self.repeats,
            "seed": self.seed,
            "calibration": [k.value for k in self.calibration],
            "prompts": [p.to_dict() for p in self.prompts],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Protocol:
        return cls(
            tuple(Prompt(str(p["id"]), str(p["text"]), p.get("rate")) for p in d["prompts"]),
            tuple(d.get("rates", ("normal",))),
            int(d.get("repeats", 1)),
            d.get("seed"),
            tuple(TrialKind(k) for k in d.get("calibration", ())),
            d.get("source"),
            d.get("sha256"),
        )


def prompts_csv(prompts: Iterable[Prompt]) -> str:
    """A CSV prompt list (with header) that :func:`parse_prompts` reads back."""
    out = io.StringIO(newline="")
    w = csv.writer(out, lineterminator="\n", quoting=csv.QUOTE_ALL)  # a lone \r stays text
    w.writerow(_HEADER)
    for p in prompts:
        w.writerow([p.id, p.text, p.rate or ""])
    return out.getvalue()
