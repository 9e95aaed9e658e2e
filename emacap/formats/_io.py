"""Shared plumbing of the formats: the life cycle (flush, close, context manager)
of the incremental writers, number parsing, and tab-separated tables with a
header row (BIDS's). Atomic whole-file output is :mod:`emacap.atomic`."""

from __future__ import annotations

from pathlib import Path
from types import TracebackType
from typing import Any

from ..atomic import PathLike
from ..errors import FormatError, UsageError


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


def read_tsv_table(path: Path) -> tuple[list[str], list[list[str]]]:
    """Header and rows of a TSV with a header row; every row as wide as the header."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise FormatError("missing", path) from None
    except (OSError, UnicodeDecodeError) as e:
        raise FormatError(f"cannot read: {e}", path) from None
    if not lines:
        raise FormatError("empty (a TSV needs its header row)", path)
    header = lines[0].split("\t")
    rows = []
    for i, line in enumerate(lines[1:], start=2):
        cells = line.split("\t")
        if len(cells) != len(header):
            raise FormatError(f"line {i}: {len(cells)} columns, the header has {len(header)}", path)
        rows.append(cells)
    return header, rows
