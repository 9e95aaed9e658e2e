"""A fixed-size ring of a stream's most recent rows."""

from __future__ import annotations

import numpy as np

__all__ = ["RowRing"]


class RowRing:
    """The last ``size`` rows of an ``(n, *shape)`` stream, in a fixed array (no
    allocation per block): what the live QA and the live view keep of the recent past."""

    def __init__(self, size: int, shape: tuple[int, ...], dtype: type, fill: object) -> None:
        self.data: np.ndarray = np.full((size, *shape), fill, dtype)
        self.count = 0

    def extend(self, rows: np.ndarray) -> None:
        size = len(self.data)
        rows = rows[-size:]
        at = self.count % size
        first = min(len(rows), size - at)
        self.data[at:at + first] = rows[:first]
        self.data[:len(rows) - first] = rows[first:]
        self.count += len(rows)

    def ordered(self) -> np.ndarray:
        """The rows held, oldest first."""
        size = len(self.data)
        if self.count < size:
            return self.data[: self.count]
        return np.roll(self.data, -(self.count % size), axis=0)
