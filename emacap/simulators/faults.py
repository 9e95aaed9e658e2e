"""Fault injection: sensor dropouts, a loose sensor, dropped frames, corrupted bytes.

Frame-level faults are applied by :class:`~emacap.simulators.engine.EmaSimulator`
with the helpers here and recorded as :class:`FaultEvent` s in the ground truth;
byte-level faults (:func:`corrupt_bytes`) and disconnects are applied by the
transport servers, which read their settings from
:class:`~emacap.simulators.config.FaultConfig`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

__all__ = ["FaultEvent", "corrupt_bytes", "dropout_mask", "loose_offset", "LOOSE_RAMP_S"]

LOOSE_RAMP_S = 0.2  # a loose sensor slides to its new place over this long


@dataclass(frozen=True)
class FaultEvent:
    """One injected fault.

    Attributes
    ----------
    kind:
        ``"dropout"``, ``"dropped_frame"``, ``"loose_sensor"`` or ``"clock_jump"``.
    seq:
        The frame it starts at.
    time_s:
        Device time of that frame, s.
    channel:
        The affected channel's name (``None`` for whole-frame faults).
    details:
        Kind-specific values: dropout ``frames`` and ``mode``; loose sensor
        ``shift_mm`` and ``direction`` (head frame); clock jump ``jump_ms``.
    """

    kind: str
    seq: int
    time_s: float
    channel: str | None = None
    details: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def dropout_mask(
    rng: np.random.Generator, n: int, n_channels: int, rate: float, mean_frames: float,
    carry: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int, int]]]:  # fmt: skip
    """Dropout bursts over ``n`` frames.

    Parameters
    ----------
    rng:
        Draws the burst starts and lengths.
    rate:
        Per sensor and frame, the chance a burst starts.
    mean_frames:
        Mean burst length (geometric), frames.
    carry : (n_channels,) int64
        Frames of bursts still running from the previous block.

    Returns
    -------
    mask : (n, n_channels) bool
        True where the sensor is out.
    carry : (n_channels,) int64
        Frames still running into the next block.
    starts : list of (frame, channel, length)
        The bursts that started in this block.
    """
    starts = rng.random((n, n_channels)) < rate
    lengths = rng.geometric(1.0 / mean_frames, size=(n, n_channels))
    frame = np.arange(n)[:, None]
    end = np.where(starts, frame + lengths, 0)
    end[0] = np.maximum(end[0], carry)
    reach = np.maximum.accumulate(end, axis=0)
    mask = reach > frame
    new_carry = np.maximum(reach[-1] - n, 0).astype(np.int64)
    i, c = np.nonzero(starts)
    return (
        mask,
        new_carry,
        [(int(a), int(b), int(lengths[a, b])) for a, b in zip(i, c, strict=True)],
    )


def loose_offset(
    k: np.ndarray, start_k: int, rate_hz: float, shift_mm: float, direction: np.ndarray
) -> np.ndarray:
    """Head-frame displacement (n, 3) mm of a sensor coming loose at frame ``start_k``.

    It slides ``shift_mm`` along ``direction`` (unit (3,)) with a smoothstep over
    :data:`LOOSE_RAMP_S`, and stays there.
    """
    u = np.clip((np.asarray(k) - start_k) / (LOOSE_RAMP_S * rate_hz), 0.0, 1.0)
    s = u * u * (3 - 2 * u)
    return (shift_mm * s)[:, None] * direction[None, :]


def corrupt_bytes(data: bytes, rate: float, rng: np.random.Generator) -> bytes:
    """``data`` with random byte faults, for testing decoders' resynchronisation.

    Each byte, with probability ``rate``, is hit by one of three equally likely
    faults: a flipped bit, a random byte inserted before it, or its deletion.

    Parameters
    ----------
    data:
        The bytes on the wire.
    rate:
        Per-byte fault probability, 0 … 1.
    rng:
        Random generator (seed it for reproducible corruption).
    """
    if rate <= 0 or not data:
        return bytes(data)
    arr = np.frombuffer(data, dtype=np.uint8)
    hit = np.flatnonzero(rng.random(len(arr)) < rate)
    if len(hit) == 0:
        return bytes(data)
    kinds = rng.integers(0, 3, len(hit))
    out = arr.copy()
    flips = hit[kinds == 0]
    out[flips] ^= (1 << rng.integers(0, 8, len(flips))).astype(np.uint8)
    keep = np.ones(len(arr), bool)
    keep[hit[kinds == 2]] = False
    inserts = hit[kinds == 1]
    # Inserting before position i: place the new bytes with np.insert on the kept array.
    positions = np.cumsum(keep)[inserts] - keep[inserts]
    new = rng.integers(0, 256, len(inserts)).astype(np.uint8)
    return bytes(np.insert(out[keep], positions, new))
