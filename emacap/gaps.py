"""Lost frames become NaN frames at their own ``seq``, so no later frame moves.

A device that loses frames (a dropped USB packet, an NDI Wave MeasId that skips
105 → 107) delivers ``seq`` with holes. Writing the frames it did deliver back to
back would shift every later frame earlier by the lost time. :class:`GapFiller`
is the one place that closes those holes, for capture, simulate, convert and
replay alike: every missing ``seq`` gets a frame whose positions, angles and rms
are NaN (the documented "not tracked" convention), whose device time is
interpolated on the neighbours' line, whose host time is 0 (unknown), and whose
flags are :attr:`~emacap.model.FrameFlag.GAP_BEFORE` on the first delivered frame
after the hole. A ``seq`` that goes back (a device restart) is kept as is: there is
nothing to fill, and the sync model splits there.
"""

from __future__ import annotations

import numpy as np

from .errors import UsageError
from .model import FrameBlock, FrameFlag

__all__ = ["GapFiller", "fill_gaps"]


class GapFiller:
    """Fills seq holes block by block, including holes between blocks.

    Parameters
    ----------
    expected_seq:
        The ``seq`` the first frame should have (e.g. 0 for a file that must start at
        sample 0); ``None`` takes the first frame's ``seq``.
    max_fill:
        The largest hole, in frames, filled at once. A bigger jump forward is a
        ``UsageError`` naming ``max_fill``: a corrupt counter must not make
        gigabytes of NaN.

    Attributes
    ----------
    filled : int
        Frames inserted so far.
    """

    def __init__(self, expected_seq: int | None = None, max_fill: int = 10_000_000) -> None:
        self.next_seq = expected_seq
        self.max_fill = int(max_fill)
        self.filled = 0
        #: the last frame's (seq, device time): a hole between two blocks is
        #: interpolated between it and the next block's first frame
        self._last: tuple[int, int] | None = None

    def __call__(self, block: FrameBlock) -> FrameBlock:
        """``block`` with a NaN frame at every ``seq`` missing before or inside it."""
        n = len(block)
        if n == 0:
            return block
        seq = block.seq
        prev = np.empty(n, np.int64)
        prev[0] = seq[0] - 1 if self.next_seq is None else self.next_seq - 1
        prev[1:] = seq[:-1]
        missing = np.where(seq > prev + 1, seq - prev - 1, 0)
        self.next_seq = int(seq[-1]) + 1
        last, self._last = self._last, (int(seq[-1]), int(block.device_time_ns[-1]))
        total = int(missing.sum())
        if total == 0:
            return block
        if int(missing.max()) > self.max_fill:
            i = int(np.argmax(missing))
            raise UsageError(
                f"max_fill: seq jumps by {int(missing[i]) + 1} frames before seq {int(seq[i])}, "
                f"more than max_fill={self.max_fill}"
            )
        self.filled += total
        return _expand(block, prev, missing, total, last)


def _expand(block: FrameBlock, prev: np.ndarray, missing: np.ndarray, total: int,
            last: tuple[int, int] | None = None) -> FrameBlock:  # fmt: skip
    n, ch = len(block), block.n_channels
    m = n + total
    # Delivered frame i lands after the holes before it.
    at = np.arange(n) + np.cumsum(missing)
    hole = np.ones(m, bool)
    hole[at] = False
    out_seq = np.empty(m, np.int64)
    out_seq[at] = block.seq
    # A hole's seqs count up from the frame before it.
    starts = np.flatnonzero(missing)
    for i in starts:  # one slice per hole, not per frame
        k = int(missing[i])
        out_seq[at[i] - k : at[i]] = np.arange(prev[i] + 1, prev[i] + 1 + k)
    dev = np.empty(m, np.int64)
    dev[at] = block.device_time_ns
    known_seq, known_dev = block.seq, block.device_time_ns.astype(np.float64)
    if last is not None and last[0] < int(block.seq[0]):
        known_seq = np.concatenate([[last[0]], known_seq])
        known_dev = np.concatenate([[float(last[1])], known_dev])
    if len(known_seq) >= 2 and np.all(np.diff(known_seq) > 0):
        dev[hole] = np.round(np.interp(out_seq[hole], known_seq, known_dev)).astype(np.int64)
    else:
        dev[hole] = 0
    host = np.zeros(m, np.int64)
    host[at] = block.host_time_ns
    flags = np.zeros(m, np.uint16)
    flags[at] = block.flags
    flags[at[starts]] |= np.uint16(FrameFlag.GAP_BEFORE)

    def spread(a: np.ndarray, fill: float) -> np.ndarray:
        o = np.full((m, *a.shape[1:]), fill, a.dtype)
        o[at] = a
        return o

    return FrameBlock(
        seq=out_seq,
        device_time_ns=dev,
        host_time_ns=host,
        positions=spread(block.positions, np.nan),
        angles=spread(block.angles, np.nan),
        rms=spread(block.rms, np.nan),
        flags=flags,
        extra=spread(block.extra, 0.0) if block.extra is not None else np.zeros((m, ch), np.float32),
    )


def fill_gaps(block: FrameBlock, expected_seq: int | None = None) -> FrameBlock:
    """A whole recording's frames with every seq hole filled (see :class:`GapFiller`)."""
    return GapFiller(expected_seq)(block)
