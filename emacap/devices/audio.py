"""Audio capture through PortAudio (python-sounddevice): speech and the sync channel.

:class:`AudioCapture` opens an ``InputStream`` whose callback only copies the
block, stamps it and puts it on a bounded queue (after sounddevice's
``rec_unlimited.py``); everything else happens in the reader's thread. Each
:class:`~emacap.model.AudioBlock` carries:

* ``first_sample``: samples counted since :meth:`AudioCapture.start`, including
  any lost, so a hole shows as ``first_sample`` jumping past the previous end;
* ``adc_time``: PortAudio's ``inputBufferAdcTime`` (seconds on the stream's
  clock). Host APIs often synthesize it, so alignment should trust the sample
  count and use the ADC time only as a cross-check;
* ``overflow``: PortAudio reported ``input_overflow`` for this block, or blocks
  before it were dropped because the queue was full (the reader fell behind);
* ``host_time_ns``: ``time.monotonic_ns()`` in the callback.

sounddevice is imported only when needed: PortAudio looks for JACK servers
when it initializes, so a JACK server must already run by then. A missing
PortAudio raises :class:`~emacap.errors.DeviceNotAvailableError`.
"""

from __future__ import annotations

import logging
import queue
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import DeviceError, DeviceNotAvailableError, DeviceTimeoutError, UsageError
from ..model import AudioBlock

__all__ = ["AudioCapture", "AudioStats", "list_audio_devices", "find_input_device"]

log = logging.getLogger(__name__)


def _sounddevice() -> Any:
    try:
        import sounddevice
    except (ImportError, OSError) as e:  # OSError: the PortAudio library is missing
        raise DeviceNotAvailableError(f"audio capture needs sounddevice and PortAudio: {e}") \
            from None
    return sounddevice


def list_audio_devices() -> list[dict[str, Any]]:
    """Every PortAudio device, as plain dicts.

    Keys: ``index``, ``name``, ``hostapi`` (name), ``max_input_channels``,
    ``max_output_channels``, ``default_samplerate`` (Hz), ``default_input`` and
    ``default_output`` (bool: the host's default device).
    """
    sd = _sounddevice()
    apis = sd.query_hostapis()
    default_in, default_out = _defaults(sd)
    out = []
    for d in sd.query_devices():
        out.append({
            "index": int(d["index"]),
            "name": str(d["name"]),
            "hostapi": str(apis[d["hostapi"]]["name"]),
            "max_input_channels": int(d["max_input_channels"]),
            "max_output_channels": int(d["max_output_channels"]),
            "default_samplerate": float(d["default_samplerate"]),
            "default_input": int(d["index"]) == default_in,
            "default_output": int(d["index"]) == default_out,
        })
    return out


def _defaults(sd: Any) -> tuple[int, int]:
    dev = sd.default.device
    return int(dev[0]), int(dev[1])


def _describe(devices: list[dict[str, Any]]) -> str:
    inputs = [f"{d['index']}: {d['name']} ({d['max_input_channels']} in, {d['hostapi']})"
              for d in devices if d["max_input_channels"] > 0]
    return "; ".join(inputs) if inputs else "none"


def find_input_device(device: str | int | None, channels: int = 1) -> dict[str, Any]:
    """The input device for ``device``: an index, a name substring, or None (the default).

    A name matches case-insensitively; an exact name wins over substrings, and
    a substring that matches several devices is an error.

    Raises
    ------
    DeviceNotAvailableError
        No such input device, an ambiguous name, or fewer than ``channels``
        input channels. The message lists the input devices there are.
    """
    devices = list_audio_devices()
    inputs = [d for d in devices if d["max_input_channels"] > 0]
    if isinstance(device, str) and device.strip().isdigit():
        device = int(device)
    if device is None:
        found = [d for d in inputs if d["default_input"]]
        what = "no default input device"
    elif isinstance(device, int):
        found = [d for d in inputs if d["index"] == device]
        what = f"no input device with index {device}"
    else:
        key = device.strip().lower()
        found = [d for d in inputs if d["name"].lower() == key] or \
                [d for d in inputs if key in d["name"].lower()]
        what = f"no input device matching {device!r}"
        if len(found) > 1:
            names = ", ".join(f"{d['index']}: {d['name']}" for d in found)
            raise DeviceNotAvailableError(f"audio device {device!r} is ambiguous ({names}); "
                                          "give more of the name or the index")
    if not found:
        raise DeviceNotAvailableError(f"{what} (input devices: {_describe(devices)})")
    d = found[0]
    if d["max_input_channels"] < channels:
        raise DeviceNotAvailableError(f"audio device {d['index']}: {d['name']} has "
                                      f"{d['max_input_channels']} input channel(s), "
                                      f"{channels} requested")
    return d


