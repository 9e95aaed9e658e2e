"""AG501 trials: ``NNNN.pos`` with its ``NNNN.wav``.

A session folder holds one ``.pos`` per trial and, when audio was recorded, a
``.wav`` of the same stem: either beside it (``0001.pos``, ``0001.wav``) or in
the AG501 software's sibling folders (``pos/0001.pos``, ``wav/0001.wav``).
A session that ``emacap record`` or ``emacap simulate`` wrote keeps them in
``trials/`` (``trials/0001.pos`` beside ``trials/0001.wav``), and a trial is
named by its stem in the session folder, ``session/0001``.
A ``layout.toml`` or ``layout.json`` in the session folder (or in the parent of
``pos/``) names the sensors of files whose header does not say their roles;
without either the channels are ``Ch1 … ChN``. A Praat TextGrid of the same
stem beside the ``.wav`` (``0001.TextGrid``) gives the trial's labels.
"""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path
from typing import Union

from ..errors import FormatError, UsageError
from ..model import Recording, SensorLayout
from ..sensors import mark_silent_unused
from ._describe import KEY_ROLES
from .pos import LayoutSpec, read_pos
from .textgrid import apply_textgrid, ema_start_in_audio_s, textgrid_for
from .wav import read_wav, wav_info

__all__ = ["read_trial", "list_trials", "find_wav", "find_session_layout", "trial_pos"]

PathLike = Union[str, "os.PathLike[str]"]
LAYOUT_FILES = ("layout.toml", "layout.json")


def _trial_order(p: Path) -> tuple[int, str]:
    m = re.fullmatch(r"\d+", p.stem)
    return (int(p.stem) if m else -1, p.name)


#: Where a session folder keeps its ``.pos`` trials, besides the folder itself:
#: the AG501 software's ``pos/``, a recorded session's ``trials/``.
TRIAL_FOLDERS = ("pos", "trials")


def _pos_folder(folder: Path) -> Path:
    if any(folder.glob("*.pos")):
        return folder
    return next((folder / s for s in TRIAL_FOLDERS if any((folder / s).glob("*.pos"))), folder)


def trial_pos(path: PathLike) -> Path | None:
    """The ``.pos`` a trial stem names (``session/0003``), or None.

    ``session/0003.pos`` if it is there, else ``session/pos/0003.pos`` or
    ``session/trials/0003.pos``.
    """
    p = Path(path)
    candidates = [p.with_name(p.name + ".pos"), *(p.parent / s / (p.name + ".pos") for s in TRIAL_FOLDERS)]
    return next((c for c in candidates if c.is_file()), None)


def list_trials(folder: PathLike) -> list[Path]:
    """The ``.pos`` files of a session folder (or of its ``pos/`` or ``trials/``), numerically ordered.

    Raises
    ------
    FormatError
        ``folder`` is not a directory.
    """
    f = Path(folder)
    if not f.is_dir():
        raise FormatError("not a session folder", f)
    return sorted(_pos_folder(f).glob("*.pos"), key=_trial_order)


def find_wav(pos_path: PathLike) -> Path | None:
    """The ``.wav`` belonging to a ``.pos``: same stem beside it, or in ``../wav/``."""
    p = Path(pos_path)
    candidates = [p.with_suffix(".wav"), p.parent.parent / "wav" / f"{p.stem}.wav"]
    return next((c for c in candidates if c.is_file()), None)


def find_session_layout(pos_path: PathLike) -> SensorLayout | None:
    """The layout file of the session a ``.pos`` belongs to, if there is one."""
    p = Path(pos_path)
    for folder in (p.parent, p.parent.parent):
        for name in LAYOUT_FILES:
            if (folder / name).is_file():
                return SensorLayout.load(folder / name)
    return None


def read_trial(
    path: PathLike, *, layout: LayoutSpec = None, lenient: bool = False, load_audio: bool = True
) -> Recording:
    """Read one trial: its ``.pos`` as frames and, if present, its ``.wav`` as audio.

    Parameters
    ----------
    path:
        The ``.pos`` file, or the trial's path without suffix (``session/0003``,
        found by :func:`trial_pos`).
    layout:
        Sensor layout (object, built-in name or file); default: the layout the
        header describes with its roles (``ChannelRoles``), else the session's
        ``layout.toml``/``layout.json``, else the header's ``ChannelNames``,
        else ``Ch1 … ChN``.
    lenient:
        Passed to :func:`~emacap.formats.pos.read_pos`.
    load_audio:
        False: only find the ``.wav`` (``metadata['audio_path']``), for callers
        that read it block by block.

    Returns
    -------
    Recording
        ``frames`` from the ``.pos`` (memory-mapped); ``audio`` ``(n, channels)``
        float32 at ``audio_rate_hz`` or None; ``metadata['audio_path']``. A
        ``.wav`` that cannot be read (an empty file left by a crash) is a
        warning, not an error: the positions are still good. A same-stem
        ``.TextGrid`` beside the ``.wav`` (or the ``.pos``) sets ``info.text``,
        ``words`` and ``phones`` from its tiers
        (:func:`~emacap.formats.textgrid.apply_textgrid`), with a
        ``TextGridDurationWarning`` when its span and the audio's differ by more
        than one EMA frame.
    """
    p = Path(path)
    if p.suffix.lower() != ".pos":
        p = (trial_pos(p) or p.with_name(p.name + ".pos")) if p.suffix == "" else p.with_suffix(".pos")
    pos = read_pos(p, lenient=lenient)
    lay = layout
    if lay is None and KEY_ROLES not in pos.header.fields:
        lay = find_session_layout(p)
        try:
            lay = None if lay is None else lay.fit(pos.n_channels, p)
        except UsageError:
            # Not the user's --layout: a derived file (a subset of channels, say)
            # in the session folder. Name the mismatch, use the file's own names.
            warnings.warn(
                f"{p}: session layout {lay.name!r} has {lay.n_channels} channels, "  # type: ignore[union-attr]
                f"the file {pos.n_channels}; using the file's channel names",
                stacklevel=2,
            )
            lay = None
    rec = pos.to_recording(lay)
    rec.layout = mark_silent_unused(rec.layout, rec.frames.positions, rec.frames.rms)
    wav = find_wav(p)
    if wav is not None and load_audio:
        try:
            rec.audio, rec.audio_rate_hz = read_wav(wav)
        except FormatError as e:
            warnings.warn(f"{e}; reading {p.name} without audio", stacklevel=2)
            wav = None
    if wav is not None:
        rec.metadata["audio_path"] = str(wav)
    tg = (textgrid_for(wav) if wav is not None else None) or textgrid_for(p)
    if tg is not None:
        audio_s = len(rec.audio) / rec.audio_rate_hz if rec.audio is not None and rec.audio_rate_hz else None
        if audio_s is None and wav is not None:  # load_audio=False: the header has the length
            n, _, wav_rate, _ = wav_info(wav)
            audio_s = n / wav_rate
        first = int(rec.frames.seq[0]) if len(rec.frames) else None
        rec.info = apply_textgrid(rec.info, tg, audio_duration_s=audio_s,
                                  frame_period_s=1.0 / rec.rate_hz if rec.rate_hz else None,
                                  offset_s=ema_start_in_audio_s(rec.info, first))  # fmt: skip
    rec.metadata["trial"] = p.stem
    return rec
