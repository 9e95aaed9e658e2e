"""Praat TextGrids: a recording's prompt and time-aligned labels, through praatio.

praatio (maintained, reads Praat's long and short text formats in UTF-8 and
UTF-16, writes the long format Praat itself writes) does the parsing and the
writing; this module maps its interval tiers to :class:`RecordingInfo
<emacap.recording_info.RecordingInfo>`:

* tier ``text`` (also read: ``sentence``, ``prompt``, ``utterance``): one
  interval over the whole file holding the prompt, ``info.text``;
* tier ``words`` (also read: ``word``): ``info.words``;
* tier ``phones`` (also read: ``phone``, ``phonemes``): ``info.phones``.

Tier names are matched case-insensitively; other tiers and point tiers are
ignored. Times are seconds on the TextGrid's axis. A TextGrid beside a trial's
``.wav`` (same stem) is on that audio's axis; a recording's labels count from its
first EMA sample. The two differ by :func:`ema_start_in_audio_s`, the audio time
of the first EMA sample by the trial's sync model (114 ms in an ``emacap record``
trial; 0 without a model), which the trial reader subtracts
(:func:`~emacap.formats.trial.read_trial`) and the TextGrid writer of a
recording with audio adds back (:func:`~emacap.formats.write_recording`).
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Union

from ..atomic import atomic_path
from ..clock_model import ClockModel
from ..errors import FormatError, UsageError
from ..recording_info import Interval, RecordingInfo, warn_dropped

__all__ = [
    "TEXTGRID_MAGIC",
    "TextGridLabels",
    "TextGridDurationWarning",
    "is_textgrid",
    "read_textgrid",
    "write_textgrid",
    "textgrid_for",
    "apply_textgrid",
    "ema_start_in_audio_s",
]

PathLike = Union[str, "os.PathLike[str]"]

#: The first line of every Praat text file (after an optional byte-order mark).
TEXTGRID_MAGIC = 'File type = "ooTextFile"'
TIER_TEXT, TIER_WORDS, TIER_PHONES = "text", "words", "phones"
_TIER_NAMES = {
    TIER_TEXT: ("text", "sentence", "prompt", "utterance"),
    TIER_WORDS: ("words", "word"),
    TIER_PHONES: ("phones", "phone", "phonemes"),
}


class TextGridDurationWarning(UserWarning):
    """A TextGrid's duration differs from its audio's by more than one EMA frame."""


@dataclass(frozen=True)
class TextGridLabels:
    """What a TextGrid holds for a recording.

    ``text``: the prompt ('' when there is no text tier); ``words``/``phones``:
    intervals, seconds on the TextGrid's axis; ``start_s``/``end_s``: the
    TextGrid's own span, s.
    """

    text: str
    words: tuple[Interval, ...]
    phones: tuple[Interval, ...]
    start_s: float
    end_s: float

    @property
    def duration_s(self) -> float:
        return self.end_s - self.start_s


def is_textgrid(head: bytes) -> bool:
    """Whether a file's first bytes are a Praat text file (UTF-8 or UTF-16)."""
    for enc, bom in (("utf-8", b"\xef\xbb\xbf"), ("utf-16-le", b"\xff\xfe"),
                     ("utf-16-be", b"\xfe\xff")):  # fmt: skip
        body = head[len(bom):] if head.startswith(bom) else head
        n = len(TEXTGRID_MAGIC) * (2 if enc.startswith("utf-16") else 1)
        try:
            if body[:n].decode(enc) == TEXTGRID_MAGIC:
                return True
        except UnicodeDecodeError:
            continue
    return False


def textgrid_for(path: PathLike) -> Path | None:
    """The TextGrid beside ``path`` with the same stem (``0003.TextGrid``, any case)."""
    p = Path(path)
    for suffix in (".TextGrid", ".textgrid", ".TEXTGRID"):
        cand = p.with_suffix(suffix)
        if cand.is_file():
            return cand
    return None


