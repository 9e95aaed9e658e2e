"""Sessions and trials as a BIDS motion dataset (``docs/bids.md``).

:func:`export_bids` writes one: a ``sub-`` per participant, a ``ses-`` per
session, a run per trial, through :func:`emacap.formats.bids.write_motion`.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

__all__ = ["BidsReport", "export_bids"]

Wrap = Callable[[Iterable[dict[str, Any]], int], Iterable[dict[str, Any]]]


@dataclass
class BidsReport:
    """What :func:`export_bids` wrote.

    ``skipped`` lists ``{"id", "reason"}`` of the trials left out.
    """

    out: str
    subjects: int = 0
    sessions: int = 0
    recordings: int = 0
    skipped: list[dict[str, str]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"out": self.out, "subjects": self.subjects, "sessions": self.sessions,
                "recordings": self.recordings, "skipped": list(self.skipped)}  # fmt: skip


def export_bids(
    sources: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    *,
    statuses: Sequence[str] = ("ok",),
    force: bool = False,
    textgrid: bool = False,
    progress: Wrap | None = None,
) -> BidsReport:
    """Export ``sources`` (session folders, ``.pos`` trials, mview ``.mat`` files)
    as a BIDS motion dataset in ``out``."""
    raise NotImplementedError("export_bids: being written (issue 12)")
