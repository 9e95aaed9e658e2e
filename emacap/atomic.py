"""Atomic file output: a reader never sees half a file, a failed write leaves the old one.

Every writer of emacap goes through here (formats, JSON records, figures, layouts,
corpora): the data goes to a temporary file beside the target, which replaces
the target by ``os.replace`` only once it is complete.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Union

PathLike = Union[str, "os.PathLike[str]"]

__all__ = ["PathLike", "atomic_path", "atomic_output", "write_text_atomic"]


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


def write_text_atomic(path: PathLike, text: str, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_output(path) as f:
        f.write(text.encode(encoding))