def read_textgrid(path: PathLike) -> TextGridLabels:
    """Read a TextGrid's prompt, word and phone tiers (module docstring).

    Raises
    ------
    FormatError
        Unreadable or malformed file, naming it.
    """
    from praatio import textgrid as ptg

    p = Path(path)
    try:
        tg = ptg.openTextgrid(str(p), includeEmptyIntervals=False, reportingMode="silence",
                              duplicateNamesMode="rename")  # fmt: skip
    except OSError as e:
        raise FormatError(f"cannot read: {e.strerror}", p) from None
    except Exception as e:  # noqa: BLE001 - praatio raises plain exceptions of many kinds
        raise FormatError(f"not a readable Praat TextGrid ({type(e).__name__}: {e})", p) from None
    tiers: dict[str, Any] = {}
    for name in tg.tierNames:
        tier = tg.getTier(name)
        if getattr(tier, "tierType", "") != ptg.INTERVAL_TIER:
            continue
        for key, aliases in _TIER_NAMES.items():
            if name.strip().lower() in aliases and key not in tiers:
                tiers[key] = tier
    try:
        words, phones = (_intervals(tiers[k].entries) if k in tiers else ()
                         for k in (TIER_WORDS, TIER_PHONES))  # fmt: skip
    except UsageError as e:
        raise FormatError(str(e), p) from None
    text = " ".join(e.label.strip() for e in tiers[TIER_TEXT].entries) if TIER_TEXT in tiers else ""
    return TextGridLabels(text.strip(), tuple(words), tuple(phones),
                          float(tg.minTimestamp), float(tg.maxTimestamp))  # fmt: skip


def _intervals(entries: Iterable[Any]) -> tuple[Interval, ...]:
    return tuple(Interval(float(e.start), float(e.end), str(e.label).strip()) for e in entries
                 if str(e.label).strip())  # fmt: skip


def write_textgrid(
    path: PathLike, info: RecordingInfo, duration_s: float, *, offset_s: float = 0.0
) -> None:
    """Write ``info``'s prompt, words and phones as a TextGrid spanning ``[0, duration_s]``.

    Parameters
    ----------
    info:
        The labels: a ``text`` tier (one interval over the whole span) when
        ``info.text`` is set, a ``words`` tier when ``info.words``, a ``phones``
        tier when ``info.phones``. A TextGrid always has at least one tier: with
        no labels at all, an empty ``text`` tier.
    duration_s:
        The TextGrid's span, s (the audio's duration, for a TextGrid beside a wav).
    offset_s:
        Added to every label time (s from the first EMA sample) to put it on the
        TextGrid's axis; labels are clipped to the span and those outside it left out.

    The file is written atomically, in Praat's long text format (UTF-8).
    """
    from praatio import textgrid as ptg

    if not duration_s > 0:
        raise UsageError(f"duration_s: {duration_s!r} must be > 0")
    tg = ptg.Textgrid(minTimestamp=0.0, maxTimestamp=float(duration_s))
    text = (info.text or "").strip()
    tg.addTier(ptg.IntervalTier(TIER_TEXT, [(0.0, float(duration_s), text)] if text else [],
                                0.0, float(duration_s)))  # fmt: skip
    too_short = 0
    for name, labels in ((TIER_WORDS, info.words), (TIER_PHONES, info.phones)):
        if labels:
            entries, n = _on_span(labels, offset_s, float(duration_s))
            too_short += n
            tg.addTier(ptg.IntervalTier(name, entries, 0.0, float(duration_s)))
    warn_dropped(str(path), [f"{too_short} label(s) shorter than {MIN_LABEL_S:g} s"] if too_short
                 else [])  # fmt: skip
    with atomic_path(path) as tmp:
        tg.save(str(tmp), format="long_textgrid", includeBlankSpaces=True,
                reportingMode="silence")  # fmt: skip


#: praatio's ``MIN_INTERVAL_LENGTH``: it silently writes a shorter interval as blank.
MIN_LABEL_S = 1e-8


