"""File formats: AG50x .pos/.amp, WAV, trials, mview .mat, EST tracks, NDI Wave TSV,
BIDS motion (``*_motion.tsv`` and its sidecars), Praat TextGrids (labels) and XDF (read).

:func:`read_recording` and :func:`write_recording` pick the format from the
file's magic bytes and extension; the per-format modules hold the details
(``docs/formats.md``). Every reader fills :attr:`Recording.info
<emacap.model.Recording.info>`; every writer keeps as much of it as its format
can hold and names the rest in one
:class:`~emacap.recording_info.MetadataLossWarning`.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Union

from ..errors import FormatError, UsageError
from ..model import Recording
from ..recording_info import warn_dropped
from ..sensors import mark_silent_unused
from ._describe import DESCRIPTION_KEYS, ImplausibleDataError
from .amp import AmpFile, read_amp, write_amp
from .est import MAGIC as EST_MAGIC
from .est import EstTrack, is_est, read_est, read_est_recording, write_est, write_est_recording
from .mview import read_mview, write_mview
from .pos import (
    KEY_CHANNELS,
    KEY_RATE,
    MAGIC,
    LayoutSpec,
    PosFile,
    PosHeader,
    PosWriter,
    read_pos,
    resolve_layout,
    write_pos,
)
from .textgrid import (
    TEXTGRID_MAGIC,
    ema_start_in_audio_s,
    is_textgrid,
    read_textgrid,
    write_textgrid,
)
from .trial import list_trials, read_trial, trial_pos
from .wav import WavWriter, lossless_subtype, read_wav, write_wav

__all__ = [
    "read_recording",
    "write_recording",
    "detect_format",
    "RECORDING_SUFFIXES",
    "ImplausibleDataError",
    "PosHeader",
    "PosFile",
    "PosWriter",
    "read_pos",
    "write_pos",
    "AmpFile",
    "read_amp",
    "write_amp",
    "read_wav",
    "write_wav",
    "WavWriter",
    "read_trial",
    "list_trials",
    "read_mview",
    "write_mview",
    "read_textgrid",
    "write_textgrid",
    "EstTrack",
    "read_est",
    "write_est",
]

PathLike = Union[str, "os.PathLike[str]"]

#: Extension → format of the files :func:`write_recording` writes.
RECORDING_SUFFIXES = {
    ".pos": "pos", ".mat": "mview", ".est": "est", ".txt": "est", ".tsv": "wave_tsv",
    ".textgrid": "textgrid",
}  # fmt: skip
_MAT_MAGIC = b"MATLAB 5.0 MAT-file"
XDF_MAGIC = b"XDF:"
#: What each format is, for "unknown format" messages.
KNOWN_FORMATS = (
    ".pos (AG500/AG501 positions)", ".amp (AG501 amplitudes)", ".wav (audio)",
    ".mat (Haskins mview)", ".est/.txt (Edinburgh Speech Tools track)",
    ".tsv (NDI Wave export)", "*_motion.tsv (BIDS motion)", ".TextGrid (Praat labels)",
    ".xdf (LabRecorder)", ".h5 (a trial of a session emacap recorded)",
    "a session folder",
)  # fmt: skip


#: The HDF5 signature: a trial file of a session emacap recorded (``trials/NNNN.h5``).
HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"


def detect_format(path: PathLike) -> str:
    """``"pos"``, ``"amp"``, ``"mview"``, ``"est"``, ``"wav"``, ``"wave_tsv"``, ``"bids"``
    (a ``*_motion.tsv``), ``"textgrid"``, ``"xdf"`` or ``"trials"`` (a folder).

    The magic bytes decide; a file without any (AG500 V001 ``.pos``) goes by
    its extension.

    Raises
    ------
    FormatError
        Unknown or unreadable file.
    """
    p = Path(path)
    if p.is_dir():
        return "trials"
    try:
        with open(p, "rb") as f:
            head = f.read(4096)
    except OSError as e:
        raise FormatError(f"cannot read: {e.strerror}", p) from None
    if head.startswith(MAGIC):
        return "amp" if b"Calf_Channel_" in head else "pos"
    if is_est(head):
        return "est"
    if head.startswith(_MAT_MAGIC):
        return "mview"
    if head[:4] in (b"RIFF", b"RF64") and head[8:12] == b"WAVE":
        return "wav"
    if head.startswith(XDF_MAGIC):
        return "xdf"
    if head.startswith(HDF5_MAGIC):
        return "h5"
    if is_textgrid(head):
        return "textgrid"
    suffix = p.suffix.lower()
    if suffix == ".tsv":
        # BIDS motion by its name; else an NDI Wave export: plain text, no magic
        return "bids" if p.name.endswith("_motion.tsv") else "wave_tsv"
    if suffix in (".pos", ".amp", ".wav"):
        return suffix[1:]  # V001 has no magic; a bad .amp/.wav gets its reader's error
    expected = {".est": EST_MAGIC, ".txt": EST_MAGIC, ".mat": _MAT_MAGIC, ".xdf": XDF_MAGIC,
                ".textgrid": TEXTGRID_MAGIC.encode()}  # fmt: skip
    if suffix in expected:
        raise FormatError(
            f"wrong magic {head[:16]!r} for {suffix} (expected {expected[suffix]!r})", p, 0
        )
    what = f"a {suffix} file" if suffix else "a file without a suffix"
    magic = " (no magic bytes of a known format)" if head else " (empty)"
    raise FormatError(
        f"unknown file format: {what}{magic}; known: {', '.join(KNOWN_FORMATS)}", p, 0
    )


def read_recording(
    path: PathLike, *, layout: LayoutSpec = None, lenient: bool = False
) -> Recording:
    """Read any positions file as a :class:`~emacap.model.Recording`.

    ``.pos`` (with its paired ``.wav`` and ``.TextGrid``, see
    :func:`~emacap.formats.trial.read_trial`), mview ``.mat``, EST tracks, NDI
    Wave ``.tsv`` exports and XDF files with a MoCap stream
    (:func:`~emacap.formats.xdf.read_xdf`); a path without suffix names a trial
    (``session/0003``).

    Parameters
    ----------
    layout:
        Overrides the file's sensor names and roles (a ``SensorLayout``, built-in
        name or file, :func:`emacap.sensors.decide_layout`). A channel that is
        silent over the whole file (positions all zero or NaN, rms 0: unplugged)
        is ``unused`` whatever the layout says.
    lenient:
        Read with a warning what a strict reader refuses: a partial last
        ``.pos`` sample (dropped), positions no articulograph produces (kept).

    Returns
    -------
    Recording
        With ``info`` filled from the file (frame, provenance with this file
        first among the sources, labels where the format has them).

    Raises
    ------
    FormatError
        Unknown format, ``.amp``, ``.wav`` or ``.TextGrid`` (no positions), an XDF
        file without a MoCap stream, folders, or a malformed or implausible file.
    UsageError
        ``layout`` does not fit the file (naming ``layout`` and the file).
    """
    p = Path(path)
    if p.suffix == "" and not p.exists() and trial_pos(p) is not None:
        return read_trial(p, layout=layout, lenient=lenient)  # a trial named by its stem
    kind = detect_format(p)
    if kind == "pos":
        return read_trial(p, layout=layout, lenient=lenient)
    if kind == "h5":
        # its reader is the session layer's (emacap.acquisition), above this one
        raise FormatError("a session's trial file (HDF5): emacap.read_recording reads it "
                          "(or emacap.acquisition.read_trial_file)", p)  # fmt: skip
    if kind in ("est", "mview", "wave_tsv", "bids", "xdf"):
        rec = (read_est_recording(p, layout, lenient=lenient) if kind == "est" else
               read_mview(p, lenient=lenient) if kind == "mview" else
               _read_wave_tsv(p, lenient) if kind == "wave_tsv" else
               _read_bids(p, lenient) if kind == "bids" else _read_xdf(p, lenient))
        if layout is not None and kind != "est":  # the EST reader takes the layout itself
            rec.layout = resolve_layout(layout, rec.layout.n_channels, p)
        # An unplugged channel (all zeros, rms 0) is no sensor, whatever the layout says
        # (read_trial does the same for .pos trials).
        rec.layout = mark_silent_unused(rec.layout, rec.frames.positions, rec.frames.rms)
        return rec
    what = {
        "amp": "an AG501 .amp file holds raw amplitudes, not positions (use read_amp)",
        "wav": "a WAV file holds audio, not positions",
        "textgrid": "a TextGrid holds labels, not positions (read it beside its trial's "
                    ".wav, or with read_textgrid)",
        "trials": "a session folder, not one recording (read its trials one by one)",
    }[kind]
    raise FormatError(what, p)


def _read_wave_tsv(path: Path, lenient: bool) -> Recording:
    from .wave_tsv import read_wave_tsv  # imports the protocols layer: only when needed

    return read_wave_tsv(path, lenient=lenient)


def _read_bids(path: Path, lenient: bool) -> Recording:
    from .bids import read_motion

    return read_motion(path, lenient=lenient)


def _read_xdf(path: Path, lenient: bool) -> Recording:
    from .xdf import read_xdf  # pyxdf: only when an XDF file is read

    return read_xdf(path, lenient=lenient)


def _pos_extra_fields(rec: Recording) -> dict[str, str]:
    """A ``.pos`` source's own header lines, less the ones made from the data and info."""
    fields = dict(rec.metadata.get("pos_header", {}))
    made = (KEY_CHANNELS, KEY_RATE, *DESCRIPTION_KEYS)
    return {k: str(v) for k, v in fields.items() if k not in made}


