"""A recorded file played as if live: ``replay://path/to/0001.pos?speed=2``.

The path is everything between ``replay://`` and ``?`` (``replay:///abs/x.pos``
for an absolute path, ``replay://rel/x.pos`` relative to the working
directory). Files: any positions file :func:`emacap.formats.read_recording`
reads, told apart by their magic bytes: ``.pos`` (+ the trial's ``.wav``), mview
``.mat``, NDI Wave ``.tsv``, Edinburgh Speech Tools tracks (ascii or binary,
either byte order), XDF (its MoCap stream and audio).

Options (keyword arguments win over URL query options):

``speed``
    playback speed factor (default 1 = the recorded rate); ``max`` or ``inf``
    plays as fast as the reader reads.
``block``
    frames per block when playing as fast as possible (default 10 ms worth).

The stream ends at the end of the file (:attr:`Device.ended`, iteration
stops). :meth:`ReplayDevice.read_audio` plays the trial's audio on the same clock.

:class:`Replayer` hands out a :class:`~emacap.model.Recording`'s frames, and its
audio, on the schedule they were recorded at (after python-can's
``MessageSync``): frame ``i`` is due ``(seq[i] - seq[0]) / rate_hz / speed``
seconds after :meth:`Replayer.start`, audio sample ``k`` at
``k / audio_rate_hz / speed``. Frames keep the file's ``seq`` and
``device_time_ns``; ``host_time_ns`` is the moment the frame became due, on
``time.monotonic_ns()``. A frame the file lost (a seq hole, e.g. an NDI Wave
MeasId 105 → 107) is played as a stored trial holds it: a NaN frame at its own
seq, due at its own time, with ``GAP_BEFORE`` on the frame after it
(:func:`emacap.gaps.fill_gaps`, whether or not the file's reader filled it
already). So every replayed file looks the same as a ``.pos`` whose lost
frames are NaN rows, and no frame after a hole is early.

Nothing here imports the simulator engine, so opening ``replay://`` is cheap.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path
from typing import Any, Union

import numpy as np

from ..errors import FormatError, UsageError
from ..gaps import fill_gaps
from ..model import AudioBlock, FrameBlock, Recording
from .base import Device
from .url import parse_device_url

__all__ = ["ReplayDevice", "Replayer", "load_recording", "replay_path"]

PathLike = Union[str, "os.PathLike[str]"]

_MAX_BLOCK_S = 1.0  # a late reader gets at most this much per call, to keep blocks bounded


def load_recording(path: PathLike) -> Recording:
    """A recorded file as a :class:`Recording`: whatever
    :func:`emacap.formats.read_recording` reads, by its magic bytes (a ``.pos``
    with its ``.wav``; an EST track whatever its suffix, ``.bin`` included)."""
    from ..formats import read_recording

    p = Path(path)
    if not p.is_file():
        raise FormatError("no such file to replay", p)
    return read_recording(p)


class Replayer:
    """A recording's frames and audio, delivered on the recorded schedule.

    Parameters
    ----------
    recording:
        What to play; needs ``rate_hz`` > 0.
    speed:
        Playback speed factor (> 0); ``math.inf`` = as fast as possible.
    block_frames:
        Frames per block when playing as fast as possible, and the most a
        real-time read returns beyond what is due (default: 10 ms worth, ≥ 1).
    audio_block:
        Samples per audio block (default: 10 ms worth).
    """

    def __init__(
        self,
        recording: Recording,
        speed: float = 1.0,
        block_frames: int | None = None,
        audio_block: int | None = None,
    ) -> None:
        if not speed > 0:
            raise UsageError(f"replay: speed={speed} must be > 0 (inf = as fast as possible)")
        if not recording.rate_hz > 0:
            raise UsageError(f"replay: {recording.source or 'recording'} has no frame rate")
        self.recording = recording
        self.speed = float(speed)
        self.rate_hz = float(recording.rate_hz)
        self.block_frames = block_frames or max(1, round(self.rate_hz / 100))
        # A file's lost frames are played as what a stored trial holds for them: NaN
        # frames at their seq (GAP_BEFORE after), whether the reader filled them or not.
        self.frames = fill_gaps(recording.frames)
        fr = self.frames
        self._due_s = (fr.seq - fr.seq[0]) / self.rate_hz if len(fr) else np.zeros(0)
        self._frame = 0
        audio = recording.audio
        self._audio = None if audio is None or not recording.audio_rate_hz else audio
        self.audio_rate_hz = float(recording.audio_rate_hz or 0.0)
        self.audio_block = audio_block or max(1, round(self.audio_rate_hz / 100))
        self._sample = 0
        self._t0_ns: int | None = None

    @property
    def as_fast_as_possible(self) -> bool:
        return math.isinf(self.speed)

    @property
    def frames_done(self) -> bool:
        return self._frame >= len(self.frames)

    @property
    def audio_done(self) -> bool:
        return self._audio is None or self._sample >= len(self._audio)

    @property
    def done(self) -> bool:
        return self.frames_done and self.audio_done

    @property
    def has_audio(self) -> bool:
        return self._audio is not None

    def start(self) -> Replayer:
        """Start the clock (the first read starts it if this was not called)."""
        if self._t0_ns is None:
            self._t0_ns = time.monotonic_ns()
        return self

    def _elapsed_s(self) -> float:
        assert self._t0_ns is not None
        return (time.monotonic_ns() - self._t0_ns) * 1e-9 * self.speed

    def _host_ns(self, recording_s: np.ndarray) -> np.ndarray:
        assert self._t0_ns is not None
        if self.as_fast_as_possible:
            return np.full(recording_s.shape, time.monotonic_ns(), np.int64)
        return self._t0_ns + np.round(recording_s / self.speed * 1e9).astype(np.int64)

    def _wait_for(self, due_s: float, timeout: float | None) -> bool:
        """Sleep until recording time ``due_s`` or ``timeout`` s; True if it is due."""
        if self.as_fast_as_possible:
            return True
        wait = (due_s - self._elapsed_s()) / self.speed
        if wait <= 0:
            return True
        if timeout is not None and timeout < wait:
            time.sleep(max(0.0, timeout))
            return False
        time.sleep(wait)
        return True

    def read_frames(self, timeout: float | None = None) -> FrameBlock | None:
        """The frames now due, or None after ``timeout`` s (or when all are played)."""
        self.start()
        n = len(self.frames)
        if self._frame >= n or not self._wait_for(float(self._due_s[self._frame]), timeout):
            return None
        if self.as_fast_as_possible:
            end = min(n, self._frame + self.block_frames)
        else:
            limit = self._frame + max(self.block_frames, round(_MAX_BLOCK_S * self.rate_hz))
            end = int(np.searchsorted(self._due_s, self._elapsed_s(), side="right"))
            end = min(max(end, self._frame + 1), limit, n)
        block = self.frames[self._frame:end].copy()
        block.host_time_ns = self._host_ns(self._due_s[self._frame:end])
        self._frame = end
        return block

    def read_audio(self, timeout: float | None = None) -> AudioBlock | None:
        """The next audio block once it is due, or None (timeout, no audio, or done)."""
        self.start()
        if self._audio is None or self._sample >= len(self._audio):
            return None
        first = self._sample
        end = min(len(self._audio), first + self.audio_block)
        if not self._wait_for(end / self.audio_rate_hz, timeout):
            return None
        self._sample = end
        t = first / self.audio_rate_hz
        return AudioBlock(
            first_sample=first,
            samples=np.array(self._audio[first:end], np.float32),
            rate_hz=self.audio_rate_hz,
            adc_time=t,
            host_time_ns=int(self._host_ns(np.array([end / self.audio_rate_hz]))[0]),
        )



def replay_path(url: str) -> str:
    """The file path of a ``replay://`` URL, case and slashes kept."""
    path = parse_device_url(url).location
    if not path:
        raise UsageError(f"{url}: no file (expected replay://path/to/trial.pos)")
    return path


