"""Finish the trials a crash left behind.

A recorder killed mid-trial leaves that trial ``recording`` in ``session.json``
and its ``.h5`` still marked open for SWMR writing, holding everything flushed
before the kill (the flush interval is 0.25 s). A write failure leaves a trial
``interrupted`` the same way. :func:`recover_session` takes the session's lock
(a live recorder refuses it), reads each such file as far as it is intact,
rewrites it as a closed file, finalizes it like a normal stop (sync, QA,
``.pos``/``.wav`` copies, sha256) and marks the trial ``recovered``. Finished
trials are not touched.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from ..errors import EmaError
from .session import Session
from .storage import finalize_trial, read_trial_file, rewrite_trial_file

__all__ = ["Recovered", "recover_session", "NEEDS_RECOVERY"]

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

    def to_text(self) -> str:
        if self.error:
            return f"trial {self.name}: nothing recovered ({self.error})"
        cut = ", cut by the crash" if self.truncated else ""
        return (
            f"trial {self.name}: recovered {self.frames} frames ({self.duration_s:.2f} s) "
            f"and {self.audio_s:.2f} s of audio{cut}"
        )


def recover_session(directory: str | os.PathLike[str]) -> list[Recovered]:
    """Finalize every ``recording`` or ``interrupted`` trial of the session in ``directory``.

    Returns one :class:`Recovered` per trial it looked at (none if nothing
    needed recovering).

    Raises
    ------
    SessionError
        No session there, or a recorder still holds it.
    """
    out = []
    with Session.open(directory) as session:
        for t in session.trials:
            if t.status not in NEEDS_RECOVERY or t.files:
                continue  # finished, or stopped early but finalized (files and sums recorded)
            h5 = Path(session.directory) / t.h5
            try:
                data = read_trial_file(h5)
                if data.state == "recording":
                    rewrite_trial_file(data, h5)
                fin = finalize_trial(h5, state="recovered", root=session.directory)
            except (EmaError, OSError) as e:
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
            session._save()
            session.journal.append(
                "recovered", trial=t.id, frames=fin.counts["frames"], truncated=data.truncated,
                files={f["path"]: f["sha256"] for f in fin.files},
            )  # fmt: skip
            out.append(Recovered(t.id, t.name, fin.counts["frames"], fin.counts["duration_s"],
                                 fin.counts["audio_duration_s"], data.truncated))  # fmt: skip
    return out