@dataclass
class AudioStats:
    """What a capture delivered and lost.

    ``overflows`` counts blocks PortAudio flagged ``input_overflow``;
    ``queue_overflows`` blocks dropped because the reader fell behind, and
    ``samples_dropped`` their samples.
    """

    blocks: int = 0
    samples: int = 0
    overflows: int = 0
    queue_overflows: int = 0
    samples_dropped: int = 0


class AudioCapture:
    """Capture audio blocks from a PortAudio input device.

    Parameters
    ----------
    device:
        Index, name substring, or None for the default input.
    rate_hz:
        Sample rate, Hz (default 48000).
    channels:
        1 (speech) or 2 (speech and the articulograph's sync pulse).
    blocksize:
        Samples per callback, and so per :class:`AudioBlock` (default 480 = 10 ms).
    queue_seconds:
        How much audio the queue holds for a slow reader before blocks are
        dropped (and counted), seconds.
    """

    def __init__(
        self,
        device: str | int | None = None,
        rate_hz: float = 48000,
        channels: int = 2,
        blocksize: int = 480,
        queue_seconds: float = 10.0,
    ) -> None:
        if channels not in (1, 2):
            raise UsageError(f"audio: channels={channels} must be 1 (speech) or 2 (speech, sync)")
        if not rate_hz > 0 or blocksize < 1 or not queue_seconds > 0:
            raise UsageError(f"audio: rate_hz={rate_hz}, blocksize={blocksize} and "
                             f"queue_seconds={queue_seconds} must be positive")
        self.device = device
        self.rate_hz = float(rate_hz)
        self.channels = channels
        self.blocksize = int(blocksize)
        self.stats = AudioStats()
        self.device_info: dict[str, Any] = {}
        self._queue: queue.Queue[AudioBlock] = queue.Queue(
            maxsize=max(2, round(queue_seconds * self.rate_hz / self.blocksize)))
        self._stream: Any = None
        self._count = 0  # samples seen by the callback, lost ones included
        self._lost_before = False  # a block was dropped: flag the next one

    # --- the callback: copy, stamp, enqueue; nothing that can block ----------
    def _callback(self, indata: np.ndarray, frames: int, time_info: Any, status: Any) -> None:
        now = time.monotonic_ns()
        overflow = bool(status.input_overflow)
        block = AudioBlock(
            first_sample=self._count,
            samples=indata.copy(),
            rate_hz=self.rate_hz,
            adc_time=float(time_info.inputBufferAdcTime),
            host_time_ns=now,
            overflow=overflow or self._lost_before,
        )
        self._count += frames
        self.stats.overflows += overflow
        try:
            self._queue.put_nowait(block)
            self._lost_before = False
        except queue.Full:
            self._lost_before = True
            self.stats.queue_overflows += 1
            self.stats.samples_dropped += frames

    # --- control -------------------------------------------------------------
    @property
    def running(self) -> bool:
        return self._stream is not None

    def start(self) -> AudioCapture:
        """Open and start the input stream (sample counting starts at 0)."""
        if self._stream is not None:
            return self
        sd = _sounddevice()
        self.device_info = find_input_device(self.device, self.channels)
        self._count = 0  # before start(): the first callback may run at once
        self._lost_before = False
        try:
            stream = sd.InputStream(device=self.device_info["index"], samplerate=self.rate_hz,
                                    channels=self.channels, blocksize=self.blocksize,
                                    dtype="float32", callback=self._callback)
            stream.start()
        except sd.PortAudioError as e:
            raise DeviceNotAvailableError(
                f"audio device {self.device_info['index']}: {self.device_info['name']}: "
                f"cannot capture {self.channels} ch at {self.rate_hz:g} Hz: {e}") from None
        self._stream = stream
        log.info("audio capture started on %s, latency %.4f s", self.device_info["name"],
                 stream.latency)
        return self

    def stop(self) -> None:
        """Stop and close the stream; blocks already queued can still be read."""
        if self._stream is None:
            return
        stream, self._stream = self._stream, None
        try:
            stream.stop()
        finally:
            stream.close()

    close = stop

    def __enter__(self) -> AudioCapture:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def latency_s(self) -> float:
        """PortAudio's input latency of the running stream, seconds."""
        if self._stream is None:
            raise DeviceError("audio capture is not running")
        return float(self._stream.latency)

    def read(self, timeout: float | None = None) -> AudioBlock | None:
        """The next block, or None after ``timeout`` seconds (None waits forever).

        Raises
        ------
        DeviceTimeoutError
            ``timeout`` is None and the stream stopped with nothing left to read.
        """
        try:
            if timeout is None:
                while True:
                    try:
                        block = self._queue.get(timeout=0.5)
                        break
                    except queue.Empty:
                        if self._stream is None:
                            raise DeviceTimeoutError("audio capture stopped: no more blocks") \
                                from None
            else:
                block = self._queue.get(timeout=timeout) if timeout > 0 else \
                    self._queue.get_nowait()
        except queue.Empty:
            return None
        self.stats.blocks += 1
        self.stats.samples += len(block)
        return block