def _on_span(
    labels: Iterable[Interval], offset_s: float, end_s: float
) -> tuple[list[tuple[float, float, str]], int]:
    """The labels on the TextGrid's axis, clipped to it, and how many were too short to write."""
    out: list[tuple[float, float, str]] = []
    too_short = 0
    for iv in sorted(labels, key=lambda i: i.start_s):
        a, b = max(0.0, iv.start_s + offset_s), min(end_s, iv.end_s + offset_s)
        if out and a < out[-1][1]:  # praatio refuses overlaps: the later label starts later
            a = out[-1][1]
        if b > a and iv.label.strip():
            if b - a < MIN_LABEL_S:
                too_short += 1
                continue
            out.append((a, b, iv.label.strip()))
    return out, too_short


def ema_start_in_audio_s(info: RecordingInfo, first_seq: int | None) -> float:
    """Audio time (s from the first audio sample) of the EMA frame ``first_seq``.

    By the sync model in ``info.sync``; 0 without one, or without frames
    (``first_seq`` None): EMA sample 0 taken at audio time 0, as everywhere else.
    Label times (s from the first EMA sample) plus this are times on the audio's
    axis (the same clock: the drift between the two, ppm, is left out).

    Raises
    ------
    FormatError
        ``info.sync`` holds no readable clock model; the message names the source.
    """
    sync = info.sync
    if not sync or first_seq is None:
        return 0.0
    source = info.provenance.sources[0] if info.provenance.sources else "<recording info.sync>"
    if not isinstance(sync, dict) or not isinstance(sync.get("model"), dict):
        raise FormatError("sync record: no clock 'model'", source)
    return float(ClockModel.from_dict(sync["model"], source).time_s(first_seq))


def apply_textgrid(
    info: RecordingInfo,
    path: PathLike,
    *,
    audio_duration_s: float | None = None,
    frame_period_s: float | None = None,
    offset_s: float = 0.0,
) -> RecordingInfo:
    """``info`` with the labels of the TextGrid at ``path``, named last among the sources.

    The TextGrid's text replaces ``info.text`` when it has a text tier, its words
    and phones replace ``info.words``/``info.phones`` when it has those tiers.
    ``offset_s`` (the audio time of the first EMA sample, :func:`ema_start_in_audio_s`)
    is subtracted from every time: the TextGrid is on its audio's axis, the labels
    count from the first EMA sample.

    Warns
    -----
    TextGridDurationWarning
        The TextGrid's span differs from ``audio_duration_s`` (s) by more than
        ``frame_period_s`` (one EMA frame, s).
    """
    tg = read_textgrid(path)
    if audio_duration_s is not None and frame_period_s is not None:
        diff = abs(tg.duration_s - audio_duration_s)
        if diff > frame_period_s:
            warnings.warn(
                f"{path}: the TextGrid lasts {tg.duration_s:.4f} s, its audio "
                f"{audio_duration_s:.4f} s ({diff * 1e3:.1f} ms apart, more than one EMA "
                f"frame of {frame_period_s * 1e3:.1f} ms); labels used as they are",
                TextGridDurationWarning,
                stacklevel=3,
            )
    changes: dict[str, Any] = {}
    if tg.text:
        changes["text"] = tg.text
    if tg.words:
        changes["words"] = _shifted(tg.words, -offset_s)
    if tg.phones:
        changes["phones"] = _shifted(tg.phones, -offset_s)
    prov = info.provenance
    if str(path) not in prov.sources:  # after the positions file, which stays first
        changes["provenance"] = dataclasses.replace(prov, sources=(*prov.sources, str(path)))
    return info.replace(**changes)


def _shifted(labels: tuple[Interval, ...], by_s: float) -> tuple[Interval, ...]:
    if not by_s:
        return labels  # unchanged, bit for bit
    return tuple(dataclasses.replace(w, start_s=w.start_s + by_s, end_s=w.end_s + by_s)
                 for w in labels)  # fmt: skip
