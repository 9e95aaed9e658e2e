"""Play a frame source into an LSL outlet at its frame rate (:class:`OutletPublisher`).

The outlet is :class:`emacap.acquisition.lsl_outlet.EmaOutlet`, the one EMA
outlet of emacap (the ``EMA-LSL-2`` convention of :mod:`emacap.protocols.lsl`);
this module only paces a source (the simulator, a replay) into it, for tests
and for a simulated device on the network.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

from ..acquisition.lsl_outlet import EmaOutlet
from ..model import FrameBlock

__all__ = ["OutletPublisher"]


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
