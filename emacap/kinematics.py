"""Sensor speed from positions, shared by ``emacap info`` and the QA report.

A difference over ``k`` frames estimates speed with noise σ·√2·rate/k per axis,
so the span must be set in time, not frames: at 1250 Hz a frame-to-frame speed of
a still sensor with σ = 0.15 mm noise already reaches hundreds of mm/s.
"""

from __future__ import annotations

import numpy as np

__all__ = ["span_frames", "speed"]


def span_frames(rate_hz: float, span_s: float) -> int:
    """Frames in a difference span of ``span_s`` seconds at ``rate_hz`` (at least 1)."""
    return max(1, round(span_s * rate_hz))


def speed(positions: np.ndarray, rate_hz: float, span: int) -> np.ndarray:
    """3-D speed in mm/s from the difference over ``span`` frames.

    Parameters
    ----------
    positions : (n, ..., 3) float
        Positions in mm, any frame; NaN where untracked.
    rate_hz : float
        Frame rate, Hz.
    span : int
        Frames between the two positions differenced (see :func:`span_frames`).

    Returns
    -------
    (n - span, ...) float64
        Speed between frame ``i`` and ``i + span``, mm/s; NaN where either is untracked.
    """
    p = np.asarray(positions, np.float64)
    if p.shape[0] <= span:
        return np.zeros((0, *p.shape[1:-1]))
    return np.linalg.norm(p[span:] - p[:-span], axis=-1) * (rate_hz / span)
