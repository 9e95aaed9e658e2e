"""An export's output folder is written beside it and swapped in at the end.

:func:`staged` gives a temporary folder beside ``out`` (same file system); the
corpus, dataset or BIDS tree is written into it, and only when all of it is
there does :func:`swap_in` put it in place of ``out``: the old folder (if any)
and the new one change places in one step (Linux ``renameat2(RENAME_EXCHANGE)``;
elsewhere two renames), and the old one is removed. A failed or interrupted
export leaves ``out`` exactly as it was, and a re-export holds only its own files.

A SIGKILL leaves its temporary folder beside ``out`` (``.NAME.XXXX.tmp``, with
the pid of the export that made it): the next export into ``out`` removes those
whose export is no longer running. Where the two-rename swap was cut between its
renames, ``out`` is missing and its old folder is in there: it is put back first.

Each writer decides first, with its own check, whether ``out`` may be replaced
at all: a folder that is not one of its own (no ``corpus.json``, no
``dataset_dict.json``, no ``dataset_description.json``) is never replaced, not
even with ``force``.
"""

from __future__ import annotations

import ctypes
import errno
import logging
import os
import shutil
import socket
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["holds_files", "staged", "swap_in"]

log = logging.getLogger(__name__)

#: Names inside a temporary folder: who made it, and where an old ``out`` waits.
_OWNER, _REPLACED = ".owner", ".replaced"
_AT_FDCWD, _RENAME_EXCHANGE = -100, 2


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
    _clean_stale(out)
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    os.chmod(work, out.parent.stat().st_mode & 0o777)
    (work / _OWNER).write_text(f"{os.getpid()} {socket.gethostname()}\n")
    try:
        yield work
    finally:
        shutil.rmtree(work, ignore_errors=True)


def swap_in(built: Path, out: Path, work: Path) -> None:
    """Put the folder ``built`` in place of ``out``; an old ``out`` goes into
    ``work`` (to be removed with it). Where the kernel can exchange the two in one
    step, no moment exists without ``out``; else two renames on one file system,
    and a crash between them leaves the old folder in ``work``, put back by the
    next export (:func:`staged`)."""
    if out.exists() and _exchange(built, out):
        os.replace(built, work / _REPLACED)  # built's name now holds the old folder
        return
    if out.exists():
        os.replace(out, work / _REPLACED)
    os.replace(built, out)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux ``renameat2``); False where it cannot."""
    if not sys.platform.startswith("linux"):
        return False
    libc = ctypes.CDLL(None, use_errno=True)
    fn = getattr(libc, "renameat2", None)
    if fn is None:
        return False
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EPERM, errno.ENOTSUP):
        return False  # a file system or kernel without the exchange: two renames
    raise OSError(err, os.strerror(err), str(b))


def _clean_stale(out: Path) -> None:
    """Remove the temporary folders beside ``out`` that exports no longer running
    left; first put back an old ``out`` that a cut swap left in one."""
    for work in sorted(out.parent.glob(f".{out.name}.*.tmp")):
        if not work.is_dir() or _running(work):
            continue
        old = work / _REPLACED
        if old.is_dir() and not out.exists():
            os.replace(old, out)
            log.warning("%s: put back from %s, where an interrupted export left it", out, work)
        shutil.rmtree(work, ignore_errors=True)


def _running(work: Path) -> bool:
    """Whether the export that made ``work`` may still be running (its pid is alive
    on this host; a folder from another host, or without an owner, is left alone
    unless that owner file says which pid on this host made it)."""
    try:
        pid_text, host = (work / _OWNER).read_text().split()
        pid = int(pid_text)
    except (OSError, ValueError):
        return True  # no owner: an older emacap's folder or not ours; not touched
    if host != socket.gethostname():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
