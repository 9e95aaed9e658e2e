"""File formats: AG50x .pos/.amp, WAV, trials, mview .mat, EST tracks.

:func:`read_recording` and :func:`write_recording` pick the format from the
file's magic bytes and extension; the per-format modules hold the details
(``docs/formats.md``).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Union

from ..errors import FormatError, UsageError
from ..model import Recording
from .amp import AmpFile, read_amp, write_amp
from .est import MAGIC as EST_MAGIC
from .est import EstTrack, is_est, read_est, read_est_recording, recording_to_track, write_est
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
from .trial import list_trials, read_trial
from .wav import WavWriter, read_wav, write_wav

__all__ = [
    "read_recording",
    "write_recording",
    "detect_format",
    "RECORDING_SUFFIXES",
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
    "EstTrack",
    "read_est",
    "write_est",
]

PathLike = Union[str, "os.PathLike[str]"]

#: Extension → format of the files :func:`write_recording` writes.
RECORDING_SUFFIXES = {".pos": "pos", ".mat": "mview", ".est": "est", ".txt": "est"}
_MAT_MAGIC = b"MATLAB 5.0 MAT-file"


def detect_format(path: PathLike) -> str:
    """``"pos"``, ``"amp"``, ``"mview"``, ``"est"``, ``"wav"``, ``"wave_tsv"`` or ``"trials"`` (a folder).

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
    suffix = p.suffix.lower()
    if suffix == ".tsv":
        return "wave_tsv"  # NDI Wave export: plain text, no magic
    if suffix in (".pos", ".amp", ".wav"):
        return suffix[1:]  # V001 has no magic; a bad .amp/.wav gets its reader's error
    expected = {".est": EST_MAGIC, ".txt": EST_MAGIC, ".mat": _MAT_MAGIC}
    if suffix in expected:
        raise FormatError(
            f"wrong magic {head[:16]!r} for {suffix} (expected {expected[suffix]!r})", p, 0
        )
    raise FormatError(
        f"unknown file format (suffix {suffix or 'none'!r}; known: .pos .amp .wav .mat .est .txt .tsv)",
        p,
        0,
    )


def read_recording(
    path: PathLike, *, layout: LayoutSpec = None, lenient: bool = False
) -> Recording:
    """Read any positions file as a :class:`~emacap.model.Recording`.

    ``.pos`` (with its paired ``.wav``, see :func:`~emacap.formats.trial.read_trial`),
    mview ``.mat``, EST tracks and NDI Wave ``.tsv`` exports; a path without
    suffix names a trial (``session/0003``). ``layout`` overrides the file's sensor names
    (it must have the same channel count); ``lenient`` applies to ``.pos``.

    Raises
    ------
    FormatError
        Unknown format, ``.amp`` or ``.wav`` (no positions), folders, or a
        malformed file.
    """
    p = Path(path)
    if p.suffix == "" and not p.exists() and p.with_name(p.name + ".pos").is_file():
        return read_trial(p, layout=layout, lenient=lenient)  # a trial named by its stem
    kind = detect_format(p)
    if kind == "pos":
        return read_trial(p, layout=layout, lenient=lenient)
    if kind == "est":
        return read_est_recording(p, layout)
    if kind in ("mview", "wave_tsv"):
        rec = read_mview(p) if kind == "mview" else _read_wave_tsv(p)
        if layout is not None:
            rec.layout = resolve_layout(layout, rec.layout.n_channels)
        return rec
    what = {
        "amp": "an AG501 .amp file holds raw amplitudes, not positions (use read_amp)",
        "wav": "a WAV file holds audio, not positions",
        "trials": "a session folder, not one recording (read its trials one by one)",
    }[kind]
    raise FormatError(what, p)


def _read_wave_tsv(path: Path) -> Recording:
    from .wave_tsv import read_wave_tsv  # imports the devices layer: only when needed

    return read_wave_tsv(path)


def _pos_extra_fields(rec: Recording) -> dict[str, str]:
    fields = dict(rec.metadata.get("pos_header", {}))
    return {k: str(v) for k, v in fields.items() if k not in (KEY_CHANNELS, KEY_RATE)}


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
        ``.mat`` (mview) or ``.est``/``.txt`` (EST track).
    version:
        ``.pos`` only: ``V001``, ``V002`` or ``V003``; default the source's
        V002/V003, else V002. Header lines of a ``.pos`` source are kept.
    est_binary:
        EST only: write binary float32 instead of ascii.
    wrap:
        EST ascii only (the one slow writer): wraps its loop over blocks, see
        :func:`~emacap.formats.est.write_est`.

    Returns
    -------
    list[Path]
        The files written.
    """
    p = Path(path)
    kind = RECORDING_SUFFIXES.get(p.suffix.lower())
    if kind is None:
        raise UsageError(
            f"OUT: cannot write {p.suffix or 'files without a suffix'!r} "
            f"(known: {' '.join(RECORDING_SUFFIXES)})"
        )
    if version is not None and kind != "pos":
        raise UsageError("--version applies to .pos output only")
    if est_binary and kind != "est":
        raise UsageError("--est-binary applies to .est/.txt output only")
    if kind == "mview":
        write_mview(p, recording)
        return [p]
    if kind == "est":
        write_est(p, recording_to_track(recording), binary=est_binary, wrap=wrap)
        return [p]
    src_version = recording.metadata.get("pos_version")
    ver = version or (src_version if src_version in ("V002", "V003") else "V002")
    extra = _pos_extra_fields(recording) if ver != "V001" else {}
    write_pos(p, recording.frames, recording.rate_hz, version=ver, extra_fields=extra)
    written = [p]
    if recording.audio is not None and recording.audio_rate_hz:
        wav = p.with_suffix(".wav")
        write_wav(wav, recording.audio, recording.audio_rate_hz)
        written.append(wav)
    return written
