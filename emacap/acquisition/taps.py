"""Live taps: consumers of the recording pipeline that must never slow it down.

The live pipeline (device reader, audio callback, writer) hands every block it
stores to each tap through :meth:`Tap.put_frames` and :meth:`Tap.put_audio`.
Those calls never block and never raise: a block goes into the tap's bounded
queue, or, if the queue is full, it is dropped and counted
(:attr:`Tap.dropped`). Each tap has its own worker thread that takes blocks off
the queue and calls :meth:`Tap.on_frames` / :meth:`Tap.on_audio`; an exception
there is recorded (:attr:`Tap.errors`, :attr:`Tap.last_error`) and logged once,
and the worker goes on with the next block. So a slow tap loses blocks, a broken
one loses its own output, and neither touches the recording or the other taps.

Taps share the blocks they are given with the writer and with each other: they
must treat them as read-only (and the pipeline must not change a block after
handing it out).
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass

from ..errors import UsageError
from ..model import AudioBlock, FrameBlock

__all__ = ["Tap", "TapDrops"]

log = logging.getLogger(__name__)

_Item = FrameBlock | AudioBlock | None  # None: the worker's stop sentinel


@dataclass(frozen=True)
class TapDrops:
    """What a tap lost because its queue was full or it was closed."""

    frame_blocks: int = 0
    frames: int = 0  #: EMA frames
    audio_blocks: int = 0
    audio_samples: int = 0  #: audio sample frames (all channels of one instant count once)

    @property
    def any(self) -> bool:
        return bool(self.frame_blocks or self.audio_blocks)


class Tap:
    """A bounded queue and a worker thread; subclasses override the ``on_*`` hooks.

    Parameters
    ----------
    name:
        Names the worker thread and the tap in logs.
    max_blocks:
        Blocks the queue holds (frames and audio together) before ``put_*``
        drops. At 250 Hz in blocks of 5 frames and 48 kHz audio in blocks of
        1024 samples, about 100 blocks arrive per second.

    The worker starts at construction and stops at :meth:`close`.
    """

    def __init__(self, name: str = "tap", max_blocks: int = 512) -> None:
        if max_blocks < 1:
            raise UsageError(f"max_blocks={max_blocks}: must be >= 1")
        self.name = name
        self._queue: queue.Queue[_Item] = queue.Queue(max_blocks)
        self._counts = threading.Lock()
        self._drops = TapDrops()
        self._closed = False
        self.errors = 0
        self.last_error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=f"tap-{name}", daemon=True)
        self._thread.start()

    # --- the pipeline's side: never blocks, never raises ----------------
    def put_frames(self, block: FrameBlock) -> bool:
        """Queue a frame block for the worker; False if it was dropped (counted)."""
        return self._put(block)

    def put_audio(self, block: AudioBlock) -> bool:
        """Queue an audio block for the worker; False if it was dropped (counted)."""
        return self._put(block)

    def _put(self, block: FrameBlock | AudioBlock) -> bool:
        if not self._closed:
            try:
                self._queue.put_nowait(block)
                return True
            except queue.Full:
                pass
        self._count_drop(block)
        return False

    def _count_drop(self, block: FrameBlock | AudioBlock) -> None:
        with self._counts:
            d = self._drops
            if isinstance(block, FrameBlock):
                self._drops = TapDrops(d.frame_blocks + 1, d.frames + len(block),
                                       d.audio_blocks, d.audio_samples)
            else:
                self._drops = TapDrops(d.frame_blocks, d.frames, d.audio_blocks + 1,
                                       d.audio_samples + len(block))

    @property
    def dropped(self) -> TapDrops:
        """Blocks and frames/samples not delivered to this tap so far."""
        with self._counts:
            return self._drops

    @property
    def pending(self) -> int:
        """Blocks queued and not yet handled (approximate)."""
        return self._queue.qsize()

    def close(self, timeout: float | None = 10.0) -> None:
        """Stop taking blocks, let the worker handle those queued, then join it.

        Calls :meth:`on_close` in the worker thread after the last block. Blocks
        still queued after ``timeout`` seconds are lost with the worker (a daemon
        thread); the call itself never raises what the tap raised.
        """
        if self._closed:
            return
        self._closed = True
        try:
            self._queue.put(None, timeout=timeout)
        except queue.Full:
            log.warning("tap %s: still busy after %s s; not waiting for it", self.name, timeout)
            return
        self._thread.join(timeout)
        if self._thread.is_alive():
            log.warning("tap %s: still busy after %s s; not waiting for it", self.name, timeout)
            return
        # a put racing with close can land behind the stop sentinel: never handled
        while True:
            try:
                late = self._queue.get_nowait()
            except queue.Empty:
                return
            if late is not None:
                self._count_drop(late)

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> Tap:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- the worker's side ---------------------------------------------
    def on_frames(self, block: FrameBlock) -> None:
        """Handle one frame block (in the worker thread)."""

    def on_audio(self, block: AudioBlock) -> None:
        """Handle one audio block (in the worker thread)."""

    def on_close(self) -> None:
        """Release what the tap holds (in the worker thread, after the last block)."""

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                self._call(self.on_close)
                return
            if isinstance(item, FrameBlock):
                self._call(self.on_frames, item)
            else:
                self._call(self.on_audio, item)

    def _call(self, hook: Callable[..., None], *args: object) -> None:
        try:
            hook(*args)
        except Exception as e:  # noqa: BLE001 - a tap's failure must not reach the pipeline
            self.errors += 1
            self.last_error = e
            if self.errors == 1:
                log.warning("tap %s: %s: %s (further errors are counted, not logged)",
                            self.name, type(e).__name__, e)
