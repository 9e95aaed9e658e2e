"""``journal.jsonl``: the session's append-only event log.

One compact JSON object per line: ``{"t": UTC ISO time, "event": name, ...}``.
Each line is written with one ``write`` and ``fsync``-ed before :meth:`Journal.append`
returns, so an event that returned survives a crash or a power loss; a crash
during the write leaves at most one torn last line, which :func:`read_journal`
skips. The manifest (``session.json``) is the state; the journal is its
history, for an audit and for :mod:`~emacap.acquisition.recovery`.
"""

from __future__ import annotations

import json
import os
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from ..errors import FormatError, SessionError
from ..formats.sidecar import to_jsonable

__all__ = ["Journal", "read_journal", "utc_now"]


def utc_now() -> str:
    """The wall-clock time as ISO 8601 UTC with microseconds (``...Z``)."""
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


class Journal:
    """Appends events to ``path`` (created if missing), one ``fsync`` per event."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        try:
            self._fd: int | None = os.open(
                self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, 0o644
            )
        except OSError as e:
            raise SessionError(f"journal {self.path}: cannot open: {e.strerror}") from None

    def append(self, event: str, **fields: Any) -> dict[str, Any]:
        """Write ``{"t", "event", **fields}`` durably; returns the record."""
        if self._fd is None:
            raise SessionError(f"journal {self.path}: closed")
        record = {"t": utc_now(), "event": event, **to_jsonable(fields)}
        line = json.dumps(record, ensure_ascii=False, allow_nan=False, separators=(",", ":"))
        data = (line + "\n").encode("utf-8")
        try:
            os.write(self._fd, data)
            os.fsync(self._fd)
        except OSError as e:
            raise SessionError(f"journal {self.path}: cannot write: {e.strerror}") from None
        return record

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def read_journal(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Every complete event in ``path``, oldest first.

    A last line without its newline is a write cut by a crash and is skipped; a
    malformed line anywhere else is a ``FormatError`` naming the byte offset.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        return []
    except OSError as e:
        raise FormatError(f"cannot read journal: {e.strerror}", p) from None
    events = []
    offset = 0
    for raw in data.split(b"\n")[:-1]:  # the piece after the last newline is torn or empty
        try:
            events.append(json.loads(raw))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise FormatError(f"not a journal event ({e})", p, offset) from None
        offset += len(raw) + 1
    return events
