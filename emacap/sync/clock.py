"""Where a trial's clock segments start: the frames at which the EMA clock jumps
or the device reconnected. Each segment gets its own line of the
:class:`~emacap.clock_model.ClockModel`."""

from __future__ import annotations

from collections.abc import Sequence
from itertools import pairwise

import numpy as np

from ..errors import SyncError

__all__ = ["device_time_jumps", "segment_ranges", "split_points"]


def split_points(seq: np.ndarray, flags: np.ndarray | None, split_mask: int) -> list[int]:
    """Indices into ``seq`` where a new clock segment starts (always including 0).

    Parameters
    ----------
    seq : (n,) int64
        Strictly increasing frame counters.
    flags : (n,) uint16 or None
        :class:`~emacap.model.FrameFlag` bits; frames with any bit of
        ``split_mask`` set start a new segment.
    """
    if len(seq) and np.any(np.diff(seq) <= 0):
        bad = int(np.flatnonzero(np.diff(seq) <= 0)[0]) + 1
        raise SyncError(f"seq not strictly increasing at frame {bad} (seq {int(seq[bad])})")
    if flags is None or not split_mask:
        return [0]
    cuts = np.flatnonzero((flags.astype(np.int64) & split_mask) != 0)
    return sorted({0, *(int(c) for c in cuts if c > 0)})


def device_time_jumps(
    seq: np.ndarray, device_time_ns: np.ndarray, frame_rate_hz: float, tolerance_s: float = 1e-3
) -> list[int]:
    """Indices of frames whose device clock jumped relative to their seq.

    Between consecutive frames the device clock should advance by
    ``Δseq / frame_rate_hz``; a frame where it is off by more than
    ``tolerance_s`` starts a new clock segment (for streams whose backend did
    not flag ``CLOCK_JUMP`` itself). Device times derived from seq (``.pos``
    files) never jump.
    """
    if len(seq) < 2:
        return []
    expected = np.diff(seq).astype(np.float64) * (1e9 / frame_rate_hz)
    off = np.abs(np.diff(device_time_ns).astype(np.float64) - expected)
    return [int(i) + 1 for i in np.flatnonzero(off > tolerance_s * 1e9)]


def segment_ranges(seq: np.ndarray, starts: Sequence[int]) -> list[tuple[int, int]]:
    """``(seq_start, seq_end)`` per segment from frame indices where segments start.

    The last segment ends one past the last frame; each other one where the next starts.
    """
    bounds = [int(seq[i]) for i in starts] + [int(seq[-1]) + 1]
    return list(pairwise(bounds))
