"""Haskins ``mview`` MATLAB files (``.mat``), as read by Mark Tiede's mview.

One struct array (named after the utterance) with fields ``NAME``, ``SRATE``,
``SIGNAL``, ``SOURCE``, ``SENTENCE``, ``WORDS``, ``PHONES`` and ``LABELS``.
Element 0 is usually ``AUDIO`` (``SIGNAL`` ``(n, 1)``); every other element is
a sensor whose ``SIGNAL`` is ``(n, 3..6)``: x, y, z in mm, then up to three
orientation angles in degrees. The Haskins IEEE data is already head-corrected,
so a file without emacap's description reads as ``info.frame`` head.

The recording's description: ``SENTENCE`` is ``info.text``, ``WORDS`` and
``PHONES`` (``LABEL``, ``OFFS`` [start end] s) are ``info.words`` and
``info.phones``. emacap also writes a char variable ``emacap_info`` beside the
struct: the layout (roles, descriptions) and the rest of the
:class:`~emacap.recording_info.RecordingInfo` (frame, provenance, sync and
calibration records) as JSON, so nothing of the description is lost; mview
itself ignores it.

Mapping to :class:`~emacap.model.FrameBlock` (lossless for mview's six columns):

==========  ===========================================
column      FrameBlock field
==========  ===========================================
1–3         positions x, y, z (mm)
4–5         angles phi, theta (degrees)
6           extra (the third angle, degrees)
(none)      rms = NaN: mview stores no fit residual
==========  ===========================================

Writing puts x, y, z, phi, theta, extra in the six columns, so a ``.pos``
recording exported to mview keeps all but rms; the audio written is channel 0
(speech), since mview's AUDIO is mono.
"""

from __future__ import annotations

import io
import os
import re
from dataclasses import replace
from pathlib import Path
from typing import Any, Union

import numpy as np

from ..atomic import atomic_output
from ..errors import FormatError, UsageError
from ..model import FrameBlock, Recording, SensorLayout
from ..recording_info import CoordinateFrame, Interval, RecordingInfo
from ..sensors import decide_layout
from ._describe import (
    ITEMS,
    KEY_INFO,
    check_positions,
    check_rate,
    description_fields,
    parse_description,
    warn_lost,
)
from ._mat5 import Double, MatValue, Single, Struct, Text, check_mat5, write_mat5

__all__ = ["read_mview", "write_mview", "MVIEW_FIELDS"]

PathLike = Union[str, "os.PathLike[str]"]
MVIEW_FIELDS = ("NAME", "SRATE", "SIGNAL", "SOURCE", "SENTENCE", "WORDS", "PHONES", "LABELS")
_AUDIO = "AUDIO"
INFO_VAR = "emacap_info"
#: What Haskins/mview sensor names are glued to (their roles: :mod:`emacap.sensors`).
KNOWN_SENSORS: dict[str, str] = {
    "TR": "tongue rear (dorsum)",
    "TD": "tongue dorsum",
    "TB": "tongue body",
    "TM": "tongue middle",
    "TT": "tongue tip",
    "UL": "upper lip",
    "LL": "lower lip",
    "ML": "mouth corner, left",
    "LC": "lip corner",
    "JAW": "jaw, lower medial incisors",
    "JAWL": "jaw, left lower canine",
    "LI": "lower incisors",
    "UI": "upper incisors",
    "REF": "head reference",
    "NAS": "nasion",
    "LMA": "left mastoid",
    "RMA": "right mastoid",
}


def _text(v: Any) -> str:
    """A MATLAB char array (as loadmat gives it) as a str; empty arrays → ''."""
    a = np.asarray(v)
    if a.size == 0:
        return ""
    if a.dtype.kind in "US":
        return "".join(str(x) for x in a.ravel())
    raise TypeError(f"expected text, got {a.dtype}")


def _number(v: Any) -> float:
    a = np.asarray(v, dtype=np.float64)
    if a.size != 1:
        raise TypeError(f"expected one number, got shape {a.shape}")
    return float(a.ravel()[0])


