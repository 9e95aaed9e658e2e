"""Haskins ``mview`` MATLAB files (``.mat``), as read by Mark Tiede's mview.

One struct array (named after the utterance) with fields ``NAME``, ``SRATE``,
``SIGNAL``, ``SOURCE``, ``SENTENCE``, ``WORDS``, ``PHONES`` and ``LABELS``.
Element 0 is usually ``AUDIO`` (``SIGNAL`` ``(n, 1)``); every other element is
a sensor whose ``SIGNAL`` is ``(n, 3..6)``: x, y, z in mm, then up to three
orientation angles in degrees. The Haskins IEEE data is already head-corrected
(``metadata['frame'] = 'head'``).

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
from pathlib import Path
from typing import Any, Union

import numpy as np

from ..errors import FormatError, UsageError
from ..model import Channel, ChannelRole, FrameBlock, Recording, SensorLayout
from ._io import atomic_output
from ._mat5 import check_mat5

__all__ = ["read_mview", "write_mview", "MVIEW_FIELDS"]

PathLike = Union[str, "os.PathLike[str]"]
MVIEW_FIELDS = ("NAME", "SRATE", "SIGNAL", "SOURCE", "SENTENCE", "WORDS", "PHONES", "LABELS")
_AUDIO = "AUDIO"
#: Sensor names used in Haskins/mview data and what they are glued to.
KNOWN_SENSORS: dict[str, tuple[ChannelRole, str]] = {
    "TR": (ChannelRole.ARTICULATOR, "tongue rear (dorsum)"),
    "TD": (ChannelRole.ARTICULATOR, "tongue dorsum"),
    "TB": (ChannelRole.ARTICULATOR, "tongue body"),
    "TM": (ChannelRole.ARTICULATOR, "tongue middle"),
    "TT": (ChannelRole.ARTICULATOR, "tongue tip"),
    "UL": (ChannelRole.ARTICULATOR, "upper lip"),
    "LL": (ChannelRole.ARTICULATOR, "lower lip"),
    "ML": (ChannelRole.ARTICULATOR, "mouth corner, left"),
    "LC": (ChannelRole.ARTICULATOR, "lip corner"),
    "JAW": (ChannelRole.ARTICULATOR, "jaw, lower medial incisors"),
    "JAWL": (ChannelRole.ARTICULATOR, "jaw, left lower canine"),
    "LI": (ChannelRole.ARTICULATOR, "lower incisors"),
    "UI": (ChannelRole.REFERENCE, "upper incisors"),
    "REF": (ChannelRole.REFERENCE, "head reference"),
    "NAS": (ChannelRole.REFERENCE, "nasion"),
    "LMA": (ChannelRole.REFERENCE, "left mastoid"),
    "RMA": (ChannelRole.REFERENCE, "right mastoid"),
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


def _segments(v: Any, label: str, span: str) -> list[dict[str, Any]]:
    """WORDS/PHONES (LABEL, OFFS [start end] s) as ``[{'label', 'start_s', 'end_s'}]``."""
    a = np.asarray(v)
    if a.size == 0 or a.dtype.names is None:
        return []
    out = []
    for e in a.ravel():
        offs = np.asarray(e[span], np.float64).ravel()
        out.append({"label": _text(e[label]), "start_s": float(offs[0]), "end_s": float(offs[-1])})
    return out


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
    chans = []
    for n in names:
        role, desc = KNOWN_SENSORS.get(n.upper(), (ChannelRole.ARTICULATOR, ""))
        chans.append(Channel(n, role, desc))
    return SensorLayout(f"mview:{stem}", tuple(chans), f"sensors of mview file {stem}")


def _struct(path: Path) -> tuple[str, np.ndarray]:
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
    for key, val in mat.items():
        if key.startswith("__") or not isinstance(val, np.ndarray) or val.dtype.names is None:
            continue
        if {"NAME", "SRATE", "SIGNAL"} <= set(val.dtype.names):
            return key, val.ravel()
    raise FormatError("no mview struct (with NAME, SRATE and SIGNAL fields) in the file", path)


def read_mview(path: PathLike) -> Recording:
    """Read a Haskins mview ``.mat`` file.

    Returns
    -------
    Recording
        ``frames``: the sensors (all at one rate), positions mm in the file's
        (head-corrected) frame, angles degrees, rms NaN; ``layout`` named from
        the sensors' NAMEs; ``audio`` ``(n, 1)`` float32 if there is an AUDIO
        element; ``metadata``: ``sentence``, ``words``, ``phones``, ``labels``,
        ``mview_source``, ``mview_name``.

    Raises
    ------
    FormatError
        Not a MATLAB file, no mview struct, sensors at different rates or
        lengths, or a SIGNAL that is not ``(n, 3..6)``.
    """
    p = Path(path)
    var, elems = _struct(p)
    audio: np.ndarray | None = None
    audio_rate: float | None = None
    names: list[str] = []
    signals: list[np.ndarray] = []
    rates: set[float] = set()
    meta: dict[str, Any] = {"format": "mview", "mview_name": var, "frame": "head"}
    fields = elems.dtype.names or ()
    try:
        for e in elems:
            name = _text(e["NAME"])
            sig = np.asarray(e["SIGNAL"], dtype=np.float32)
            if name.upper() == _AUDIO:
                audio = sig.reshape(sig.shape[0], -1)
                audio_rate = _number(e["SRATE"])
                meta["sentence"] = _text(e["SENTENCE"]) if "SENTENCE" in fields else ""
                meta["mview_source"] = _text(e["SOURCE"]) if "SOURCE" in fields else ""
                for key in ("WORDS", "PHONES"):
                    if key in fields:
                        meta[key.lower()] = _segments(e[key], "LABEL", "OFFS")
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
    if not rate > 0:
        raise FormatError(f"SRATE {rate} is not a positive rate", p)
    n = lengths.pop()
    data = np.full((n, len(signals), 7), np.nan, np.float32)
    for i, s in enumerate(signals):
        cols = s.shape[1]
        data[:, i, : min(cols, 5)] = s[:, :5]
        if cols == 6:
            data[:, i, 6] = s[:, 5]
    return Recording(
        layout=_layout(names, p.stem),
        frames=FrameBlock.from_pos_array(data, rate_hz=rate),
        rate_hz=rate,
        audio=audio,
        audio_rate_hz=audio_rate,
        metadata=meta,
        source=str(p),
    )


def _segment_array(segs: list[dict[str, Any]]) -> np.ndarray:
    out = np.empty((1, len(segs)), dtype=[("LABEL", "O"), ("OFFS", "O")])
    for i, s in enumerate(segs):
        out[0, i] = (str(s["label"]), np.array([[s["start_s"], s["end_s"]]], np.float64))
    return out


def _label_array(labels: list[dict[str, Any]]) -> np.ndarray:
    dt = [("NAME", "O"), ("OFFSET", "O"), ("VALUE", "O"), ("HOOK", "O")]
    out = np.empty((1, len(labels)), dtype=dt)
    for i, lab in enumerate(labels):
        vals = [
            np.zeros((0, 0)) if lab.get(k) is None else float(lab[k])
            for k in ("offset_ms", "value_ms")
        ]
        out[0, i] = (str(lab["name"]), *vals, np.zeros((0, 0)))
    return out


def _var_name(path: Path, recording: Recording) -> str:
    for cand in (path.stem, str(recording.metadata.get("mview_name", ""))):
        if re.fullmatch(r"[A-Za-z][A-Za-z0-9_]{0,62}", cand):
            return cand
    return "data"


def write_mview(path: PathLike, recording: Recording) -> None:
    """Write a :class:`Recording` as a Haskins mview ``.mat`` file (atomically).

    Each channel becomes an element ``NAME`` = layout name, ``SRATE`` = rate,
    ``SIGNAL`` = ``(n, 6)`` float32 x, y, z, phi, theta, extra; audio channel 0
    (if any) becomes the leading AUDIO element carrying SENTENCE, WORDS,
    PHONES and LABELS from the metadata. The variable is named after the file
    (or ``data`` if the stem is not a MATLAB identifier).
    """
    import scipy.io

    p = Path(path)
    fb = recording.frames
    meta = recording.metadata
    empty = np.zeros((1, 0))
    elems: list[tuple[Any, ...]] = []
    if recording.audio is not None:
        if not recording.audio_rate_hz:
            raise UsageError("recording has audio but no audio_rate_hz")
        elems.append(
            (
                _AUDIO,
                float(recording.audio_rate_hz),
                np.asarray(recording.audio, np.float32)[:, :1],
                str(meta.get("mview_source", "")),
                str(meta.get("sentence", "")),
                _segment_array(list(meta.get("words", []))),
                _segment_array(list(meta.get("phones", []))),
                _label_array(list(meta.get("labels", []))),
            )
        )
    for i, ch in enumerate(recording.layout.channels):
        sig = np.concatenate(
            [fb.positions[:, i], fb.angles[:, i], fb.extra[:, i, None]], axis=1
        ).astype(np.float32)
        elems.append((ch.name, float(recording.rate_hz), sig, empty, empty, empty, empty, empty))
    arr = np.empty((1, len(elems)), dtype=[(f, "O") for f in MVIEW_FIELDS])
    for i, e in enumerate(elems):
        arr[0, i] = e
    with atomic_output(p) as f:
        scipy.io.savemat(f, {_var_name(p, recording): arr}, do_compression=True)
