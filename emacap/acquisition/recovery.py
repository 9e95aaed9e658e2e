"""Finish the trials a crash left behind.

A recorder killed mid-trial leaves that trial ``recording`` in ``session.json``
and its ``.h5`` still marked open for SWMR writing, holding everything flushed
before the kill (the flush interval is 0.25 s). A write failure leaves a trial
``interrupted`` the same way. :func:`recover_session` takes the session's lock
(a live recorder refuses it), reads each such file as far as it is intact,
rewrites it as a closed file, finalizes it like a normal stop (sync, QA,
``.pos``/``.wav`` copies, sha256) and marks the trial ``recovered``. Finished
trials are not touched.

A file damaged beyond a crash (a power cut truncates it, a disk corrupts it) can
make HDF5 fail deep inside, or not return at all. So the file is read and
rewritten in a child process (:func:`salvage_trial_file`, run as
``python -m emacap.acquisition.recovery SRC DST``) that is killed at a deadline
(:func:`default_timeout_s`): the session's lock is never held longer. The child
reads with ``read_trial_file(salvage=True)``: rows stored past a truncated
file's end are not read, and only plausible frames with a rising ``seq`` are
kept; how many were dropped goes into the trial's notes and the result. A file
that was damaged (truncated, or frames dropped) is kept beside the rewritten one
as ``NNNN.h5.damaged``, so nothing that was on disk is lost.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import EmaError, FormatError, UsageError
from .session import Session
from .storage import finalize_trial, read_trial_file, rewrite_trial_file

__all__ = ["Recovered", "recover_session", "salvage_trial_file", "default_timeout_s",
           "NEEDS_RECOVERY", "DAMAGED_SUFFIX"]  # fmt: skip

#: The suffix a damaged original keeps beside its rewritten trial file.
DAMAGED_SUFFIX = ".damaged"
#: The child's deadline: this much, plus :data:`TIMEOUT_S_PER_MB` per MB of file.
TIMEOUT_BASE_S = 20.0
TIMEOUT_S_PER_MB = 0.1

#: Trial statuses whose file may not be finalized.
NEEDS_RECOVERY = ("recording", "interrupted")


@dataclass(frozen=True)
class Recovered:
    """What recovery saved of one trial.

    ``frames``/``duration_s`` are the EMA frames kept (s at the nominal rate),
    ``audio_s`` the audio kept; ``error`` is set when nothing could be read.
    """

    trial: int
    name: str
    frames: int
    duration_s: float
    audio_s: float
    truncated: bool
    error: str | None = None
    #: frames dropped as not on disk or implausible, by reason (:func:`salvage_trial_file`)
    dropped: dict[str, int] = field(default_factory=dict)
    #: the damaged original, kept (relative to the session), or None
    kept_damaged: str | None = None

    def to_text(self) -> str:
        if self.error:
            return f"trial {self.name}: nothing recovered ({self.error})"
        cut = ", cut by the crash" if self.truncated else ""
        text = (
            f"trial {self.name}: recovered {self.frames} frames ({self.duration_s:.2f} s) "
            f"and {self.audio_s:.2f} s of audio{cut}"
        )
        if self.dropped:
            text += f"; {dropped_text(self.dropped)}"
        if self.kept_damaged:
            text += f"; the damaged file is kept as {self.kept_damaged}"
        return text


def dropped_text(dropped: dict[str, int]) -> str:
    """``dropped 12 frames (10 zero-filled, 2 implausible)``."""
    names = {"zero_filled": "zero-filled", "implausible": "implausible",
             "seq_not_rising": "seq not rising"}  # fmt: skip
    parts = ", ".join(f"{n} {names.get(k, k)}" for k, n in dropped.items())
    return f"dropped {sum(dropped.values())} frames ({parts})"


def default_timeout_s(path: str | os.PathLike[str]) -> float:
    """The deadline for salvaging ``path``: :data:`TIMEOUT_BASE_S` plus
    :data:`TIMEOUT_S_PER_MB` per MB (a 1-hour trial of 16 sensors is ~1.5 GB)."""
    try:
        size = os.path.getsize(path)
    except OSError:
        size = 0
    return TIMEOUT_BASE_S + TIMEOUT_S_PER_MB * size / 1e6


def salvage_trial_file(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> dict[str, Any]:
    """Read ``src`` as far as it is intact and plausible; write it to ``dst`` as a closed file.

    In this process: HDF5 may not return on a damaged file, so recovery calls it
    through :func:`_salvage_in_child`. Returns what was kept and dropped:
    ``frames``, ``audio_blocks``, ``truncated``, ``dropped`` (by reason),
    ``shortfall`` (``[bytes there, bytes expected]`` of a truncated file, or None).

    Raises
    ------
    FormatError
        Not an emacap trial file, or nothing in it can be read.
    """
    data = read_trial_file(src, salvage=True)
    rewrite_trial_file(data, dst)
    return {"frames": len(data.frames), "audio_blocks": len(data.audio_blocks),
            "truncated": data.truncated, "dropped": data.dropped,
            "shortfall": list(data.shortfall) if data.shortfall else None}  # fmt: skip


def _salvage_in_child(src: Path, dst: Path, timeout_s: float) -> dict[str, Any]:
    """:func:`salvage_trial_file` in a child process killed after ``timeout_s`` s.

    The child inherits no file descriptor (so not the session's lock) and is
    killed (SIGKILL) at the deadline; a partial ``dst`` is removed.
    """
    import emacap

    root = str(Path(emacap.__file__).resolve().parent.parent)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [root, *filter(None, [os.environ.get("PYTHONPATH")])])}  # fmt: skip
    cmd = [sys.executable, "-m", "emacap.acquisition.recovery", str(src), str(dst)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=env,
                              stdin=subprocess.DEVNULL, close_fds=True)  # fmt: skip
    except subprocess.TimeoutExpired:
        dst.unlink(missing_ok=True)
        raise FormatError(f"HDF5 did not finish reading it within {timeout_s:g} s: the file "
                          "is damaged beyond what can be read", src) from None  # fmt: skip
    if proc.returncode != 0:
        dst.unlink(missing_ok=True)
        lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
        why = lines[-1] if lines else f"the reader exited with status {proc.returncode}"
        if proc.returncode == 1 and lines:
            raise FormatError(why.removeprefix(f"{src}: "), src)
        raise FormatError(f"the reader failed ({why})", src)
    try:
        out: dict[str, Any] = json.loads(proc.stdout)
    except ValueError:
        dst.unlink(missing_ok=True)
        raise FormatError(f"the reader gave no result ({proc.stdout[-200:]!r})", src) from None
    return out


def recover_session(
    directory: str | os.PathLike[str], *, timeout_s: float | None = None
) -> list[Recovered]:
    """Finalize every ``recording`` or ``interrupted`` trial of the session in ``directory``.

    Parameters
    ----------
    timeout_s:
        Deadline, s, for reading one trial file (the child is killed then and the
        trial stays unrecovered, with the reason); default :func:`default_timeout_s`.

    Returns one :class:`Recovered` per trial it looked at (none if nothing
    needed recovering).

    Raises
    ------
    SessionError
        No session there, or a recorder still holds it.
    UsageError
        ``timeout_s`` not positive.
    """
    if timeout_s is not None and not timeout_s > 0:
        raise UsageError(f"timeout_s={timeout_s}: must be positive")
    out = []
    with Session.open(directory) as session:
        for t in session.trials:
            if t.status not in NEEDS_RECOVERY or t.files:
                continue  # finished, or stopped early but finalized (files and sums recorded)
            h5 = Path(session.directory) / t.h5
            tmp = h5.with_name(h5.name + ".salvage")
            kept_damaged = None
            try:
                if not h5.is_file():
                    raise FormatError("not a readable HDF5 trial file (missing: it is not there)", h5)
                tmp.unlink(missing_ok=True)
                got = _salvage_in_child(h5, tmp, timeout_s or default_timeout_s(h5))
                if not got["frames"]:  # killed before its first frames were flushed
                    raise FormatError("no frame of it reached the disk", h5)
                dropped = {k: int(v) for k, v in got["dropped"].items()}
                if dropped or got["shortfall"]:
                    keep = h5.with_name(h5.name + DAMAGED_SUFFIX)
                    os.replace(h5, keep)
                    kept_damaged = os.path.relpath(keep, session.directory)
                os.replace(tmp, h5)
                fin = finalize_trial(h5, state="recovered", root=session.directory)
            except (EmaError, OSError) as e:
                tmp.unlink(missing_ok=True)
                why = str(e) if isinstance(e, EmaError) else f"{h5}: {e.strerror}"
                if t.status == "recording":
                    t.status, t.error = "interrupted", why
                    session._save()
                session.journal.append("recover_failed", trial=t.id, error=why)
                out.append(Recovered(t.id, t.name, 0, 0.0, 0.0, True, why))
                continue
            t.status = "recovered"
            t.sync, t.sync_error, t.qa, t.counts, t.files = (
                fin.sync, fin.sync_error, fin.qa, fin.counts, fin.files
            )
            if dropped:
                t.notes.append(f"recover: {dropped_text(dropped)} of the damaged trial file")
            if got["shortfall"]:
                have, want = got["shortfall"]
                t.notes.append(f"recover: the trial file was truncated ({have} of {want} bytes)")
            if kept_damaged:
                t.notes.append(f"recover: the damaged original is kept as {kept_damaged}")
            session._save()
            session.journal.append(
                "recovered", trial=t.id, frames=fin.counts["frames"], truncated=got["truncated"],
                dropped=dropped, files={f["path"]: f["sha256"] for f in fin.files},
            )  # fmt: skip
            out.append(Recovered(t.id, t.name, fin.counts["frames"], fin.counts["duration_s"],
                                 fin.counts["audio_duration_s"], bool(got["truncated"]),
                                 dropped=dropped, kept_damaged=kept_damaged))  # fmt: skip
    return out


def _child_main(argv: list[str]) -> int:
    """``python -m emacap.acquisition.recovery SRC DST``: salvage SRC into DST, print
    the result as JSON; a library error is one line on stderr and exit status 1."""
    try:
        print(json.dumps(salvage_trial_file(argv[0], argv[1])))
    except EmaError as e:
        print(str(e).replace("\n", " "), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(_child_main(sys.argv[1:]))