def _segments(v: Any) -> tuple[Interval, ...]:
    """WORDS/PHONES (LABEL, OFFS [start end] s) as intervals."""
    a = np.asarray(v)
    if a.size == 0 or a.dtype.names is None:
        return ()
    out = []
    for e in a.ravel():
        offs = np.asarray(e["OFFS"], np.float64).ravel()
        out.append(Interval(float(offs[0]), float(offs[-1]), _text(e["LABEL"])))
    return tuple(out)


def _labels(v: Any) -> list[dict[str, Any]]:
    """LABELS (NAME, OFFSET ms, VALUE ms, HOOK) as plain dicts."""
    a = np.asarray(v)
    if a.size == 0 or a.dtype.names is None:
        return []
    out = []
    for e in a.ravel():
        item: dict[str, Any] = {"name": _text(e["NAME"])}
        for key in ("OFFSET", "VALUE"):
            val = np.asarray(e[key] if key in a.dtype.names else [], np.float64).ravel()
            item[key.lower() + "_ms"] = float(val[0]) if len(val) else None
        out.append(item)
    return out


def _layout(names: list[str], stem: str) -> SensorLayout:
    lay = decide_layout(names, name=f"mview:{stem}")
    chans = tuple(replace(c, description=KNOWN_SENSORS.get(c.name.upper(), c.description))
                  for c in lay.channels)  # fmt: skip
    return SensorLayout(lay.name, chans, f"sensors of mview file {stem}")


def _struct(path: Path) -> tuple[str, np.ndarray, str | None]:
    """The mview struct's variable name and elements, and the ``emacap_info`` text."""
    import scipy.io

    try:
        blob = path.read_bytes()
    except OSError as e:
        raise FormatError(f"cannot read: {e.strerror}", path) from None
    check_mat5(path, blob)  # scipy's reader can crash the interpreter on corrupt files
    try:
        mat = scipy.io.loadmat(io.BytesIO(blob))
    except Exception as e:  # noqa: BLE001 - scipy raises anything from IndexError to MatReadError on corrupt files
        raise FormatError(f"not a readable MATLAB file ({type(e).__name__}: {e})", path) from None
    info = _text(mat[INFO_VAR]) if INFO_VAR in mat else None
    for key, val in mat.items():
        if key.startswith("__") or not isinstance(val, np.ndarray) or val.dtype.names is None:
            continue
        if {"NAME", "SRATE", "SIGNAL"} <= set(val.dtype.names):
            return key, val.ravel(), info
    raise FormatError("no mview struct (with NAME, SRATE and SIGNAL fields) in the file", path)


