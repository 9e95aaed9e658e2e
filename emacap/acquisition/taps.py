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

A tap made with ``batch_s > 0`` wakes at most every ``batch_s`` instead of at
every block: its worker takes what has queued since, joins each stream's
blocks into one (:func:`join_frames`, :func:`join_audio`) and hands that over.
A wakeup and a hook call per block cost more than the work of a small block
(a 250 Hz device and 48 kHz audio bring about 150 blocks a second), so a tap
whose work is vectorized over the frames does the same work for a fraction of
the cost, at the price of up to ``batch_s`` more latency.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import queue
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from ..errors import UsageError
from ..model import AudioBlock, FrameBlock

__all__ = ["Tap", "TapDrops", "join_audio", "join_frames"]

log = logging.getLogger(__name__)

_Item = FrameBlock | AudioBlock | None  # None: the worker's stop sentinel
_B = TypeVar("_B", FrameBlock, AudioBlock)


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
    batch_s:
        0 (default): the worker handles each block as it comes. Above 0: the
        worker wakes at most every ``batch_s`` seconds and hands the hooks each
        stream's blocks of that time joined (see the module docstring); the
        order within each stream is kept, not between frames and audio.

    The worker starts at construction and stops at :meth:`close`.
    """

    def __init__(self, name: str = "tap", max_blocks: int = 512, *, batch_s: float = 0.0) -> None:
        if max_blocks < 1:
            raise UsageError(f"max_blocks={max_blocks}: must be >= 1")
        if not (math.isfinite(batch_s) and batch_s >= 0):
            raise UsageError(f"batch_s={batch_s}: must be a duration >= 0")
        self.name = name
        self.batch_s = float(batch_s)
        self._closing = threading.Event()  # wakes a batching worker at close()
        self._in_hand = 0  # blocks the worker has taken off the queue and not yet handled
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
        """Blocks queued or taken by the worker and not yet handled (approximate)."""
        return self._queue.qsize() + self._in_hand

    def close(self, timeout: float | None = 10.0) -> None:
        """Stop taking blocks, let the worker handle those queued, then join it.

        Calls :meth:`on_close` in the worker thread after the last block. Blocks
        still queued after ``timeout`` seconds are lost with the worker (a daemon
        thread); the call itself never raises what the tap raised.
        """
        if self._closed:
            return
        self._closed = True
        self._closing.set()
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
            items = [self._queue.get()]
            self._in_hand = 1
            if self.batch_s > 0 and items[0] is not None:
                # sleep on the close event, not on the queue: a put wakes no one
                self._closing.wait(self.batch_s)
                items += self._drain()
                self._in_hand = len(items)
            stop = None in items
            for hook, block in self._batches([b for b in items if b is not None]):
                self._call(hook, block)
            self._in_hand = 0
            if stop:
                self._call(self.on_close)
                return

    def _drain(self) -> list[_Item]:
        """What has queued, up to the stop sentinel (what a racing put left behind it
        is :meth:`close`'s to count)."""
        out: list[_Item] = []
        while not out or out[-1] is not None:
            try:
                out.append(self._queue.get_nowait())
            except queue.Empty:
                break
            self._in_hand += 1
        return out

    def _batches(self, items: list[FrameBlock | AudioBlock],
                 ) -> Iterator[tuple[Callable[..., None], FrameBlock | AudioBlock]]:
        """The hooks to call on ``items``: each block as it is, or, batching, each
        stream's blocks joined."""
        if self.batch_s == 0 or len(items) < 2:
            for b in items:
                yield (self.on_frames if isinstance(b, FrameBlock) else self.on_audio), b
            return
        for b in join_frames([b for b in items if isinstance(b, FrameBlock)]):
            yield self.on_frames, b
        for a in join_audio([b for b in items if isinstance(b, AudioBlock)]):
            yield self.on_audio, a

    def _call(self, hook: Callable[..., None], *args: object) -> None:
        try:
            hook(*args)
        except Exception as e:  # noqa: BLE001 - a tap's failure must not reach the pipeline
            self.errors += 1
            self.last_error = e
            if self.errors == 1:
                log.warning("tap %s: %s: %s (further errors are counted, not logged)",
                            self.name, type(e).__name__, e)


def _runs(blocks: Sequence[_B], joins: Callable[[_B, _B], bool]) -> Iterator[list[_B]]:
    """``blocks`` cut into runs, a new run wherever a block does not join the one before."""
    run: list[_B] = []
    for b in blocks:
        if run and not joins(run[-1], b):
            yield run
            run = []
        run.append(b)
    if run:
        yield run


def _frames_join(a: FrameBlock, b: FrameBlock) -> bool:
    return a.n_channels == b.n_channels


def join_frames(blocks: Sequence[FrameBlock]) -> list[FrameBlock]:
    """Frame blocks in order, as few blocks as their channel counts allow (a block of
    one count per run; seq is kept as it is, holes included)."""
    return [r[0] if len(r) == 1 else FrameBlock.concat(r) for r in _runs(blocks, _frames_join)]


def _audio_joins(a: AudioBlock, b: AudioBlock) -> bool:
    return (b.first_sample == a.first_sample + len(a) and not b.overflow
            and b.rate_hz == a.rate_hz and b.n_channels == a.n_channels)


def join_audio(blocks: Sequence[AudioBlock]) -> list[AudioBlock]:
    """Audio blocks in order, as few as the stream allows: blocks that follow on
    sample for sample (no overflow between them, same rate and channels) become one,
    with the stamps of its first block."""
    return [r[0] if len(r) == 1 else
            dataclasses.replace(r[0], samples=np.concatenate([b.samples for b in r]))
            for r in _runs(blocks, _audio_joins)]  # fmt: skip