def _pos_version(rec: Recording, extra: dict[str, str]) -> str:
    """The source's V002 when that holds everything, else V003 (which holds all)."""
    if rec.metadata.get("pos_version") in ("V001", "V002") and not extra:
        from ._describe import lost_items

        if not lost_items(rec.layout, rec.info, ()):
            return "V002"
    return "V003"


def write_recording(
    path: PathLike,
    recording: Recording,
    *,
    version: str | None = None,
    est_binary: bool = False,
    wrap: Callable[[Iterable[int], int], Iterable[int]] | None = None,
) -> list[Path]:
    """Write a :class:`~emacap.model.Recording` in the format its extension names.

    Parameters
    ----------
    path:
        ``.pos`` (plus a same-stem ``.wav`` when the recording has audio),
        ``.mat`` (mview), ``.est``/``.txt`` (EST track), ``.tsv`` (NDI Wave),
        ``*_motion.tsv`` (BIDS motion, named with its entities: the sidecars, the
        ``_emacap.json`` description and the ``_audio.wav`` go beside it) or
        ``.TextGrid`` (the labels alone: prompt, words, phones, spanning the audio
        when there is audio, else the EMA).
    version:
        ``.pos`` only: ``V001``, ``V002`` or ``V003``. Default V003, which holds
        the layout and ``info``; V002 when the source was a V001/V002 ``.pos``
        and V002 loses nothing. Header lines of a ``.pos`` source are kept in V003.
    est_binary:
        EST only: write binary float32 instead of ascii.
    wrap:
        EST ascii only (the one slow writer): wraps its loop over blocks, see
        :func:`~emacap.formats.est.write_est`.

    Returns
    -------
    list[Path]
        The files written.

    Warns
    -----
    MetadataLossWarning
        Once, naming what of ``recording.layout`` and ``recording.info`` the
        target format cannot hold.
    """
    p = Path(path)
    kind = RECORDING_SUFFIXES.get(p.suffix.lower())
    if kind is None:
        raise UsageError(
            f"path: cannot write {p.suffix or 'files without a suffix'!r} "
            f"(known: {' '.join(RECORDING_SUFFIXES)})"
        )
    if p.is_dir():
        raise UsageError(f"path: {p} is a directory, not a file to write")
    if version is not None and kind != "pos":
        raise UsageError("version: applies to .pos output only")
    if est_binary and kind != "est":
        raise UsageError("est_binary: applies to .est/.txt output only")
    if kind == "mview":
        write_mview(p, recording)
        return [p]
    if kind == "est":
        write_est_recording(p, recording, binary=est_binary, wrap=wrap)
        warn_dropped(str(p), ["audio"] if recording.audio is not None else [])
        return [p]
    if kind == "textgrid":
        _write_labels(p, recording)
        return [p]
    if kind == "wave_tsv" and p.name.endswith("_motion.tsv"):
        from .bids import write_motion

        return write_motion(p, recording)
    if kind == "wave_tsv":
        from .wave_tsv import write_wave_tsv

        write_wave_tsv(p, recording)
        return [p]
    extra = _pos_extra_fields(recording)
    ver = version or _pos_version(recording, extra)
    write_pos(p, recording.frames, recording.rate_hz, version=ver, extra_fields=extra,
              layout=recording.layout, info=recording.info)  # fmt: skip
    written = [p]
    if recording.audio is not None and recording.audio_rate_hz:
        wav = p.with_suffix(".wav")
        write_wav(wav, recording.audio, recording.audio_rate_hz, lossless_subtype(recording.audio))
        written.append(wav)
    return written


def _write_labels(path: Path, rec: Recording) -> None:
    """The TextGrid of a recording: its labels over its audio's span (else the EMA's)."""
    has_audio = rec.audio is not None and bool(rec.audio_rate_hz) and len(rec.audio) > 0
    duration = len(rec.audio) / rec.audio_rate_hz if has_audio and rec.audio is not None \
        and rec.audio_rate_hz else rec.duration_s
    if not duration > 0:
        raise UsageError(f"recording: {rec.source or 'the input'} is empty; a TextGrid needs a span")
    info = rec.info
    warn_dropped(str(path), [
        "positions", "sensor layout", "audio" if has_audio else "",
        "coordinate frame" if info.frame.head_corrected else "",
        "provenance" if info.provenance.sources or info.provenance.steps else "",
        "sync record" if info.sync else "", "calibration record" if info.calibration else "",
    ])  # fmt: skip
    # on the audio's axis, where Praat shows it: the first EMA sample at its sync time
    first = int(rec.frames.seq[0]) if has_audio and len(rec.frames) else None
    write_textgrid(path, info, duration, offset_s=ema_start_in_audio_s(info, first))
