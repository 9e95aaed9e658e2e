"""An export's per-item work on this machine: in this process, or in a process pool."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any, TypeVar

__all__ = ["ordered_map"]

R = TypeVar("R")
Wrap = Callable[[Iterable[Any], int], Iterable[Any]]


def ordered_map(fn: Callable[..., R], columns: Sequence[Sequence[Any]], workers: int, chunk: int,
                wrap: Wrap | None = None) -> list[R]:  # fmt: skip
    """``fn(*row)`` for every row of ``columns`` (equal-length argument lists), in order.

    In this process when ``workers <= 1`` or there is one row, else in a pool of
    ``workers`` processes, ``chunk`` rows per task (``fn`` and its arguments must
    pickle). ``wrap(results, total)`` wraps the iterator of results (a progress bar).
    """
    n = len(columns[0]) if columns else 0
    if workers <= 1 or n <= 1:
        results: Iterable[R] = map(fn, *columns)
        return list(wrap(results, n) if wrap else results)
    with ProcessPoolExecutor(max_workers=workers) as pool:
        results = pool.map(fn, *columns, chunksize=chunk)
        return list(wrap(results, n) if wrap else results)
