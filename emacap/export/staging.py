"""An export's output folder is written beside it and swapped in at the end.

:func:`staged` gives a temporary folder beside ``out`` (same file system); the
corpus, dataset or BIDS tree is written into it, and only when all of it is
there does :func:`swap_in` put it in place of ``out``: the old folder (if any)
is renamed aside, the new one renamed to ``out``, the old one removed. A failed
or interrupted export leaves ``out`` exactly as it was (the temporary folder is
removed; one left by a SIGKILL is a dot-folder beside ``out``,
``.NAME.XXXX.tmp``), and a re-export holds only its own files.

Each writer decides first, with its own check, whether ``out`` may be replaced
at all: a folder that is not one of its own (no ``corpus.json``, no
``dataset_dict.json``, no ``dataset_description.json``) is never replaced, not
even with ``force``.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["holds_files", "staged", "swap_in"]


def holds_files(folder: Path) -> bool:
    """Whether ``folder`` holds any file (empty subfolders are nothing to lose)."""
    return folder.is_dir() and any(not p.is_dir() for p in folder.rglob("*"))


@contextmanager
def staged(out: Path) -> Iterator[Path]:
    """A new temporary folder beside ``out``, removed afterwards whatever happens
    (after :func:`swap_in` it holds only the old ``out``).

    It gets the permissions of the folder it is in (``mkdtemp``'s are 0700):
    Dask workers running as another lab account write into it, and the swapped-in
    folder keeps them."""
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    os.chmod(work, out.parent.stat().st_mode & 0o777)
    try:
        yield work
    finally:
        shutil.rmtree(work, ignore_errors=True)


def swap_in(built: Path, out: Path, work: Path) -> None:
    """Put the folder ``built`` in place of ``out``; an old ``out`` goes into
    ``work`` first (to be removed with it). Two renames on one file system: a
    crash between them leaves the old folder in ``work``, nothing half written
    at ``out``."""
    if out.exists():
        os.replace(out, work / ".replaced")
    os.replace(built, out)
