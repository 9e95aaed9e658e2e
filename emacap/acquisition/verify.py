"""Check a session's trial files against what ``session.json`` recorded of them.

Every finished trial lists its files with their ``bytes`` and ``sha256``
(``docs/session-format.md``). :func:`verify_trial` compares each file with its
entry: the cheap check is the size (a missing file, a truncation, an
incomplete copy), the full one also the sha256 (a file replaced or corrupted
in place). ``emacap info`` does the size check by default and the full one with
``--verify``, ``emacap qa`` the full one by default; the viewer the size check.
A trial not finished yet (no files listed) has only its ``.h5``, whose
existence is checked.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .storage import sha256_file

__all__ = ["FileProblem", "TrialCheck", "verify_trial", "verify_manifest"]


@dataclass(frozen=True)
class FileProblem:
    """One file that is not as the manifest recorded it.

    ``problem`` is ``missing``, ``size`` or ``sha256``; ``path`` is relative to
    the session.
    """

    path: str
    problem: str
    detail: str

    def to_text(self) -> str:
        return f"{self.path}: {self.detail}"


@dataclass(frozen=True)
class TrialCheck:
    """The verdict on one trial's files.

    ``status``: ``ok``; ``missing`` (a file is not there); ``damaged`` (a file's
    size or sha256 differs); ``unfinished`` (no files recorded yet: the trial is
    recording, or was cut and waits for ``emacap recover``). ``full``: the sha256
    were compared too.
    """

    trial: int
    name: str
    status: str
    problems: tuple[FileProblem, ...] = ()
    full: bool = False

    @property
    def ok(self) -> bool:
        return self.status in ("ok", "unfinished")

    def to_text(self) -> str:
        """``damaged: trials/0001.h5: 1000 bytes, session.json says 1063447``."""
        if not self.problems:
            return self.status
        return f"{self.status}: " + "; ".join(p.to_text() for p in self.problems)

    def to_dict(self) -> dict[str, Any]:
        return {"status": self.status, "full": self.full,
                "problems": [{"path": p.path, "problem": p.problem, "detail": p.detail}
                             for p in self.problems]}  # fmt: skip


def verify_trial(
    root: str | os.PathLike[str], trial: Mapping[str, Any], *, full: bool = False
) -> TrialCheck:
    """Check one trial (a ``session.json`` trial object) of the session in ``root``.

    Parameters
    ----------
    root:
        The session directory; the trial's file paths are relative to it.
    trial:
        The manifest's trial object (``id``, ``name``, ``kind``, ``files``).
    full:
        Compare each file's sha256 too (reads every byte), not only its size.
    """
    base = Path(root)
    tid, name = int(trial["id"]), str(trial.get("name") or f"{int(trial['id']):04d}")
    files = list(trial.get("files") or [])
    if not files:
        folder = "calibration" if trial.get("kind") not in (None, "speech") else "trials"
        h5 = f"{folder}/{name}.h5"
        if not (base / h5).is_file():
            gone = FileProblem(h5, "missing", "not there")
            return TrialCheck(tid, name, "missing", (gone,), full)
        return TrialCheck(tid, name, "unfinished", (), full)
    problems = [p for entry in files if (p := _check_file(base, entry, full)) is not None]
    if any(p.problem == "missing" for p in problems):
        status = "missing"
    else:
        status = "damaged" if problems else "ok"
    return TrialCheck(tid, name, status, tuple(problems), full)


def _check_file(base: Path, entry: Mapping[str, Any], full: bool) -> FileProblem | None:
    rel = str(entry.get("path", ""))
    path = base / rel
    if Path(rel).is_absolute() or ".." in Path(rel).parts:
        return FileProblem(rel, "missing", "not a path inside the session")
    try:
        size = path.stat().st_size
    except OSError:
        return FileProblem(rel, "missing", "not there")
    if not path.is_file():
        return FileProblem(rel, "missing", "not a file")
    want = entry.get("bytes")
    if want is not None and size != int(want):
        return FileProblem(rel, "size", f"{size} bytes, session.json says {int(want)}")
    if full and entry.get("sha256"):
        try:
            got = sha256_file(path)
        except OSError as e:
            return FileProblem(rel, "missing", f"unreadable ({e.strerror or e})")
        if got != entry["sha256"]:
            return FileProblem(rel, "sha256",
                               f"sha256 {got[:12]}…, session.json says {str(entry['sha256'])[:12]}…")  # fmt: skip
    return None


def verify_manifest(
    root: str | os.PathLike[str], manifest: Mapping[str, Any], *, full: bool = False
) -> list[TrialCheck]:
    """:func:`verify_trial` of every trial of a session's manifest, in its order."""
    return [verify_trial(root, t, full=full) for t in manifest.get("trials", [])]
