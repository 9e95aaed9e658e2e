"""A recorded file played as if live: ``replay://path/to/0001.pos?speed=2``.

The path is everything between ``replay://`` and ``?`` (``replay:///abs/x.pos``
for an absolute path, ``replay://rel/x.pos`` relative to the working
directory). Files: ``.pos`` (+ the trial's ``.wav``), mview ``.mat``, NDI Wave
``.tsv`` (see :func:`emacap.simulators.replay.load_recording`).

Options (keyword arguments win over URL query options):

``speed``
    playback speed factor (default 1 = the recorded rate); ``max`` or ``inf``
    plays as fast as the reader reads.
``block``
    frames per block when playing as fast as possible (default 10 ms worth).

The stream ends at the end of the file (:attr:`Device.ended`, iteration
stops). :meth:`ReplayDevice.read_audio` plays the trial's audio on the same clock.
"""

from __future__ import annotations

import math
from typing import Any

from ..errors import UsageError
from ..model import AudioBlock, FrameBlock
from ..simulators.replay import Replayer, load_recording
from .base import Device
from .url import parse_device_url

__all__ = ["ReplayDevice", "replay_path"]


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
