"""Publish EMA frames as a Lab Streaming Layer stream (the ``EMA-LSL-1`` convention).

:class:`EmaOutlet` pushes :class:`~emacap.model.FrameBlock` s to an LSL outlet
that follows the convention of :mod:`emacap.protocols.lsl` (type ``EMA``,
``sensors × 7`` float32 channels in ``.pos`` order, labels and sensor names in
the description). Acquisition uses it as a live tap; :class:`OutletPublisher`
plays a frame source (the simulator, a replay) into it at the frame rate.

Timestamps: a block's frames are stamped on ``pylsl.local_clock()`` — either
``stamp_s`` given for each frame, or, by default, the newest frame *now* and
the earlier ones back-dated by the nominal period.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ..errors import UsageError
from ..model import FrameBlock
from ..protocols.lsl import make_stream_info, require_pylsl

__all__ = ["EmaOutlet", "OutletPublisher"]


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
    """

    def __init__(self, name: str, sensor_names: Sequence[str], rate_hz: float,
                 source_id: str = "", model: str = "emacap") -> None:
        if not rate_hz > 0:
            raise UsageError(f"LSL outlet: rate_hz={rate_hz} must be > 0")
        self._pylsl = require_pylsl()
        self.name = name
        self.sensor_names = list(sensor_names)
        self.rate_hz = float(rate_hz)
        self._outlet = self._pylsl.StreamOutlet(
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

        ``stamp_s`` (n,) are the frames' sampling instants on ``pylsl.local_clock()``.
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


class OutletPublisher:
    """A thread that pushes ``source(block_frames)`` into an outlet at its frame rate.

    Frames are stamped at their scheduled instants (frame ``i`` at
    ``t_start + i / rate_hz``), so an inlet sees regular timestamps. Frames
    listed in ``drop`` (0-based frame indices) are not pushed: what an upstream
    loss looks like to an inlet.
    """

    def __init__(self, outlet: EmaOutlet, source: Callable[[int], FrameBlock],
                 n_frames: int, block_frames: int = 5, drop: Sequence[int] = ()) -> None:
        self.outlet = outlet
        self.source = source
        self.n_frames = n_frames
        self.block_frames = max(1, block_frames)
        self.drop = set(drop)
        self.sent: list[FrameBlock] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="lsl-publisher", daemon=True)

    def start(self) -> OutletPublisher:
        self._thread.start()
        return self

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)

    def _run(self) -> None:
        period = 1.0 / self.outlet.rate_hz
        t0 = self.outlet.clock()
        done = 0
        while done < self.n_frames and not self._stop.is_set():
            n = min(self.block_frames, self.n_frames - done)
            due = t0 + (done + n - 1) * period
            wait = due - self.outlet.clock()
            if wait > 0:
                time.sleep(wait)
            block = self.source(n)
            idx = np.arange(done, done + n)
            keep = np.array([i not in self.drop for i in idx])
            stamps = t0 + idx * period
            if keep.any():
                kept = block[np.flatnonzero(keep)]
                self.outlet.push(kept, stamps[keep])
                self.sent.append(kept)
            done += n
