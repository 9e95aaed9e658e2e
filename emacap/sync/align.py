"""``synchronize``: fit a clock model from pulses, falling back on host time.

Per clock segment (split where frames are flagged ``CLOCK_JUMP``, where the
pulses step off their line (at the gap between them, if frames were lost there),
and where the audio overflowed):

1. a coarse line from host time if both streams carry host stamps, otherwise
   the assumption that audio sample 0 and the first frame coincide (within
   half a pulse period), or the previous segment's line carried on;
2. pulse edges matched to pulse frames and fitted robustly (``pulses``);
3. one pulse only: offset from that pulse, rate from host time
   (``pulse+host-time``) or nominal (``nominal``), flagged ``single-pulse``;
4. no pulses: the host-time line itself (``host-time``), or a
   :class:`~emacap.errors.SyncError` when there are no host stamps either.

:func:`synchronize_recording` fits nothing for audio the articulograph recorded
itself (mono beside an AG501 ``.pos``): that map is known (``device``,
:mod:`emacap.sync.device`).

The phases that do this are :class:`~emacap.sync.synchronizer.Synchronizer`'s.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np

from ..clock_model import ClockModel
from ..errors import SyncError, UsageError
from ..model import AudioBlock, FrameBlock, FrameFlag, Recording
from .hosttime import HostStamps
from .pulses import sync_channel_samples
from .quality import note_coverage
from .result import MatchedPulses, SyncResult
from .synchronizer import Synchronizer

__all__ = [
    "MatchedPulses",
    "SyncResult",
    "synchronize",
    "synchronize_recording",
    "sync_channel_samples",
]

#: Frame flags that start a new clock segment by default.
#: A gap (frames lost in transport) does not break the device's clock: seq counts
#: on over it, and one line of pulses maps both sides. Where the clock did break
#: during a gap (a restart the backend did not flag), the pulses step there, and the
#: model splits at that gap (``Synchronizer._split_at_step``).
DEFAULT_SPLIT = FrameFlag.CLOCK_JUMP


def _concat_blocks(blocks: Sequence[AudioBlock]) -> np.ndarray:
    if not blocks:
        raise UsageError("synchronize: no audio blocks")
    return np.concatenate([b.samples for b in blocks], axis=0)


def synchronize(
    frames: FrameBlock,
    audio: np.ndarray | Sequence[AudioBlock],
    *,
    frame_rate_hz: float,
    audio_rate_hz: float = 48000.0,
    sync_channel: int | None = 1,
    pulse_period: int | None = None,
    pulse_width_s: float = 0.001,
    audio_stamps: HostStamps | None = None,
    split_flags: int = DEFAULT_SPLIT,
    coarse: ClockModel | None = None,
    latency_uncertainty_s: float | None = None,
) -> SyncResult:
    """Fit the map from EMA ``seq`` to audio sample position.

    Parameters
    ----------
    frames : FrameBlock
        The trial's frames; ``seq`` strictly increasing. ``host_time_ns`` (all
        zero for files) enables the host-time coarse alignment and fallback;
        ``flags`` mark pulse frames (SYNC) and segment splits.
    audio : (n, channels) float array, or sequence of AudioBlock
        The trial's audio, full scale ±1. Blocks also provide host stamps
        (unless ``audio_stamps`` is given). Position 0 is the first sample.
    frame_rate_hz, audio_rate_hz : float
        Nominal rates, Hz.
    sync_channel : int or None
        0-based audio channel carrying the pulses (default 1, the second);
        ``None``: no sync channel, host time only.
    pulse_period : int, optional
        Frames per pulse ``P``; default ``round(frame_rate_hz)`` (one per second).
    pulse_width_s : float
        Nominal pulse width, s.
    audio_stamps : HostStamps, optional
        Host reception times of the audio (samples received vs ``monotonic_ns``).
    split_flags : int
        Frame flags that start a new clock segment. With ``CLOCK_JUMP`` in it,
        frames whose ``device_time_ns`` jumps against their seq also do.
    coarse : ClockModel, optional
        A known approximate alignment, used instead of host time / start-together
        to decide which edge belongs to which pulse.
    latency_uncertainty_s : float, optional
        Bound on the constant difference of the two streams' transport
        latencies, s, if measured (e.g. by a loopback); it enters the expected
        error of host-time segments. Default: the larger stream's jitter.

    Returns
    -------
    SyncResult

    Raises
    ------
    UsageError
        Bad ``sync_channel`` or ``pulse_period``.
    SyncError
        Neither pulses nor host time give a map.
    """
    if len(frames) < 2:
        raise SyncError(f"synchronize: need at least 2 frames, have {len(frames)}")
    if isinstance(audio, np.ndarray):
        samples = audio if audio.ndim == 2 else audio[:, None]
    else:
        blocks = list(audio)
        samples = _concat_blocks(blocks)
        if audio_stamps is None:
            audio_stamps = HostStamps.from_audio_blocks(blocks)
    period = int(pulse_period) if pulse_period is not None else int(round(frame_rate_hz))
    if period < 1:
        raise UsageError(f"pulse_period={pulse_period}: must be a positive number of frames")
    result = Synchronizer(
        frames,
        samples,
        frame_rate_hz=frame_rate_hz,
        audio_rate_hz=audio_rate_hz,
        sync_channel=sync_channel,
        period=period,
        pulse_width_s=pulse_width_s,
        audio_stamps=audio_stamps,
        split_flags=int(split_flags),
        coarse=coarse,
        latency_uncertainty_s=latency_uncertainty_s,
    ).run()
    # every caller (sync check, the session's finishing, the export) learns how much of
    # the EMA the audio covers: a 20 s .wav beside an hour of .pos is no "sync by pulses"
    note_coverage(result.quality, result.model, frames.seq, len(samples))
    return result


def synchronize_recording(
    rec: Recording,
    *,
    sync_channel: int | None | Literal["info"] = "info",
    pulse_period: int | None = None,
    pulse_width_s: float = 0.001,
    audio_stamps: HostStamps | None = None,
    split_flags: int = DEFAULT_SPLIT,
    coarse: ClockModel | None = None,
    latency_uncertainty_s: float | None = None,
) -> SyncResult:
    """:func:`synchronize` a :class:`~emacap.model.Recording` with attached audio.

    Every option is :func:`synchronize`'s, except that ``sync_channel`` defaults
    to ``"info"``: the recording's own ``info.sync_channel`` (0-based), else 1
    (the second channel); but mono audio beside an AG501 ``.pos`` that names no
    sync channel is the device's own, sample-locked audio: its map is
    :func:`~emacap.sync.device.device_sync` (method ``device``, with its length
    figures and flags), not a fit. Store the result on a copy of the recording
    with :meth:`SyncResult.attach_to`.

    Raises
    ------
    SyncError
        No audio is attached, or :func:`synchronize` finds no map.
    UsageError
        As :func:`synchronize`.
    """
    if rec.audio is None or rec.audio_rate_hz is None:
        raise SyncError(f"{rec.source or 'recording'}: no audio attached")
    if sync_channel == "info":
        from .device import device_sync, recording_is_device_recorded

        if recording_is_device_recorded(rec) and len(rec.frames):
            seq = rec.frames.seq
            return device_sync(int(seq[-1] - seq[0]) + 1, rec.rate_hz, rec.audio_rate_hz,
                               len(rec.audio), seq_start=int(seq[0]))  # fmt: skip
        sync_channel = 1 if rec.info.sync_channel is None else rec.info.sync_channel
    return synchronize(
        rec.frames,
        rec.audio,
        frame_rate_hz=rec.rate_hz,
        audio_rate_hz=rec.audio_rate_hz,
        sync_channel=sync_channel,
        pulse_period=pulse_period,
        pulse_width_s=pulse_width_s,
        audio_stamps=audio_stamps,
        split_flags=split_flags,
        coarse=coarse,
        latency_uncertainty_s=latency_uncertainty_s,
    )