def _speed(raw: Any, url: str) -> float:
    if isinstance(raw, str) and raw.strip().lower() in ("max", "inf", "fast"):
        return math.inf
    try:
        speed = float(raw)
    except (TypeError, ValueError):
        speed = -1.0
    if not speed > 0:
        raise UsageError(f"{url}: option speed={raw!r} must be a number > 0 or 'max'")
    return speed


class ReplayDevice(Device):
    """Plays a recorded trial through the :class:`Device` interface."""

    URL_OPTIONS = ("speed", "block")

    def __init__(self, url: str, **options: Any) -> None:
        super().__init__(url, **options)
        self.path = replay_path(url)
        self._speed = _speed(self._option("speed", "1", str), url)
        block = self._option("block", None, int)
        if block is not None and block < 1:
            raise UsageError(f"{url}: option block={block} must be ≥ 1")
        self._block: int | None = block
        self.replayer: Replayer | None = None

    def _open(self) -> None:
        rec = load_recording(self.path)
        self.replayer = Replayer(rec, speed=self._speed, block_frames=self._block).start()
        self._info.model = "replay"
        self._info.serial = self.path
        self._info.n_channels = rec.layout.n_channels
        self._info.rate_hz = rec.rate_hz
        self._info.sensor_names = rec.layout.names
        self._info.sensor_roles = [c.role.value for c in rec.layout]
        self._info.frame = rec.frame.value
        self._info.protocol = str(rec.metadata.get("format", "file"))

    def _close(self) -> None:
        self.replayer = None

    def _read_internal(self, timeout: float | None) -> FrameBlock | None:
        assert self.replayer is not None
        block = self.replayer.read_frames(timeout)
        if block is None and self.replayer.frames_done:
            self._end_of_stream()
        return block

    def read_audio(self, timeout: float | None = None) -> AudioBlock | None:
        """The trial's audio on the replay clock; None on timeout, without audio, or at the end."""
        if self.replayer is None:
            return None
        return self.replayer.read_audio(timeout)
