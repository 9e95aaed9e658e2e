"""One recorder per session directory: an exclusive ``flock`` on ``SESSION/.lock``.

The lock belongs to the open file, so the kernel releases it when the process
dies, however it dies (a SIGKILL leaves no stale lock to clean up). The file
holds the owner's pid for the error message; its presence means nothing.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

from ..errors import SessionError

__all__ = ["SessionLock", "LOCK_NAME"]

LOCK_NAME = ".lock"


class SessionLock:
    """An exclusive, non-blocking lock on a session directory.

    Raises
    ------
    SessionError
        Another process holds the lock (the message names its pid and the
        directory), or the lock file cannot be created.
    """

    def __init__(self, directory: str | os.PathLike[str]) -> None:
        self.path = Path(directory) / LOCK_NAME
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as e:
            raise SessionError(f"session {self.path.parent}: cannot create its lock: {e.strerror}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "unknown"
            os.close(fd)
            raise SessionError(
                f"session {self.path.parent} is in use by another recorder (pid {owner}); "
                "one session directory takes one recorder at a time"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd: int | None = fd

    def release(self) -> None:
        """Unlock (idempotent); the lock file stays."""
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None
