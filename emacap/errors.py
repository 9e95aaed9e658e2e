"""The one exception tree of emacap.

Everything emacap raises on purpose derives from :class:`EmaError`, so the
command line can turn any of them into a one-line message and a caller can
catch the whole family with one ``except``.

::

    EmaError
    ├── FormatError            a file or byte stream is malformed (names file + offset)
    ├── DeviceError
    │   ├── DeviceNotAvailableError   backend or vendor library missing, no such device
    │   ├── DeviceTimeoutError
    │   └── DeviceDisconnectedError
    ├── SyncError
    ├── CalibrationError
    ├── SessionError
    └── UsageError             a wrong option or argument value (names the option)
"""

from __future__ import annotations

import os

__all__ = [
    "EmaError",
    "FormatError",
    "DeviceError",
    "DeviceNotAvailableError",
    "DeviceTimeoutError",
    "DeviceDisconnectedError",
    "SyncError",
    "CalibrationError",
    "SessionError",
    "UsageError",
]


class EmaError(Exception):
    """Base class of every error emacap raises deliberately."""


class FormatError(EmaError, ValueError):
    """A file or stream does not follow its format.

    Parameters
    ----------
    message:
        What is wrong, in a few words.
    path:
        The file (or stream name) it was found in, if any.
    offset:
        The byte offset in that file where the problem was found, if known.
    """

    def __init__(
        self, message: str, path: str | os.PathLike[str] | None = None, offset: int | None = None
    ) -> None:
        self.message = message
        self.path = None if path is None else os.fspath(path)
        self.offset = offset
        super().__init__(str(self))

    def __str__(self) -> str:
        where = []
        if self.path is not None:
            where.append(self.path)
        if self.offset is not None:
            where.append(f"byte {self.offset}")
        return f"{': '.join(where)}: {self.message}" if where else self.message

    def __reduce__(self):  # keep path/offset when pickled across processes
        return (type(self), (self.message, self.path, self.offset))


class DeviceError(EmaError):
    """A device could not be opened, read or commanded."""


class DeviceNotAvailableError(DeviceError):
    """The backend, its vendor library or the device itself is not available."""


class DeviceTimeoutError(DeviceError):
    """A device did not answer in time."""


class DeviceDisconnectedError(DeviceError):
    """The connection to a device was lost."""


class SyncError(EmaError):
    """EMA and audio could not be aligned (no usable sync signal, bad channel, ...)."""


class CalibrationError(EmaError):
    """Head correction, biteplate or QA input is unusable (collinear references, NaN pose, ...)."""


class SessionError(EmaError):
    """The acquisition session or its storage is in an unusable state."""


class UsageError(EmaError, ValueError):
    """A wrong option or argument value; the message names the option."""
