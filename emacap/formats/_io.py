"""Shared file plumbing of the format writers: atomic whole-file output and the
life cycle (flush, close, context manager) of the incremental writers."""

from __future__ import annotations

import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Union

from ..errors import FormatError, UsageError

PathLike = Union[str, "os.PathLike[str]"]


def _new_temp_file(p: Path) -> str:
    """Create an empty file beside ``p`` with the permissions a plain ``open`` would give.

    ``tempfile.mkstemp`` makes files 0600, and ``os.replace`` keeps that: the
    session files would be unreadable to the rest of the lab group. Mode 0666
    here is narrowed by the user's umask, as for any new file.
    """
    for _ in range(100):
        tmp = str(p.parent / f".{p.name}.{secrets.token_hex(4)}.tmp")
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        except FileExistsError:
            continue
        return tmp
    raise FileExistsError(f"no free temporary name beside {p}")


@contextmanager
def atomic_path(path: PathLike) -> Iterator[Path]:
    """A temporary path beside ``path`` that replaces it once the block succeeds.

    A reader never sees a half-written file, and a failed write leaves the old
    file (if any) untouched.
    """
    p = Path(path)
    tmp = _new_temp_file(p)
    try:
        yield Path(tmp)
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


@contextmanager
def atomic_output(path: PathLike) -> Iterator[IO[bytes]]:
    """A binary file that replaces ``path`` only once it is completely written."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        yield f


class IncrementalWriter:
    """Base of the append-as-you-go writers (:class:`~emacap.formats.pos.PosWriter`,
    :class:`~emacap.formats.wav.WavWriter`).

    A subclass sets ``self.path``, ``self.n_samples`` and ``self._file`` (any
    object with ``flush()`` and ``close()``) and implements ``_write``.
    """

    path: Path
    n_samples: int
    _file: Any

    def _write(self, data: Any) -> int:
        """Append ``data``; return the number of samples written."""
        raise NotImplementedError

    def write(self, data: Any) -> None:
        if self._file is None:
            raise UsageError(f"{type(self).__name__}({self.path}): already closed")
        self.n_samples += self._write(data)

    def flush(self) -> None:
        """Hand what was written to the operating system, so readers see it."""
        if self._file is not None:
            self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    @property
    def closed(self) -> bool:
        return self._file is None

    def __enter__(self) -> Any:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def parse_floats(
    tokens: list[str] | list[bytes], count: int, what: str, path: PathLike, offset: int
) -> list[float]:
    """Exactly ``count`` numbers from text tokens, or a :class:`FormatError` saying ``what``."""
    try:
        if len(tokens) != count:
            raise ValueError
        return [float(t) for t in tokens]
    except ValueError:
        raise FormatError(f"{what}: expected {count} numbers", path, offset) from None
