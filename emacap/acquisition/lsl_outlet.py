"""Publish EMA and audio to Lab Streaming Layer, so LabRecorder can record them.

:class:`EmaOutlet` is the one LSL outlet of EMA frames in emacap: the stream
convention of :mod:`emacap.protocols.lsl` (``EMA-LSL-2``: type ``MoCap``,
``sensors × 7`` float32 channels in ``.pos`` order, the XDF MoCap channel
meta-data), which ``lsl://`` reads back. :class:`AudioOutlet` publishes the
audio (type ``Audio``, one float32 channel per audio channel, full scale ±1).
:class:`LslOutletTap` is the live tap that feeds both from the recording
pipeline; :class:`emacap.simulators.lsl_outlet.OutletPublisher` plays a frame
source into an :class:`EmaOutlet` instead.

Timestamps are sampling instants on ``pylsl.local_clock()`` (seconds). The tap
derives them from the device's own clock (frames: ``device_time_ns``; audio:
the sample count), which is regular, placed on the host clock by the lowest
reception latency seen (``host_time_ns`` minus the device time), which they
follow at up to :data:`SLEW_PPM` (a clock drift, a first block that came
late); a block without host times is taken as received now. So an inlet sees
evenly spaced stamps, within the latency of the first block at the start and
of the fastest one after a while, and ``lsl://`` turns them back into the same
``seq``. A device clock that restarts or jumps (``CLOCK_JUMP``), or an audio
overflow, re-anchors them.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..errors import UsageError
from ..model import AudioBlock, FrameBlock, FrameFlag, SensorLayout
from ..protocols.lsl import make_stream_info, require_pylsl
from .taps import Tap

__all__ = ["AudioOutlet", "EmaOutlet", "LslOutletTap", "SLEW_PPM"]

#: The device clock may drift from the host's by up to this much (ppm) and
#: still be followed; crystals are within about 50 ppm of each other.
SLEW_PPM = 200.0


class EmaOutlet:
    """An LSL outlet of EMA frames.

    Parameters
    ----------
    name:
        The stream name an inlet resolves (``lsl://name``).
    sensor_names:
        One name per channel, in channel order.
    rate_hz:
        Nominal frame rate, Hz.
    source_id:
        Unique id of the source; lets an inlet recover after a restart (default: name).
    model:
        ``desc/acquisition/model``: the device behind the stream.
    """

    def __init__(self, name: str, sensor_names: Sequence[str], rate_hz: float,
                 source_id: str = "", model: str = "emacap") -> None:
        if not rate_hz > 0:
            raise UsageError(f"LSL outlet: rate_hz={rate_hz} must be > 0")
        self._pylsl = require_pylsl()
        self.name = name
        self.sensor_names = list(sensor_names)
        self.rate_hz = float(rate_hz)
        self._outlet: Any = self._pylsl.StreamOutlet(
            make_stream_info(name, self.sensor_names, rate_hz, source_id, model))
        self.frames_pushed = 0

    @property
    def n_channels(self) -> int:
        return len(self.sensor_names)

    def clock(self) -> float:
        """Now on the LSL clock (``pylsl.local_clock()``), seconds."""
        return float(self._pylsl.local_clock())

    def have_consumers(self) -> bool:
        return bool(self._outlet.have_consumers())

    def wait_for_consumers(self, timeout: float) -> bool:
        return bool(self._outlet.wait_for_consumers(timeout))

    def push(self, block: FrameBlock, stamp_s: np.ndarray | None = None) -> None:
        """Publish a block: ``(n, ch)`` frames as ``n`` samples of ``ch × 7`` float32.

        ``stamp_s`` (n,) are the frames' sampling instants on ``pylsl.local_clock()``;
        by default the newest frame is stamped now and the earlier ones back-dated
        by the nominal period.
        """
        if self._outlet is None:
            raise UsageError(f"LSL outlet {self.name!r} is closed")
        if block.n_channels != self.n_channels:
            raise UsageError(f"LSL outlet {self.name!r}: block has {block.n_channels} "
                             f"channels, the stream {self.n_channels}")
        n = len(block)
        if n == 0:
            return
        samples = block.to_pos_array().reshape(n, -1)
        if stamp_s is None:
            now = self.clock()
            stamps: Any = (now - np.arange(n - 1, -1, -1) / self.rate_hz).tolist()
        else:
            stamps = np.asarray(stamp_s, np.float64).tolist()
        self._outlet.push_chunk(samples, stamps)
        self.frames_pushed += n

    def close(self) -> None:
        """Withdraw the stream (inlets see it disappear)."""
        self._outlet = None

    def __enter__(self) -> EmaOutlet:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class AudioOutlet:
    """An LSL outlet of audio: type ``Audio``, float32, full scale ±1.

    ``channel_labels`` name the channels (``speech``, ``sync`` …); each gets
    ``type`` ``Audio`` (or ``Sync`` for ``sync_channel``, 0-based) and unit ``normalized``.
    """

    def __init__(self, name: str, channel_labels: Sequence[str], rate_hz: float,
                 source_id: str = "", sync_channel: int | None = None) -> None:
        if not rate_hz > 0 or not channel_labels:
            raise UsageError(f"LSL audio outlet: rate_hz={rate_hz} must be > 0 and "
                             f"channel_labels not empty")
        pylsl = require_pylsl()
        self.name, self.rate_hz = name, float(rate_hz)
        self.n_channels = len(channel_labels)
        info = pylsl.StreamInfo(name, "Audio", self.n_channels, self.rate_hz,
                                pylsl.cf_float32, source_id or name)
        chans = info.desc().append_child("channels")
        for i, label in enumerate(channel_labels):
            ch = chans.append_child("channel")
            ch.append_child_value("label", label)
            ch.append_child_value("type", "Sync" if i == sync_channel else "Audio")
            ch.append_child_value("unit", "normalized")
        info.desc().append_child("acquisition").append_child_value("manufacturer", "emacap")
        self._outlet: Any = pylsl.StreamOutlet(info)
        self.samples_pushed = 0

    def push(self, block: AudioBlock, last_stamp_s: float) -> None:
        """Publish a block; ``last_stamp_s``: its last sample's instant on the LSL clock.

        liblsl back-dates the earlier samples by the nominal rate.
        """
        if self._outlet is None:
            raise UsageError(f"LSL outlet {self.name!r} is closed")
        if block.n_channels != self.n_channels:
            raise UsageError(f"LSL outlet {self.name!r}: block has {block.n_channels} "
                             f"channels, the stream {self.n_channels}")
        if len(block):
            self._outlet.push_chunk(np.ascontiguousarray(block.samples), float(last_stamp_s))
            self.samples_pushed += len(block)

    def close(self) -> None:
        self._outlet = None


class _Stamper:
    """Device times (ns) → instants on the LSL clock (s); see the module docstring.

    ``envelope`` is the lowest reception latency (host minus device time),
    allowed to rise by :data:`SLEW_PPM` of the device time elapsed; the offset
    applied follows it at no more than that rate, so stamps never step (a
    step of one frame period would shift ``lsl://``'s seq).
    """

    def __init__(self, lsl_minus_monotonic_s: float) -> None:
        self._shift_s = lsl_minus_monotonic_s
        self._envelope_ns = 0
        self._offset_ns: int | None = None
        self._last_ns = 0

    def stamps(self, device_ns: np.ndarray, host_ns: np.ndarray, restart: bool) -> np.ndarray:
        if host_ns.any():
            latency = host_ns.astype(np.int64) - device_ns
        else:  # not stamped by a device link: received now
            latency = time.monotonic_ns() - device_ns[-1:]
        lowest = int(latency.min())
        if self._offset_ns is None or restart or device_ns[0] < self._last_ns:
            self._envelope_ns = self._offset_ns = lowest
        else:
            slew = int((int(device_ns[-1]) - self._last_ns) * SLEW_PPM * 1e-6)
            self._envelope_ns = min(self._envelope_ns + slew, lowest)
            self._offset_ns += max(-slew, min(slew, self._envelope_ns - self._offset_ns))
        self._last_ns = int(device_ns[-1])
        return (device_ns + self._offset_ns) * 1e-9 + self._shift_s


class LslOutletTap(Tap):
    """A live tap publishing the recording's frames and audio to LSL.

    Parameters
    ----------
    name:
        EMA stream name (``lsl://name``); the audio stream is ``{name}-audio``.
    layout:
        Sensor names of the frames, in channel order.
    rate_hz:
        Frame rate, Hz.
    audio_channels:
        Audio channels to publish (0: no audio stream).
    audio_rate_hz:
        Audio sample rate, Hz.
    sync_channel:
        0-based audio channel of the sync pulse (labelled ``sync``), or None.
    source_id:
        Stream source id (default: the name); the audio stream's gets ``-audio``.

    The streams exist from construction on (so LabRecorder can pick them
    before recording starts) until :meth:`close`.
    """

    def __init__(self, name: str, layout: SensorLayout, rate_hz: float, *,
                 audio_channels: int = 0, audio_rate_hz: float = 48000.0,
                 sync_channel: int | None = 1, source_id: str = "",
                 model: str = "emacap", max_blocks: int = 512) -> None:
        self.ema = EmaOutlet(name, layout.names, rate_hz, source_id, model)
        self.audio: AudioOutlet | None = None
        if audio_channels:
            labels = ["sync" if i == sync_channel else "speech" if i == 0 else f"audio{i + 1}"
                      for i in range(audio_channels)]
            self.audio = AudioOutlet(f"{name}-audio", labels, audio_rate_hz,
                                     f"{source_id or name}-audio", sync_channel)
        shift = self.ema.clock() - time.monotonic()
        self._ema_clock, self._audio_clock = _Stamper(shift), _Stamper(shift)
        super().__init__(f"lsl-{name}", max_blocks)

    def on_frames(self, block: FrameBlock) -> None:
        if len(block) == 0:
            return
        jumped = bool(np.any(block.flags & FrameFlag.CLOCK_JUMP))
        stamps = self._ema_clock.stamps(block.device_time_ns, block.host_time_ns, jumped)
        self.ema.push(block, stamps)

    def on_audio(self, block: AudioBlock) -> None:
        if self.audio is None or len(block) == 0:
            return
        last = block.first_sample + len(block) - 1
        device_ns = np.array([round(last * 1e9 / block.rate_hz)], np.int64)
        stamp = self._audio_clock.stamps(device_ns, np.array([block.host_time_ns], np.int64),
                                         block.overflow)
        self.audio.push(block, float(stamp[0]))

    def on_close(self) -> None:
        self.ema.close()
        if self.audio is not None:
            self.audio.close()
