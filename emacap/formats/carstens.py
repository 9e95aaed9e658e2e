"""A folder as Carstens' own AG501 recorder writes it: ``NNNN.pos`` + ``NNNN.wav``, no ``session.json``.

:func:`carstens_folder` lists its trials from their headers alone (no samples
read): the ``.pos`` version, frame count and rate, and the ``.wav``'s length,
channels and rate. It is the one listing of such a folder: ``emacap info``,
``view``, ``sync check`` and ``export`` all take their trials from it (the
trials themselves are read by :func:`~emacap.formats.trial.read_trial`, which
also finds the ``.wav`` in a sibling ``wav/`` folder).

The AG501 records its audio itself, sample-locked to the sweeps (mono 48 kHz,
192 samples per frame from frame 0, a few trailing samples): what that means for
the sync is :mod:`emacap.sync.device`'s; this module only reads the facts.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Union

from ..errors import FormatError
from .pos import POS_VALUES, probe, read_pos_header
from .trial import find_wav, list_trials
from .wav import wav_info

__all__ = ["FolderTrial", "carstens_folder", "is_carstens_folder", "MANIFEST"]

PathLike = Union[str, "os.PathLike[str]"]
#: What makes a folder an emacap session instead (``emacap record``/``simulate``).
MANIFEST = "session.json"


@dataclass(frozen=True)
class FolderTrial:
    """One trial of a Carstens folder, from its headers.

    ``error`` says why a file could not be read (then the figures it would have
    given are None); a ``.wav`` that is missing is ``wav=None``, not an error.
    """

    stem: str
    pos: Path
    wav: Path | None
    pos_version: str | None = None
    n_channels: int | None = None
    rate_hz: float | None = None
    n_frames: int | None = None
    audio_samples: int | None = None
    audio_channels: int | None = None
    audio_rate_hz: float | None = None
    #: The audio channel the header says holds sync pulses (emacap's own files), else None.
    sync_channel: int | None = None
    error: str | None = None


def is_carstens_folder(folder: PathLike) -> bool:
    """A folder with ``.pos`` trials (flat or in ``pos/``) and no ``session.json``."""
    f = Path(folder)
    return f.is_dir() and not (f / MANIFEST).is_file() and bool(list_trials(f))


def _trial(pos: Path) -> FolderTrial:
    wav = find_wav(pos)
    try:
        head, size = probe(pos)
        h, _, info = read_pos_header(pos, head, size)
        n_frames = (size - h.header_size) // (h.n_channels * POS_VALUES * 4)
    except FormatError as e:
        return FolderTrial(pos.stem, pos, wav, error=str(e))
    t = FolderTrial(pos.stem, pos, wav, h.version, h.n_channels, h.rate_hz, int(n_frames),
                    sync_channel=info.sync_channel)
    if wav is None:
        return t
    try:
        n, channels, rate, _ = wav_info(wav)
    except FormatError as e:
        return FolderTrial(**{**t.__dict__, "error": str(e)})
    return FolderTrial(**{**t.__dict__, "audio_samples": int(n), "audio_channels": int(channels),
                          "audio_rate_hz": float(rate)})  # fmt: skip


def carstens_folder(folder: PathLike) -> list[FolderTrial]:
    """The trials of a Carstens folder, numerically ordered (see the module docstring).

    Raises
    ------
    FormatError
        ``folder`` is not a directory, holds no ``.pos`` trials, or is an emacap
        session (``session.json``: read it as one).
    """
    f = Path(folder)
    if (f / MANIFEST).is_file():
        raise FormatError(f"an emacap session ({MANIFEST}), not a Carstens folder", f)
    found = list_trials(f)
    if not found:
        raise FormatError("no trials (NNNN.pos files) in this folder", f)
    return [_trial(p) for p in found]
