"""One BLAS thread for the calibration kernels, safely shared between threads.

The low-pass filter (:class:`~emacap.calibration.filters._BlockFilter`) issues
thousands of mid-size matrix products. With OpenBLAS's default threads each is
a fork/join whose workers spin when the other core is busy: head correction ran
4x slower beside one busy loop on a 2-core machine than on one thread. The
kernels therefore run inside :func:`one_blas_thread`.

The BLAS thread count of OpenBLAS (pthreads build, as numpy's wheels) is one
setting for the whole process, and threadpoolctl lets only one Python thread at
a time change it (the others' calls do nothing). So the limit is
reference-counted and always set and restored from one thread of its own: the
first caller to enter sets one thread, the last to leave restores what was
there, however many threads enter and leave, in any order. While any caller is
inside, every BLAS call of the process runs on one thread. A limit the
application itself holds through threadpoolctl takes precedence.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Any

__all__ = ["one_blas_thread"]

_lock = threading.Lock()
_depth = 0
_state: dict[str, Any] = {}


def _on_control_thread(fn: Callable[[], None]) -> None:
    """Run ``fn`` on the one thread that sets and restores the limit."""
    pool = _state.get("pool")
    if pool is None:
        pool = _state["pool"] = ThreadPoolExecutor(1, thread_name_prefix="emacap-blas-limit")
    pool.submit(fn).result()


def _limit() -> None:
    if "controller" not in _state:
        from threadpoolctl import ThreadpoolController

        # Found once (about 2 ms: it walks the loaded libraries); numpy's and
        # scipy's BLAS are loaded by the time a kernel runs.
        _state["controller"] = ThreadpoolController()
    limiter = _state["controller"].limit(limits=1, user_api="blas")
    limiter.__enter__()  # this thread holds threadpoolctl's control until __exit__
    _state["limiter"] = limiter


def _restore() -> None:
    _state.pop("limiter").__exit__(None, None, None)


def _after_fork() -> None:
    """A forked child has none of its parent's threads: the control thread is gone
    (work sent to it would wait forever) and the lock may be held. Start afresh;
    the child's BLAS keeps whatever count it was forked with until it limits anew."""
    global _lock, _depth
    _lock = threading.Lock()
    _depth = 0
    _state.pop("pool", None)
    _state.pop("limiter", None)


os.register_at_fork(after_in_child=_after_fork)


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """Run the block with BLAS limited to one thread (re-entrant, thread-safe)."""
    global _depth
    with _lock:
        if _depth == 0:
            _on_control_thread(_limit)
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0:
                _on_control_thread(_restore)
