"""The simulated device clock: when (on the audio clock) each EMA frame is sampled.

The audio clock is the reference. Frame ``k`` (its ``seq``) is sampled at audio time

    t_k = clock_offset_s + k / rate_hz * (1 + clock_drift_ppm * 1e-6)   [+ J for k >= k_J]

seconds, i.e. at the fractional audio sample position ``a_k = t_k * audio_rate_hz``.
The device's own clock reads ``device_time_ns(k) = round(k * 1e9 / rate_hz)``
[``+ J`` in ns for ``k >= k_J``]. The bracketed terms exist only with an
injected clock jump ``(at_s, jump_ms)``: from the first frame at or after
``at_s`` of device time (``k_J = ceil(at_s * rate_hz)``), the sampling schedule
slips by ``J = jump_ms`` ms (as when a device stalls and resumes without
resetting its frame counter), and the device clock, which measures that slip,
jumps by the same amount.
"""

from __future__ import annotations

import math

import numpy as np

from .config import SimConfig

__all__ = ["DeviceClock"]


class DeviceClock:
    """Frame-index ↔ audio-time map of one simulated device (see module docstring)."""

    def __init__(self, config: SimConfig) -> None:
        self.rate_hz = float(config.rate_hz)
        self.audio_rate_hz = float(config.audio_rate_hz)
        self.offset_s = float(config.clock_offset_s)
        self.scale = 1.0 + float(config.clock_drift_ppm) * 1e-6
        jump = config.faults.clock_jump
        if jump is None:
            self.jump_k: int | None = None
            self.jump_s = 0.0
        else:
            self.jump_k = int(math.ceil(jump.at_s * self.rate_hz - 1e-9))
            self.jump_s = jump.jump_ms * 1e-3

    def _jump(self, k: np.ndarray) -> np.ndarray | float:
        if self.jump_k is None:
            return 0.0
        return np.where(k >= self.jump_k, self.jump_s, 0.0)

    def audio_time(self, k: np.ndarray) -> np.ndarray:
        """(n,) float64 audio-clock time (s) at which frames ``k`` are sampled."""
        k = np.asarray(k, dtype=np.int64)
        return self.offset_s + k / self.rate_hz * self.scale + self._jump(k)

    def audio_position(self, k: np.ndarray) -> np.ndarray:
        """(n,) float64 fractional audio sample position of frames ``k``."""
        return self.audio_time(k) * self.audio_rate_hz

    def device_time_ns(self, k: np.ndarray) -> np.ndarray:
        """(n,) int64 device clock (ns) at frames ``k``."""
        k = np.asarray(k, dtype=np.int64)
        base = np.round(k * (1e9 / self.rate_hz)).astype(np.int64)
        if self.jump_k is None:
            return base
        return base + np.where(k >= self.jump_k, round(self.jump_s * 1e9), 0).astype(np.int64)

    def frames_in(self, t0: float, t1: float) -> np.ndarray:
        """(m,) int64 frame indices ``k >= 0`` with ``t0 <= audio_time(k) < t1``."""
        rate = self.rate_hz / self.scale
        shifts = [0.0] if self.jump_k is None else [0.0, self.jump_s]
        lo = min(math.floor((t0 - self.offset_s - s) * rate) for s in shifts) - 1
        hi = max(math.ceil((t1 - self.offset_s - s) * rate) for s in shifts) + 1
        k = np.arange(max(lo, 0), max(hi, 0), dtype=np.int64)
        t = self.audio_time(k)
        return k[(t >= t0) & (t < t1)]
