"""Sync: map EMA frames (seq) onto audio sample positions, from sync pulses or host timestamps.

* :class:`ClockModel` (from :mod:`emacap.clock_model`), the piecewise-linear seq ↔ audio-sample map,
  and :mod:`.clock`, where its segments start;
* :mod:`.pulses` — sub-sample leading-edge detection and edge ↔ pulse-frame matching;
* :mod:`.hosttime` — the fallback through host monotonic time (dejittered);
* :mod:`.device` — audio the articulograph recorded itself (an AG501's mono ``.wav``):
  the device-locked map, its length figures and flags;
* :mod:`.robust` — Huber line fits;
* :mod:`.quality` — figures and QA flags;
* :mod:`.align` — :func:`synchronize` and :func:`synchronize_recording`, which put
  these together through the phases of :mod:`.synchronizer`;
* :mod:`.overflow` — audio overflows: which lost nothing, where to cut at the others;
* :mod:`.segments` — one clock segment per method (pulses, one pulse, host time);
* :mod:`.result` — :class:`SyncResult`, what :func:`synchronize` returns;
* :mod:`.steps` — where pulses step off their line (an unflagged clock jump);
* :mod:`.resample` — EMA onto audio-aligned frame grids, audio 48 → 16 kHz.

The sync-pulse convention is in ``docs/sync.md``.
"""

from ..clock_model import ClockModel, ClockSegment
from .align import sync_channel_samples, synchronize, synchronize_recording
from .device import device_sync
from .hosttime import HostStamps, dejitter_ns
from .pulses import EdgeSet, SyncChannelError, detect_edges
from .quality import SyncQuality
from .resample import frame_grid, resample_audio, resample_frames
from .result import MatchedPulses, SyncResult

__all__ = [
    "ClockModel",
    "ClockSegment",
    "EdgeSet",
    "HostStamps",
    "MatchedPulses",
    "SyncChannelError",
    "SyncQuality",
    "SyncResult",
    "dejitter_ns",
    "device_sync",
    "detect_edges",
    "frame_grid",
    "resample_audio",
    "resample_frames",
    "sync_channel_samples",
    "synchronize",
    "synchronize_recording",
]
