"""Export on a Dask distributed cluster: :func:`run_on_cluster`.

:func:`~emacap.export.corpus.export_corpus` with ``scheduler=`` hands the
utterances, in the same fixed chunks as its local pool, to
:func:`~emacap.export.corpus.export_utterance` on the cluster's workers. The
workers read the sources and write ``audio/``, ``ema/`` (and ``textgrid/``)
straight into the corpus folder, so the sources and the corpus must be on a
file system every worker sees under the same paths (``docs/scale.md``); only
the small per-utterance results (manifest entry, moments of the positions,
frame, notes: about 1.5 KB pickled) come back to the client. A bounded number of chunks
is in flight at a time, so neither the client nor the scheduler holds a task
per utterance of a large corpus.

Dask is the optional extra ``emacap[dask]``; nothing here is imported unless a
scheduler is given.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterator, Sequence
from typing import Any

from ..errors import UsageError
from .sources import Utterance

__all__ = ["CONNECT_TIMEOUT_S", "WINDOW_PER_THREAD", "run_on_cluster"]

#: Seconds to reach the scheduler before giving up: an address that does not
#: answer is an error at once, not a hang.
CONNECT_TIMEOUT_S = 5.0
#: Chunks in flight per worker thread: enough to keep every worker busy while
#: results travel back and the next chunks out (with 2, two workers idled 40% of
#: a 1900-utterance export: 23.6 s against 13.6 s with 8), few enough that the
#: scheduler never holds a task per utterance of a large corpus.
WINDOW_PER_THREAD = 8


def _client(scheduler: Any) -> tuple[Any, bool]:
    """A connected ``dask.distributed.Client`` and whether it is ours to close."""
    try:
        from dask.distributed import Client
    except ImportError:
        raise UsageError("scheduler: Dask is not installed; install the extra: "
                         "pip install 'emacap[dask]'") from None  # fmt: skip
    if not isinstance(scheduler, str):
        return scheduler, False  # a Client the caller made (a notebook's)
    from distributed.comm.addressing import get_address_host_port

    try:  # before a Client exists: a half-made one times out again in its __del__ (noise)
        get_address_host_port(scheduler)
    except ValueError as e:
        raise UsageError(f"scheduler: {scheduler!r} is not a scheduler address ({e}); give "
                         "tcp://HOST:PORT") from None  # fmt: skip
    try:
        client = Client(scheduler, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as e:
        reason = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise UsageError(f"scheduler: cannot reach a Dask scheduler at {scheduler} "
                         f"within {CONNECT_TIMEOUT_S:g} s ({reason})") from None  # fmt: skip
    return client, True


def _export_chunk(utts: Sequence[Utterance], settings: Any, out: str) -> list[dict[str, Any]]:
    """What a worker runs: :func:`export_utterance` on each of ``utts``."""
    from .corpus import export_utterance

    return [export_utterance(u, settings, out) for u in utts]


def _absolute(utt: Utterance) -> Utterance:
    """``utt`` with absolute paths: a worker's working folder is not the client's."""
    return dataclasses.replace(
        utt,
        path=os.path.abspath(utt.path),
        calibration=utt.calibration and os.path.abspath(utt.calibration),
        references=tuple(os.path.abspath(r) for r in utt.references),
        session_dir=utt.session_dir and os.path.abspath(utt.session_dir),
    )


def _as_given(result: dict[str, Any], utt: Utterance) -> dict[str, Any]:
    """A worker's result naming ``utt``'s source as the caller gave it, as the local
    pool's result does (the corpus is the same bytes wherever it ran)."""
    given, sent = utt.path, os.path.abspath(utt.path)
    if given == sent:
        return result
    if "entry" in result:
        result["entry"]["source"] = given
    if "skipped" in result:
        result["skipped"] = result["skipped"].replace(sent, given)
    return result


def run_on_cluster(
    utts: Sequence[Utterance], settings: Any, out: str | os.PathLike[str], scheduler: Any,
    chunk: int,
) -> Iterator[dict[str, Any]]:  # fmt: skip
    """Export ``utts`` on a Dask cluster; the results as their chunks finish.

    The scheduler is reached before this returns (the caller prepares ``out``
    only then, so an address that does not answer leaves it as it was); the
    work is submitted as the returned iterator is consumed.

    Parameters
    ----------
    utts : sequence of Utterance
    settings : ExportSettings
    out : path
        The corpus folder, with its subfolders made (on the shared file system).
    scheduler : str or dask.distributed.Client
        The scheduler's address (``tcp://host:8786``), or a connected client
        (left open).
    chunk : int
        Utterances per task.

    Returns
    -------
    iterator of dict
        :func:`~emacap.export.corpus.export_utterance`'s results, in the order
        the chunks finish (the caller puts them in id order).

    Raises
    ------
    UsageError
        Dask is not installed, or the scheduler cannot be reached (naming ``scheduler``).
    """
    client, own = _client(scheduler)
    return _results(client, own, utts, settings, out, chunk)


def _results(client: Any, own: bool, utts: Sequence[Utterance], settings: Any,
             out: str | os.PathLike[str], chunk: int) -> Iterator[dict[str, Any]]:  # fmt: skip
    try:
        from dask.distributed import as_completed

        target = os.path.abspath(out)
        chunks = [list(utts[i : i + chunk]) for i in range(0, len(utts), chunk)]
        window = max(4, WINDOW_PER_THREAD * sum(client.nthreads().values()))
        queue = iter(chunks)
        given: dict[str, list[Utterance]] = {}

        def submit() -> Any:
            part = next(queue, None)
            if part is None:
                return None
            f = client.submit(_export_chunk, [_absolute(u) for u in part], settings, target,
                              pure=False)  # fmt: skip
            given[f.key] = part
            return f

        first = [f for f in (submit() for _ in range(window)) if f is not None]
        running = as_completed(first, loop=client.loop)
        for f in running:
            results = f.result()  # a worker's UsageError is raised here, as locally
            part = given.pop(f.key)
            f.release()
            more = submit()
            if more is not None:
                running.add(more)
            yield from (_as_given(r, u) for r, u in zip(results, part, strict=True))
    finally:
        if own:
            client.close()