def read_mview(path: PathLike, *, lenient: bool = False) -> Recording:
    """Read a Haskins mview ``.mat`` file.

    Parameters
    ----------
    lenient:
        Keep, with a warning, positions no articulograph produces.

    Returns
    -------
    Recording
        ``frames``: the sensors (all at one rate), positions mm in the file's
        (head-corrected) frame, angles degrees, rms NaN; ``layout`` named from
        the sensors' NAMEs; ``audio`` ``(n, 1)`` float32 if there is an AUDIO
        element; ``info``: text (SENTENCE), words, phones, frame (head unless
        ``emacap_info`` says otherwise); ``metadata``: ``labels``,
        ``mview_source``, ``mview_name``.

    Raises
    ------
    FormatError
        Not a MATLAB file, no mview struct, sensors at different rates or
        lengths, a SIGNAL that is not ``(n, 3..6)``, a rate outside
        1-10 000 Hz, or implausible positions (``docs/formats.md``).
    """
    p = Path(path)
    var, elems, info_text = _struct(p)
    audio: np.ndarray | None = None
    audio_rate: float | None = None
    names: list[str] = []
    signals: list[np.ndarray] = []
    rates: set[float] = set()
    meta: dict[str, Any] = {"format": "mview", "mview_name": var}
    labels: dict[str, Any] = {}
    fields = elems.dtype.names or ()
    carrier = True
    try:
        for e in elems:
            name = _text(e["NAME"])
            sig = np.asarray(e["SIGNAL"], dtype=np.float32)
            if carrier or name.upper() == _AUDIO:
                # The AUDIO element carries the labels; a file without audio, its first element.
                labels = {k: e[k] for k in ("SENTENCE", "WORDS", "PHONES") if k in fields}
                meta["mview_source"] = _text(e["SOURCE"]) if "SOURCE" in fields else ""
                carrier = False
            if name.upper() == _AUDIO:
                # an empty AUDIO has no channel count to reshape by
                audio = sig.reshape(sig.shape[0], -1) if sig.size else np.zeros((0, 1), np.float32)
                audio_rate = _number(e["SRATE"])
                if "LABELS" in fields:
                    meta["labels"] = _labels(e["LABELS"])
                continue
            if sig.ndim != 2 or not 3 <= sig.shape[1] <= 6:
                raise FormatError(f"sensor {name}: SIGNAL shape {sig.shape}, expected (n, 3..6)", p)
            names.append(name)
            signals.append(sig)
            rates.add(_number(e["SRATE"]))
    except (TypeError, ValueError, IndexError, KeyError) as e:
        if isinstance(e, FormatError):
            raise
        raise FormatError(f"malformed mview struct ({type(e).__name__}: {e})", p) from None
    if not signals:
        raise FormatError("mview struct has no sensors", p)
    lengths = {s.shape[0] for s in signals}
    if len(rates) != 1 or len(lengths) != 1:
        raise FormatError(
            f"sensors differ in rate {sorted(rates)} Hz or length {sorted(lengths)} samples", p
        )
    (rate,) = rates
    check_rate(rate, p)
    n = lengths.pop()
    data = np.full((n, len(signals), 7), np.nan, np.float32)
    for i, s in enumerate(signals):
        cols = s.shape[1]
        data[:, i, : min(cols, 5)] = s[:, :5]
        if cols == 6:
            data[:, i, 6] = s[:, 5]
    check_positions(data[:, :, :3], p, lenient, lambda f, c, a: None)  # compressed: no offset
    layout, info = _description(p, names, info_text)
    try:
        info = info.replace(
            text=_text(labels["SENTENCE"]) if "SENTENCE" in labels else info.text,
            words=_segments(labels["WORDS"]) if "WORDS" in labels else info.words,
            phones=_segments(labels["PHONES"]) if "PHONES" in labels else info.phones,
        )
    except (TypeError, ValueError, IndexError) as e:
        raise FormatError(f"malformed SENTENCE, WORDS or PHONES ({e})", p) from None
    return Recording(
        layout=layout,
        frames=FrameBlock.from_pos_array(data, rate_hz=rate),
        rate_hz=rate,
        audio=audio,
        audio_rate_hz=audio_rate,
        metadata=meta,
        source=str(p),
        info=info.with_source(str(p), info.provenance.tool or "Haskins mview .mat"),
    )


def _description(
    path: Path, names: list[str], info_text: str | None
) -> tuple[SensorLayout, RecordingInfo]:
    """The layout and info: emacap's ``emacap_info`` if the file has it and it names
    these sensors, else the names' known roles and the head frame of Haskins data."""
    if info_text is not None:
        lay, info = parse_description({KEY_INFO: info_text}, len(names), path, lambda k: None)
        if lay is not None and lay.names == names:
            return lay, info
        return _layout(names, path.stem), info
    return _layout(names, path.stem), RecordingInfo(frame=CoordinateFrame.HEAD)


def _segments_value(segs: tuple[Interval, ...]) -> Struct:
    """WORDS or PHONES: ``LABEL`` and ``OFFS`` ``[start end]`` s per interval."""
    return Struct(("LABEL", "OFFS"), [
        {"LABEL": Text(s.label), "OFFS": Double(np.array([[s.start_s, s.end_s]]))} for s in segs
    ])  # fmt: skip


def _labels_value(labels: list[dict[str, Any]]) -> Struct:
    """LABELS: ``NAME``, ``OFFSET`` and ``VALUE`` ms (empty when unknown), ``HOOK`` empty."""
    none = Double(np.zeros((0, 0)))
    return Struct(("NAME", "OFFSET", "VALUE", "HOOK"), [
        {"NAME": Text(str(lab["name"])), "HOOK": none,
         **{k.upper(): none if lab.get(f"{k}_ms") is None else Double(float(lab[f"{k}_ms"]))
            for k in ("offset", "value")}}
        for lab in labels
    ])  # fmt: skip


