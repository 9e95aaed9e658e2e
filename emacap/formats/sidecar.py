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
    t = type(obj)
    if t is str or t is int or t is bool or obj is None:  # most leaves: no isinstance chain
        return obj
    if t is float:
        return obj if math.isfinite(obj) else None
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


def dumps_json(obj: Any, *, indent: int | None = 2, flat_depth: int | None = None) -> str:
    """The text :func:`write_json` writes: strict JSON, newline-terminated.

    ``indent=None`` writes one line. ``flat_depth=d`` indents only the outer ``d``
    levels of containers and writes each deeper one on a line of its own (a
    session manifest's trials, one per line): still readable, and Python's C
    encoder does most of the work, as for one line; the indented form is its slow
    pure-Python encoder (0.31 s against 0.04 s for a 1086-trial manifest).
    """
    plain = to_jsonable(obj)
    if indent is None or flat_depth is None:
        text = json.dumps(plain, indent=indent, ensure_ascii=False, allow_nan=False)
    else:
        text = _layered(plain, indent, flat_depth, 0)
    return text + "\n"


def _layered(v: Any, indent: int, depth: int, level: int) -> str:
    if level >= depth or not isinstance(v, (dict, list)) or not v:
        return json.dumps(v, ensure_ascii=False, allow_nan=False)
    pad, end = " " * (indent * (level + 1)), " " * (indent * level)
    if isinstance(v, dict):
        items = [f"{pad}{json.dumps(k, ensure_ascii=False)}: {_layered(x, indent, depth, level + 1)}"
                 for k, x in v.items()]  # fmt: skip
        return "{\n" + ",\n".join(items) + "\n" + end + "}"
    items = [pad + _layered(x, indent, depth, level + 1) for x in v]
    return "[\n" + ",\n".join(items) + "\n" + end + "]"


def write_json(
    path: PathLike,
    obj: Any,
    *,
    overwrite: bool = True,
    indent: int | None = 2,
    flat_depth: int | None = None,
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
    indent, flat_depth:
        Spaces per level, or None for one compact line; levels indented
        (see :func:`dumps_json`).

    The text goes to a temporary file beside ``path``, is ``fsync``-ed, and
    replaces ``path`` by rename; the directory is ``fsync``-ed too, so the new
    name survives a power loss.
    """
    p = Path(path)
    if not overwrite and p.exists():
        raise UsageError(f"{p}: exists (pass overwrite=True to replace it)")
    if p.is_dir():
        raise UsageError(f"{p}: is a directory, not a JSON file")
    text = dumps_json(obj, indent=indent, flat_depth=flat_depth).encode("utf-8")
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
