"""An EMA stream from a Lab Streaming Layer outlet: ``lsl://stream-name``.

The stream follows the convention of :mod:`emacap.protocols.lsl` (type ``MoCap``,
or ``EMA`` before ``EMA-LSL-2``; ``sensors × 7`` float32 channels in ``.pos``
order, ``desc/emacap`` with the sensor names; ``docs/devices.md``), which
:mod:`emacap.acquisition.lsl_outlet` publishes.

The inlet accepts any float32 stream whose channel count is a multiple of 7
(other types with a warning). Sensor names come from ``desc/emacap/sensors``,
else from the channel labels, else ``Ch1 …``.

Each sample becomes one frame: ``device_time_ns`` = its LSL timestamp (outlet
clock) in ns; ``host_time_ns`` = that timestamp mapped to this host's
``time.monotonic_ns()`` via the inlet's ``time_correction()`` and the offset
between ``pylsl.local_clock()`` and ``time.monotonic()``. LSL carries no frame
counter, so ``seq`` = ``round((t - t_first) × nominal rate)`` (forced to
increase), which turns samples lost upstream into seq gaps; without a nominal
rate it counts samples.

URL forms and options (keyword arguments win over the query):

``lsl://name``        resolve by stream name
``lsl://?type=MoCap`` the first stream of that type (``source_id=…`` likewise)
``timeout``           seconds to resolve and to open the stream (default 5)
``max_buffered``      seconds the inlet buffers (default 30)
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from ..errors import (
    DeviceDisconnectedError,
    DeviceError,
    DeviceTimeoutError,
    UsageError,
)
from ..model import FrameBlock
from ..protocols.lsl import CONVENTION, STREAM_TYPES, require_pylsl, sensor_names_from_xml
from .base import Device
from .url import parse_device_url

__all__ = ["LslDevice"]

log = logging.getLogger(__name__)

_PULL_MAX = 4096  # samples per pull: 16 s at 250 Hz


class LslDevice(Device):
    """An LSL inlet on an EMA stream, as a :class:`Device`."""

    URL_OPTIONS = ("type", "source_id", "timeout", "max_buffered")

    def __init__(self, url: str, **options: Any) -> None:
        super().__init__(url, **options)
        parsed = parse_device_url(url)
        name = (url.split("://", 1)[1].split("?", 1)[0]).strip("/")
        if name:
            self._prop: tuple[str, str] = ("name", name)
        elif "type" in parsed.query or "source_id" in parsed.query:
            key = "type" if "type" in parsed.query else "source_id"
            self._prop = (key, parsed.query[key])
        else:
            raise UsageError(f"{url}: no stream (expected lsl://stream-name or lsl://?type=MoCap)")
        self._timeout = float(self._option("timeout", 5.0, float))
        self._buffer_s = float(self._option("max_buffered", 30.0, float))
        if self._timeout <= 0 or self._buffer_s <= 0:
            raise UsageError(f"{url}: options timeout and max_buffered must be > 0 s")
        self._inlet: Any = None
        self._buf = np.zeros((0, 0), np.float32)
        self._t_first: float | None = None
        self._prev_seq = -1
        self._clock_offset_ns = 0
        self._correction_s = 0.0
        self._correction_at = 0.0

    def _open(self) -> None:
        pylsl = require_pylsl()
        key, value = self._prop
        found = pylsl.resolve_byprop(key, value, 1, self._timeout)
        if not found:
            raise DeviceTimeoutError(f"{self.url}: no LSL stream with {key}={value!r} "
                                     f"found within {self._timeout:g} s")
        info = found[0]
        n = info.channel_count()
        if info.channel_format() != pylsl.cf_float32 or n % 7 or n == 0:
            raise DeviceError(f"{self.url}: stream {info.name()!r} has {n} channels of format "
                              f"{info.channel_format()}; an EMA stream has sensors × 7 float32")
        if info.type() not in STREAM_TYPES:
            log.warning("%s: stream type %r, expected %r", self.url, info.type(),
                        " or ".join(STREAM_TYPES))
        from pylsl.util import LostError, TimeoutError

        inlet = pylsl.StreamInlet(info, max_buflen=max(1, round(self._buffer_s)))
        try:
            full = inlet.info(self._timeout)
            inlet.open_stream(self._timeout)
        except (TimeoutError, LostError):
            inlet.close_stream()
            raise DeviceTimeoutError(f"{self.url}: LSL stream did not open within "
                                     f"{self._timeout:g} s") from None
        self._inlet = inlet
        self._buf = np.zeros((_PULL_MAX, n), np.float32)
        self._t_first, self._prev_seq, self._correction_at = None, -1, 0.0
        # local_clock() and time.monotonic() are both CLOCK_MONOTONIC on Linux; measure anyway
        self._clock_offset_ns = time.monotonic_ns() - round(pylsl.local_clock() * 1e9)
        self._refresh_correction()
        self._info.model = f"LSL {full.type() or 'stream'}"
        self._info.serial = full.source_id()
        self._info.n_channels = n // 7
        self._info.rate_hz = float(full.nominal_srate())
        self._info.sensor_names = sensor_names_from_xml(full.as_xml(), n // 7)
        self._info.protocol = CONVENTION

    def _close(self) -> None:
        if self._inlet is not None:
            self._inlet.close_stream()
            self._inlet = None

    def _refresh_correction(self) -> None:
        """The outlet-to-local clock offset, re-estimated every few seconds (cheap)."""
        now = time.monotonic()
        if now - self._correction_at < 5.0:
            return
        try:
            self._correction_s = float(self._inlet.time_correction(min(self._timeout, 2.0)))
            self._correction_at = now
        except Exception as e:  # noqa: BLE001 - pylsl's TimeoutError or LostError: keep the old one
            log.warning("%s: LSL time correction failed (%s); keeping %.6f s",
                        self.url, e, self._correction_s)

    def _pull(self, timeout: float | None) -> tuple[np.ndarray, list[float]]:
        """Samples now available; if none, wait up to ``timeout`` s for the first one.

        liblsl's ``pull_chunk`` with a timeout waits until the buffer is *full*,
        so waiting is done with ``pull_sample``, which returns on the first sample.
        """
        from pylsl.util import LostError

        try:
            _, stamps = self._inlet.pull_chunk(timeout=0.0, max_samples=_PULL_MAX,
                                               dest_obj=self._buf)
            if stamps:
                return self._buf[: len(stamps)].copy(), list(stamps)
            while True:
                wait = 1.0 if timeout is None else timeout
                sample, stamp = self._inlet.pull_sample(timeout=wait)
                if stamp is not None or timeout is not None:
                    break
            if stamp is None:
                return self._buf[:0], []
            _, more = self._inlet.pull_chunk(timeout=0.0, max_samples=_PULL_MAX - 1,
                                             dest_obj=self._buf)
        except LostError:
            raise DeviceDisconnectedError(f"{self.url}: the LSL outlet is gone") from None
        data = np.concatenate([np.asarray(sample, np.float32)[None], self._buf[: len(more)]])
        return data, [stamp, *more]

    def _read_internal(self, timeout: float | None) -> FrameBlock | None:
        data, stamps = self._pull(timeout)
        if not stamps:
            return None
        self._refresh_correction()
        ts = np.asarray(stamps, np.float64)
        block = FrameBlock.from_pos_array(data.reshape(len(ts), -1, 7))
        block.seq = self._seq(ts)
        block.device_time_ns = np.round(ts * 1e9).astype(np.int64)
        block.host_time_ns = (np.round((ts + self._correction_s) * 1e9).astype(np.int64)
                              + self._clock_offset_ns)
        return block

    def _seq(self, ts: np.ndarray) -> np.ndarray:
        """Frame numbers from timestamps at the nominal rate, strictly increasing."""
        if self._t_first is None:
            self._t_first = float(ts[0])
        rate = self._info.rate_hz
        if rate > 0:
            seq = np.round((ts - self._t_first) * rate).astype(np.int64)
        else:
            seq = np.arange(self._prev_seq + 1, self._prev_seq + 1 + len(ts), dtype=np.int64)
        # jittery timestamps must never make seq repeat or go back
        seq = np.maximum(seq, self._prev_seq + 1 + np.arange(len(ts)))
        seq = np.maximum.accumulate(seq - np.arange(len(ts))) + np.arange(len(ts))
        self._prev_seq = int(seq[-1])
        return seq