def _var_name(path: Path, recording: Recording) -> str:
    for cand in (path.stem, str(recording.metadata.get("mview_name", ""))):
        if re.fullmatch(r"[A-Za-z][A-Za-z0-9_]{0,62}", cand) and cand != INFO_VAR:
            return cand
    return "data"


def _source_name(path: Path, recording: Recording) -> str:
    """What SOURCE holds: the mview source read, else the source file's name (never
    empty: a widely used Haskins reader indexes it), else this file's own name."""
    read = str(recording.metadata.get("mview_source") or "")
    return read or (Path(recording.source).name if recording.source else "") or path.name


def write_mview(path: PathLike, recording: Recording) -> None:
    """Write a :class:`Recording` as a Haskins mview ``.mat`` file (atomically).

    Each channel becomes an element ``NAME`` = layout name, ``SRATE`` = rate (Hz),
    ``SIGNAL`` = ``(n, 6)`` float32 x, y, z (mm), phi, theta, extra (degrees);
    audio channel 0 (if any) becomes the leading AUDIO element carrying SENTENCE,
    WORDS and PHONES from ``recording.info`` and LABELS from the metadata (without
    audio, the first sensor element carries SENTENCE, WORDS and PHONES). Every
    element's ``SOURCE`` is the source's name (:func:`_source_name`). The
    variable is named after the file (or ``data`` if the stem is not a MATLAB
    identifier); ``emacap_info`` beside it holds the rest of the description
    (module docstring).

    The file is MATLAB v5, uncompressed, written a block at a time from the
    recording's arrays (:func:`~emacap.formats._mat5.write_mat5`): a memory-mapped
    source is never copied whole.
    """
    p = Path(path)
    fb = recording.frames
    info = recording.info
    empty = Double(np.zeros((1, 0)))
    source = Text(_source_name(p, recording))
    described = {"SENTENCE": Text(info.text or ""), "WORDS": _segments_value(info.words),
                 "PHONES": _segments_value(info.phones)}  # fmt: skip
    elems: list[dict[str, MatValue]] = []
    n_audio = 0
    if recording.audio is not None:
        if not recording.audio_rate_hz:
            raise UsageError("recording has audio but no audio_rate_hz")
        audio = np.asarray(recording.audio)
        audio = audio[:, None] if audio.ndim == 1 else audio
        n_audio = audio.shape[1]
        elems.append({"NAME": Text(_AUDIO), "SRATE": Double(float(recording.audio_rate_hz)),
                      "SIGNAL": Single(len(audio), [audio[:, 0]]), "SOURCE": source, **described,
                      "LABELS": _labels_value(list(recording.metadata.get("labels", [])))})  # fmt: skip
    for i, ch in enumerate(recording.layout.channels):
        columns = [fb.positions[:, i, 0], fb.positions[:, i, 1], fb.positions[:, i, 2],
                   fb.angles[:, i, 0], fb.angles[:, i, 1], fb.extra[:, i]]  # fmt: skip
        labels = described if not elems else dict.fromkeys(described, empty)
        elems.append({"NAME": Text(ch.name), "SRATE": Double(float(recording.rate_hz)),
                      "SIGNAL": Single(len(fb), columns), "SOURCE": source, **labels,
                      "LABELS": empty})  # fmt: skip
    labels_text = [info.text or "", *(i.label for i in (*info.words, *info.phones))]
    also = [
        # numpy strips trailing NULs of char arrays
        "NUL characters in the text or labels" if any("\x00" in t for t in labels_text) else "",
        "rms (the fit residual: mview has no column for it)" if np.isfinite(fb.rms).any() else "",
        f"audio channels 2-{n_audio} (mview's AUDIO is mono: channel 1 kept)"
        if n_audio > 1
        else "",
    ]
    warn_lost(p, recording.layout, info, ITEMS, [a for a in also if a])
    info_json = description_fields(recording.layout, info, ascii=True)[KEY_INFO]
    variables = {_var_name(p, recording): Struct(MVIEW_FIELDS, elems), INFO_VAR: Text(info_json)}
    with atomic_output(p) as f:
        write_mat5(f, variables, p)
