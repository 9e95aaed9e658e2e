"""The steps of an interactive session, shared by the terminal (``emacap record``)
and the operator window (``emacap record --gui``): which planned trial is next,
start/stop, skip, retake, mark bad, notes. No I/O of its own: every step reports
one line through ``on_change``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from .protocol import PlannedTrial
from .recorder import trial_verdict

__all__ = ["TrialControl", "trial_summary"]


class TrialControl:
    """Which planned trial is next, and the session steps on it.

    Parameters
    ----------
    session:
        An open :class:`~emacap.acquisition.session.Session`.
    recorder:
        A started :class:`~emacap.acquisition.recorder.Recorder` on the device.
    todo:
        The planned trials still to record, in order.
    on_change:
        Called with a one-line message after every step (the windows redraw then).
    """

    def __init__(self, session: Any, recorder: Any, todo: list[PlannedTrial],
                 on_change: Callable[[str], None] | None = None) -> None:  # fmt: skip
        self.session, self.recorder = session, recorder
        self.todo = list(todo)
        self.i = 0
        self.active: Any = None
        self.retake_of: int | None = None
        #: the TrialRecord of the last trial stopped: of an earlier run at first, so a
        #: resumed session's R and B act on the trial its last run ended with
        self.last: Any = next((t for t in reversed(getattr(session, "trials", []))
                               if t.status != "recording"), None)  # fmt: skip
        self.on_change = on_change or (lambda _msg: None)

    @property
    def current(self) -> PlannedTrial | None:
        """The planned trial Space would record, or None when all are done."""
        return self.todo[self.i] if self.i < len(self.todo) else None

    @property
    def recording(self) -> bool:
        return self.active is not None

    def toggle(self) -> None:
        """Start the current trial, or stop the running one as ``ok``."""
        if self.active is None:
            self.start()
        else:
            self.stop("ok")

    def start(self) -> None:
        planned = self.current
        failure = getattr(self.recorder, "failure", None)
        if self.active is None and failure is not None:
            self.on_change(f"the device failed: {failure} (q quits; the session is kept)")
            return
        if self.active is not None or planned is None:
            self.on_change("no prompt left (R retakes the last trial)" if planned is None else "already recording")
            return
        self.active = self.session.start_trial(planned, retake_of=self.retake_of)
        self.recorder.begin(self.active)
        self.on_change(f"trial {self.active.record.id}: recording")

    def stop(self, status: str = "ok", note: str | None = None) -> None:
        trial, self.active = self.active, None
        if trial is None:
            return
        stats = self.recorder.end()
        trial.record.notes.extend(stats.events)
        if self.session.active is trial:
            if status == "ok" or stats.failure is not None:  # a fault overrides ok, never bad
                status, note = trial_verdict(stats, status, note)
            trial.stop(status, note=note)
        self.last = trial.record
        self.i += 1
        self.retake_of = None
        self.on_change(trial_summary(trial.record))

    def next(self) -> None:
        """Skip the current prompt."""
        if self._idle():
            self.i = min(self.i + 1, len(self.todo))
            self.retake_of = None
            self.on_change("skipped")

    def retake(self) -> None:
        """Record the last trial's prompt again next, as its retake."""
        if self._idle() and self.last is not None:
            self.retake_of = self.last.id
            self.todo.insert(self.i, self.last.prompt)
            self.on_change(f"next: a retake of trial {self.last.id}")

    def mark_bad(self) -> None:
        if self._idle() and self.last is not None:
            self.session.set_status(self.last.id, "bad")
            self.on_change(f"trial {self.last.id}: marked bad")

    def note(self, text: str) -> None:
        """A note on the last trial (on the session before the first)."""
        if text.strip():
            target = None if self.last is None else self.last.id
            self.session.add_note(text.strip(), target)
            self.on_change(f"noted: {text.strip()}")

    def _idle(self) -> bool:
        if self.active is not None:
            self.on_change("stop the trial first (Space)")
            return False
        return True

    def close(self, note: str = "quit during the trial") -> None:
        """Stop a running trial as ``interrupted`` (the window is closing), with ``note``."""
        if self.active is not None:
            self.stop("interrupted", note=note)


def trial_summary(r: Any) -> str:
    """One line on a stopped trial (status, prompt, counts, drops, sync, QA) and its notes."""
    c = r.counts
    q = (r.sync or {}).get("quality") or {}
    sync = f"sync {q.get('method', 'fit')}" if r.sync else f"no sync ({r.sync_error})"
    qa = (r.qa or {}).get("status", "no qa")
    dropped = sum((c.get("dropped") or {}).values())
    line = (f"trial {r.id}: {r.status}  {r.kind.value} {r.prompt.text!r}  "
            f"{c.get('frames', 0)} frames, {c.get('audio_samples', 0)} samples, "
            f"dropped {dropped}, {sync}, qa {qa}")
    return line + "".join(f"\n  note: {n}" for n in r.notes)
