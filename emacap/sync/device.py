"""Device-locked audio: the ``.wav`` an AG501 records itself, sample-locked to its sweeps.

Carstens' recorder writes each trial's audio beside its ``.pos``: 48 kHz mono,
192 samples per 250 Hz frame from frame 0, and a few samples more (a real
trial: 896 frames, 172,038 samples = 896 × 192 + 6). There are no pulses to fit
and no host time: the map is :meth:`~emacap.clock_model.ClockModel.device_locked`
(frame ``k`` at sample ``k · 192``), exact by construction.

The rule (:func:`is_device_recorded`): the audio counts as device-locked when it
is **mono**, beside an **AG501 .pos** (``AG50xDATA_V002``/``V003``, not the AG500's
header-less V001) whose description names **no sync channel** (emacap's own
recordings say which channel holds the pulses). Then :func:`device_sync` gives
the map and reports, as figures, the audio's length, its trailing samples and
how far its length is from ``frames × ratio``; and as QA flags what is not the
device's own audio:

``audio-rate``
    not 48 kHz, or not a whole number of samples per frame: the device did not
    record it, so no lock can be assumed (the map is still the nominal line, so
    a caller can show it, but an export skips the trial);
``audio-too-short``
    covers fewer than :data:`MIN_COVERAGE` (90 %) of the frames (an export skips
    the trial);
``audio-length-mismatch``
    more than :data:`LENGTH_TOLERANCE_FRAMES` (2) frames longer or shorter than
    ``frames × ratio``, yet not too short (an export trims it, with a note).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from ..clock_model import ClockModel
from ..formats.carstens import FolderTrial
from ..model import Recording
from .quality import SegmentQuality, SyncQuality, audio_coverage
from .result import SyncResult

__all__ = [
    "AUDIO_RATE_HZ",
    "LENGTH_TOLERANCE_FRAMES",
    "MIN_COVERAGE",
    "SKIP_FLAGS",
    "is_device_recorded",
    "recording_is_device_recorded",
    "device_sync",
    "device_reason",
    "folder_trial_sync",
    "skip_reason",
]

#: The rate of the audio an AG501 records, Hz.
AUDIO_RATE_HZ = 48000.0
#: A device ``.wav`` whose length is within this many frames of ``frames × ratio``
#: is as the device writes it (trailing samples are a figure, not a flag).
LENGTH_TOLERANCE_FRAMES = 2.0
#: Below this share of the frames covered, the audio is flagged ``audio-too-short``.
MIN_COVERAGE = 0.9
#: Flags that make device-locked audio unusable for an export.
SKIP_FLAGS = ("audio-rate", "audio-too-short")
#: ``.pos`` versions the AG501 writes (V001 is the AG500's, whose audio was not its own).
AG501_VERSIONS = ("V002", "V003")


def is_device_recorded(
    pos_version: str | None, audio_channels: int, sync_channel: int | None
) -> bool:
    """True if the audio is device-locked by the rule of the module docstring."""
    return pos_version in AG501_VERSIONS and audio_channels == 1 and sync_channel is None


def recording_is_device_recorded(rec: Recording, audio_channels: int | None = None) -> bool:
    """:func:`is_device_recorded` for a recording read from a ``.pos`` (its
    ``metadata['pos_version']``); ``audio_channels`` default: its attached audio's."""
    if audio_channels is None:
        if rec.audio is None:
            return False
        audio_channels = 1 if rec.audio.ndim == 1 else int(rec.audio.shape[1])
    version = rec.metadata.get("pos_version") if isinstance(rec.metadata, Mapping) else None
    return is_device_recorded(version, audio_channels, rec.info.sync_channel)


def device_reason(frame_rate_hz: float, audio_rate_hz: float) -> str:
    """Why the device method was chosen, in one line."""
    ratio = audio_rate_hz / frame_rate_hz
    per = f"{int(ratio)}" if float(ratio).is_integer() else f"{ratio:g}"
    return f"mono audio beside an AG501 .pos: device-locked, {per} samples per frame"


