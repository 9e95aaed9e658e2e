"""Per-coordinate moments of landmark positions, merged exactly in a fixed order:
the corpus's ``stats.json`` and the checks that recompute it."""

from __future__ import annotations

import numpy as np

__all__ = ["Moments"]


class Moments:
    """Count, mean and sum of squared deviations per landmark coordinate, over finite
    values; merged in a fixed order (Chan et al.), so the stats are reproducible."""

    def __init__(self, n: np.ndarray, mean: np.ndarray, m2: np.ndarray) -> None:
        self.n, self.mean, self.m2 = n, mean, m2

    @classmethod
    def of(cls, ema: np.ndarray) -> Moments:
        """Of ``(n_frames, L, 3)`` positions (NaN = missing)."""
        x = ema.astype(np.float64)
        ok = np.isfinite(x)
        n = ok.sum(axis=0)
        mean = np.where(ok, x, 0.0).sum(axis=0) / np.maximum(n, 1)
        m2 = np.where(ok, (x - mean) ** 2, 0.0).sum(axis=0)
        return cls(n, mean, m2)

    @classmethod
    def empty(cls, shape: tuple[int, ...]) -> Moments:
        return cls(np.zeros(shape, np.int64), np.zeros(shape), np.zeros(shape))

    def merge(self, other: Moments) -> Moments:
        n = self.n + other.n
        d = other.mean - self.mean
        w = np.divide(other.n, n, out=np.zeros(n.shape), where=n > 0)
        return Moments(n, self.mean + d * w, self.m2 + other.m2 + d * d * self.n * w)

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.divide(self.m2, self.n, out=np.full(self.n.shape, np.nan), where=self.n > 0))
