"""Audio that a device brings itself, for the recorder: the ``sim://`` simulator's
speech and sync pulses, a ``replay://`` file's ``.wav``. A real device's audio is
:class:`~emacap.devices.audio.AudioCapture` (a sound card); all three share the
:class:`AudioSource` interface the recorder reads.
"""

from __future__ import annotations

import time
from typing import Any, Protocol

from ..errors import UsageError
from ..model import AudioBlock

__all__ = ["AudioSource", "SimAudio", "ReplayAudio", "device_audio"]


class AudioSource(Protocol):
    """:class:`~emacap.devices.audio.AudioCapture` or :class:`SimAudio`."""

    rate_hz: float

    def start(self) -> Any: ...

    def stop(self) -> None: ...

    def read(self, timeout: float | None = None) -> AudioBlock | None: ...


class SimAudio:
    """The audio of a ``sim://`` device's simulator: speech and its sync pulses.

    Blocks of ``blocksize`` samples, (n, 2) float32 (0 speech, 1 sync), come
    from the same :class:`~emacap.simulators.EmaSimulator` as the frames, so
    the pulses mark the device's frames as the AG501's do. A real-time device
    paces them by the host clock; an unpaced one (``realtime=0``) by the frames
    it has delivered, so a fast replay still gets its audio.

    Parameters
    ----------
    device:
        An open :class:`~emacap.devices.sim.SimDevice`.
    blocksize:
        Samples per block (480 = 10 ms at 48 kHz).
    """

    channels = 2

    def __init__(self, device: Any, blocksize: int = 480) -> None:
        if blocksize < 1:
            raise UsageError(f"blocksize={blocksize}: must be positive")
        self.device = device
        self.sim = device.simulator
        self.rate_hz = float(self.sim.audio_rate_hz)
        self.blocksize = int(blocksize)
        self._made = 0
        self._t0 = time.monotonic()
        self._running = False

    def start(self) -> SimAudio:
        self._t0 = time.monotonic()
        self._running = True
        return self

    def stop(self) -> None:
        self._running = False

    def _due(self) -> int:
        if self.device.realtime:
            return int((time.monotonic() - self._t0) * self.rate_hz) - self._made
        return int(self.device.frames_made * self.rate_hz / self.device.rate_hz) - self._made

    def _wait_s(self, due: int) -> float:
        """How long to sleep before looking again: until the block is due on the host
        clock (one wakeup per block, not a poll); a device-paced one polls every 5 ms."""
        if self.device.realtime:
            return max(0.0, (self.blocksize - due) / self.rate_hz)
        return 0.005

    def read(self, timeout: float | None = None) -> AudioBlock | None:
        """The next block once it is due, else None after ``timeout`` s."""
        deadline = time.monotonic() + (0.5 if timeout is None else timeout)
        while self._running and (due := self._due()) < self.blocksize:
            if time.monotonic() >= deadline:
                return None
            time.sleep(min(self._wait_s(due), max(0.0, deadline - time.monotonic())))
        if not self._running:
            return None
        block = self.sim.next_audio(self.blocksize)
        block.host_time_ns = time.monotonic_ns()
        self._made += self.blocksize
        return block


class ReplayAudio:
    """The audio of a ``replay://`` trial, on the replay's clock (and speed)."""

    def __init__(self, device: Any) -> None:
        self.device = device
        self.rate_hz = float(device.replayer.audio_rate_hz)
        self.channels = int(device.replayer.recording.audio.shape[1])

    def start(self) -> ReplayAudio:
        return self

    def stop(self) -> None:
        pass

    def read(self, timeout: float | None = None) -> AudioBlock | None:
        """The next block once it is due; None on timeout or once all is played."""
        replayer = self.device.replayer
        if replayer is None or replayer.audio_done:
            time.sleep(0.05 if timeout is None else timeout)  # nothing more: do not spin
            return None
        return self.device.read_audio(timeout)  # type: ignore[no-any-return]


def device_audio(device: Any) -> SimAudio | ReplayAudio | None:
    """The audio a device brings itself: the simulator's (``sim://``), the file's
    (``replay://`` with a ``.wav``), else None (give an AudioCapture)."""
    if getattr(device, "simulator", None) is not None:
        return SimAudio(device)
    replayer = getattr(device, "replayer", None)
    if replayer is not None and replayer.has_audio:
        return ReplayAudio(device)
    return None