def device_sync(
    n_frames: int,
    frame_rate_hz: float,
    audio_rate_hz: float,
    audio_samples: int,
    *,
    seq_start: int = 0,
) -> SyncResult:
    """The device-locked map of ``n_frames`` frames and ``audio_samples`` samples of
    device audio, with its figures and flags (see the module docstring)."""
    model = ClockModel.device_locked(frame_rate_hz, audio_rate_hz, seq_start)
    ratio = model.nominal_ratio
    expected = n_frames * ratio
    mismatch = audio_samples - expected
    flags = ["sync: device"]
    notes = [device_reason(frame_rate_hz, audio_rate_hz)]
    if audio_rate_hz != AUDIO_RATE_HZ or not float(ratio).is_integer():
        flags.append("audio-rate")
        notes.append(f"the audio is at {audio_rate_hz:g} Hz, {ratio:g} samples per frame: an "
                     f"AG501 records {AUDIO_RATE_HZ:g} Hz, a whole number of samples per "
                     "frame; this is not its own audio, so no lock can be assumed")  # fmt: skip
    covered = audio_samples / expected if expected > 0 else 0.0
    if covered < MIN_COVERAGE:
        flags.append("audio-too-short")
        notes.append(f"the audio covers {audio_samples / ratio:.1f} of {n_frames} frames "
                     f"({100 * covered:.1f} %, less than {100 * MIN_COVERAGE:g} %)")  # fmt: skip
    elif abs(mismatch) > LENGTH_TOLERANCE_FRAMES * ratio:
        flags.append("audio-length-mismatch")
        notes.append(f"the audio is {mismatch / ratio:+.1f} frames off {n_frames} frames × "
                     f"{ratio:g} samples")  # fmt: skip
    whole = float(mismatch).is_integer()
    quality = SyncQuality(
        method="device", offset_s=0.0, drift_ppm=0.0, residual_rms_us=None,
        residual_max_us=None, expected_rms_us=0.0, expected_max_us=0.0, pulses_found=0,
        pulses_expected=0, pulses_used=0, pulses_rejected=0,
        audio_samples=int(audio_samples),
        trailing_samples=max(int(mismatch), 0) if whole else None,
        length_mismatch_samples=int(mismatch) if whole else None,
        length_mismatch_frames=float(mismatch / ratio),
        flags=flags, notes=notes,
        segments=[SegmentQuality(seq_start, seq_start + max(n_frames, 1), "device", 0.0, 0.0, 0.0)],
    )  # fmt: skip
    if n_frames > 0:
        seq = np.arange(seq_start, seq_start + n_frames, dtype=np.int64)
        quality.audio_coverage = audio_coverage(model, seq, int(audio_samples))
    return SyncResult(model, quality, None)


def folder_trial_sync(t: FolderTrial) -> SyncResult | None:
    """:func:`device_sync` of a Carstens folder's trial from its headers, or None when
    its audio is not device-locked (or missing, or a file unreadable)."""
    if (t.error or t.n_frames is None or t.rate_hz is None or t.audio_samples is None
            or t.audio_rate_hz is None or t.audio_channels is None
            or not is_device_recorded(t.pos_version, t.audio_channels, t.sync_channel)):
        return None  # fmt: skip
    return device_sync(t.n_frames, t.rate_hz, t.audio_rate_hz, t.audio_samples)


def skip_reason(result: SyncResult) -> str | None:
    """Why an export cannot use this device-locked audio (its notes), or None."""
    q = result.quality
    bad = [f for f in q.flags if f in SKIP_FLAGS]
    if not bad:
        return None
    return f"device-locked audio unusable ({', '.join(bad)}): " + "; ".join(q.notes[1:])


def summary(result: SyncResult) -> dict[str, Any]:
    """The figures a listing shows of a device-locked result."""
    q = result.quality
    return {"method": q.method, "audio_samples": q.audio_samples,
            "trailing_samples": q.trailing_samples,
            "length_mismatch_samples": q.length_mismatch_samples,
            "flags": [f for f in q.flags if not f.startswith("sync: ")]}  # fmt: skip
