"""A BIDS motion recording's labels as its ``_events.tsv``: the prompt, the words
and the phones, where BIDS tools look for what happened when.

Columns ``onset`` and ``duration`` (s; onset from the first row of the
``_motion.tsv``, the first EMA sample, which is what a label's time counts from),
``trial_type`` (``prompt``, ``word``, ``phone``) and ``value`` (the label). The
prompt spans the whole recording. Rows are sorted by onset, as BIDS asks; times
are written as the shortest text that reads back to the same float. BIDS TSV
cells cannot hold tabs or line breaks, so a label's runs of whitespace become one
space here (``_emacap.json`` keeps the label as it was, and emacap reads it from
there). A ``_events.json`` describes the columns.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

from ..atomic import write_text_atomic
from ..errors import FormatError
from ..recording_info import Interval, RecordingInfo
from ._io import read_tsv_table
from .sidecar import write_json

__all__ = ["EVENT_COLUMNS", "read_events", "write_events"]

EVENT_COLUMNS = ("onset", "duration", "trial_type", "value")
_TYPES = {
    "prompt": "the prompt the participant read; spans the recording",
    "word": "a word label (from the source's word tier: mview WORDS, a TextGrid)",
    "phone": "a phone label (from the source's phone tier)",
}
_WHITESPACE = re.compile(r"\s+")


def _cell(label: str) -> str:
    text = _WHITESPACE.sub(" ", label).strip()
    return text if text and text != "n/a" else "n/a"


def write_events(tsv: Path, json_path: Path, info: RecordingInfo, duration_s: float) -> bool:
    """Write ``info``'s prompt, words and phones as ``tsv`` and its sidecar ``json_path``.

    With no labels at all, neither is written and an older pair is removed (it would
    pass for this recording's). Returns whether they were written.
    """
    rows: list[tuple[float, float, str, str]] = []
    if info.text and info.text.strip():
        rows.append((0.0, float(duration_s), "prompt", info.text))
    for kind, labels in (("word", info.words), ("phone", info.phones)):
        rows += [(w.start_s, w.end_s - w.start_s, kind, w.label) for w in labels]
    if not rows:
        tsv.unlink(missing_ok=True)
        json_path.unlink(missing_ok=True)
        return False
    rows.sort(key=lambda r: r[0])  # stable: at one onset the prompt, then words, then phones
    write_text_atomic(tsv, "".join("\t".join(r) + "\n" for r in [EVENT_COLUMNS, *(
        (repr(float(a)), repr(float(d)), kind, _cell(label)) for a, d, kind, label in rows)]))
    write_json(json_path, {
        "onset": {"Description": "seconds from the first sample of the motion file "
                                 "(the first EMA frame)", "Units": "s"},
        "duration": {"Description": "how long the label lasts", "Units": "s"},
        "trial_type": {"Description": "what the row labels", "Levels": _TYPES},
        "value": {"Description": "the label: the prompt's text, the word or the phone "
                                 "(whitespace runs as one space)"},
    })  # fmt: skip
    return True


def read_events(tsv: Path) -> dict[str, Any]:
    """The labels of an ``_events.tsv``: ``text``, ``words``, ``phones`` for
    :meth:`RecordingInfo.replace` (only those it has). Rows of other trial types
    (another tool's events) are left out.

    Raises
    ------
    FormatError
        A row not as wide as the header, a header without ``onset``, ``duration``
        or ``trial_type``, or a time that is no finite number (naming file and line).
    """
    header, rows = read_tsv_table(tsv)
    missing = [c for c in ("onset", "duration", "trial_type") if c not in header]
    if missing:
        raise FormatError(f"no {', '.join(missing)} column", tsv)
    at = {c: header.index(c) for c in header}
    found: dict[str, list[tuple[float, float, str]]] = {k: [] for k in _TYPES}
    for i, cells in enumerate(rows, start=2):
        kind = cells[at["trial_type"]]
        if kind not in found:
            continue
        try:
            onset, duration = float(cells[at["onset"]]), float(cells[at["duration"]])
        except ValueError:
            raise FormatError(f"line {i}: onset/duration is not a number", tsv) from None
        if not (math.isfinite(onset) and math.isfinite(duration) and duration >= 0):
            raise FormatError(f"line {i}: onset {onset}, duration {duration}", tsv)
        value = cells[at["value"]] if "value" in at else ""
        found[kind].append((onset, duration, "" if value == "n/a" else value))
    out: dict[str, Any] = {}
    if found["prompt"]:
        out["text"] = found["prompt"][0][2]
    for kind, key in (("word", "words"), ("phone", "phones")):
        if found[kind]:
            out[key] = tuple(Interval(a, a + d, v) for a, d, v in found[kind])
    return out
