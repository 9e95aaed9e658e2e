"""The one writer (and reader) of emacap's JSON records: calibration, palate, sync,
session manifests and recording descriptions.

Every record is written the same way: values made plain by :func:`to_jsonable`
(numpy arrays and scalars, enums, paths; NaN and infinities become ``null``), strict
JSON (``allow_nan=False``, UTF-8, sorted nowhere: the caller's key order is kept),
two-space indentation, a final newline, and an atomic replace with ``fsync``, so a
reader or a crash never sees half a record.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import os
from pathlib import Path, PurePath
from typing import Any

import numpy as np

from ..atomic import PathLike, atomic_path
from ..errors import FormatError, UsageError

__all__ = ["to_jsonable", "dumps_json", "write_json", "read_json"]


def to_jsonable(obj: Any) -> Any:
    """Plain JSON values from numpy arrays and scalars, dataclasses, paths and enums.

    Non-finite floats become ``None`` (JSON has no NaN). Objects with a ``to_dict()``
    method are converted through it. Anything else becomes its ``str()``.
    """
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item())
    if isinstance(obj, bool) or obj is None or isinstance(obj, (str, int)):
        return obj.value if isinstance(obj, enum.Enum) else obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, enum.Enum):
        return to_jsonable(obj.value)
    if isinstance(obj, PurePath):
        return str(obj)
    to_dict = getattr(obj, "to_dict", None)
    if callable(to_dict):
        return to_jsonable(to_dict())
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_jsonable(dataclasses.asdict(obj))
    return str(obj)


def dumps_json(obj: Any, *, indent: int | None = 2) -> str:
    """The text :func:`write_json` writes: strict JSON, newline-terminated.

    ``indent=None`` writes one line; Python's C encoder then does the work (about
    3x faster than the indented form for a 2000-trial manifest, measured), which
    matters for a record rewritten after every trial.
    """
    text = json.dumps(to_jsonable(obj), indent=indent, ensure_ascii=False, allow_nan=False)
    return text + "\n"


def write_json(
    path: PathLike, obj: Any, *, overwrite: bool = True, indent: int | None = 2
) -> Path:
    """Write ``obj`` as a strict-JSON record at ``path``, atomically and durably.

    Parameters
    ----------
    path:
        The record's file. Its directory must exist.
    obj:
        Anything :func:`to_jsonable` turns into JSON.
    overwrite:
        If False, an existing file is an error (``UsageError`` naming ``path``).
    indent:
        Spaces per level, or None for one compact line (see :func:`dumps_json`).

    The text goes to a temporary file beside ``path``, is ``fsync``-ed, and
    replaces ``path`` by rename; the directory is ``fsync``-ed too, so the new
    name survives a power loss.
    """
    p = Path(path)
    if not overwrite and p.exists():
        raise UsageError(f"{p}: exists (pass overwrite=True to replace it)")
    if p.is_dir():
        raise UsageError(f"{p}: is a directory, not a JSON file")
    text = dumps_json(obj, indent=indent).encode("utf-8")
    with atomic_path(p) as tmp:
        with open(tmp, "wb") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
    _fsync_dir(p.parent)
    return p


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d if str(d) else ".", os.O_RDONLY)
    except OSError:  # not every platform opens directories
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def read_json(path: PathLike) -> Any:
    """Read a JSON record; a malformed file is a :class:`FormatError` naming the offset."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise FormatError(f"cannot read: {e.strerror or e}", p) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise FormatError("not UTF-8 text", p, e.start) from None
    try:
        return json.loads(text, parse_constant=_refuse_constant)
    except json.JSONDecodeError as e:
        raise FormatError(f"not valid JSON: {e.msg}", p, len(text[: e.pos].encode())) from None
    except ValueError as e:
        raise FormatError(str(e), p) from None


def _refuse_constant(name: str) -> Any:
    raise ValueError(f"{name} is not strict JSON")
