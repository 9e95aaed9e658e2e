"""The steps of an interactive session, shared by the terminal (``emacap record``)
and the operator window (``emacap record --gui``): which planned trial is next,
start/stop (after a countdown, if asked for), skip, select a prompt (a skipped one
later), retake, mark bad, notes. The prompts' states are a
:class:`~emacap.acquisition.plan.PromptPlan`. No I/O of its own: every step
reports one line through ``on_change``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from ..devices.sim import cue_subject
from ..errors import UsageError
from .plan import PromptPlan, PromptState
from .protocol import PlannedTrial
from .recorder import trial_verdict
from .session import DONE

__all__ = ["TrialControl", "trial_summary", "MAX_COUNTDOWN_S"]

MAX_COUNTDOWN_S = 60.0  #: the longest countdown before a trial


class TrialControl:
    """Which planned prompt is next, and the session steps on it.

    Parameters
    ----------
    session:
        An open :class:`~emacap.acquisition.session.Session`.
    recorder:
        A started :class:`~emacap.acquisition.recorder.Recorder` on the device.
    planned:
        The protocol's trials in recording order (or bare prompt texts). The
        session's trials so far are their takes (a resumed session's done prompts
        show as done): see :class:`~emacap.acquisition.plan.PromptPlan`, ``plan``.
    on_change:
        Called with a one-line message after every step (the windows redraw then).
    countdown_s:
        Seconds between the start step and the trial's start (0: at once); during
        them :meth:`countdown_left` says how long, and :meth:`tick` starts the
        trial once they have passed (the caller's loop calls it).
    """

    def __init__(self, session: Any, recorder: Any, planned: list[PlannedTrial] | list[str],
                 on_change: Callable[[str], None] | None = None, countdown_s: float = 0.0) -> None:  # fmt: skip
        if not 0 <= countdown_s <= MAX_COUNTDOWN_S:
            raise UsageError(f"countdown_s: {countdown_s:g} s is not in [0, {MAX_COUNTDOWN_S:g}]")
        self.session, self.recorder = session, recorder
        self.plan = PromptPlan(planned, getattr(session, "trials", []))
        self.active: Any = None
        self.retake_of: int | None = None
        self.countdown_s = float(countdown_s)
        self._start_at: float | None = None  # time.monotonic() when the counted-down trial starts
        #: the TrialRecord of the last trial stopped: of an earlier run at first, so a
        #: resumed session's R and B act on the trial its last run ended with
        self.last: Any = next((t for t in reversed(getattr(session, "trials", []))
                               if t.status != "recording"), None)  # fmt: skip
        self.on_change = on_change or (lambda _msg: None)

    @property
    def current(self) -> PlannedTrial | None:
        """The planned trial Space would record, or None when no prompt is left to do."""
        entry = self.plan.current
        return None if entry is None else entry.planned

    @property
    def recording(self) -> bool:
        return self.active is not None

    @property
    def counting(self) -> bool:
        """Whether a countdown to the next trial's start runs."""
        return self._start_at is not None

    @property
    def busy(self) -> bool:
        """Recording, or counting down to a trial: the session is not at rest."""
        return self.recording or self.counting

    def countdown_left(self, now: float | None = None) -> float | None:
        """Seconds until the counted-down trial starts, or None when none is counted down."""
        if self._start_at is None:
            return None
        return max(0.0, self._start_at - (time.monotonic() if now is None else now))

    def toggle(self) -> None:
        """Stop the running trial as ``ok``, cancel a countdown, or start the current
        prompt (after ``countdown_s``)."""
        if self.active is not None:
            self.stop("ok")
        elif self._start_at is not None:
            self._start_at = None
            self.on_change("countdown cancelled")
        elif self.countdown_s > 0 and self._can_start():
            self._start_at = time.monotonic() + self.countdown_s
            self.on_change(f"starting in {self.countdown_s:g} s (Space cancels)")
        elif self.countdown_s <= 0:
            self.start()

    def tick(self, now: float | None = None) -> None:
        """Start the counted-down trial once its countdown has passed (else nothing)."""
        left = self.countdown_left(now)
        if left is not None and left <= 0:
            self._start_at = None
            self.start()

    def _can_start(self) -> bool:
        """Whether a trial could start now; if not, say why."""
        failure = getattr(self.recorder, "failure", None)
        if self.active is None and failure is not None:
            self.on_change(f"the device failed: {failure} (q quits; the session is kept)")
            return False
        if self.active is not None or self.current is None:
            left = self.plan.count(PromptState.SKIPPED)
            why = (f"no prompt left to do; {left} skipped (select one to record it)" if left
                   else "no prompt left (R retakes the last trial)")  # fmt: skip
            self.on_change(why if self.current is None else "already recording")
            return False
        return True

    def start(self) -> None:
        """Start the current prompt's trial now."""
        planned = self.current
        if not self._can_start() or planned is None:
            return
        self.active = self.session.start_trial(planned, retake_of=self.retake_of)
        self.plan.take(self.active.record)
        cue_subject(self.recorder.device, planned.kind.value)  # a simulated subject obeys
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
        self.plan.advance(self.plan.index_of(trial.record.id))
        self.retake_of = None
        self.on_change(trial_summary(trial.record))

    def next(self) -> None:
        """Skip the current prompt: it is marked skipped (unless done) and can be
        selected and recorded later."""
        if self._idle():
            self.plan.skip()
            self.retake_of = None
            self.on_change("skipped")

    def select(self, k: int) -> None:
        """Record prompt ``k`` (from 0) next: a skipped one, or a done one again (then
        as the retake of its latest take)."""
        if self._idle() and self.plan.cursor != k:
            entry = self.plan.select(k)
            last = entry.last
            self.retake_of = last.id if last is not None and last.status in DONE else None
            again = "" if self.retake_of is None else f" (a retake of trial {self.retake_of})"
            self.on_change(f"next: {k + 1}. {entry.planned.text}{again}")

    def retake(self) -> None:
        """Record the last trial's prompt again next, as its retake."""
        if self._idle() and self.last is not None:
            k = self.plan.index_of(self.last.id)
            self.plan.select(self.plan.add(self.last) if k is None else k)
            self.retake_of = self.last.id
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
        if self._start_at is not None:
            self.on_change("a trial is counting down (Space cancels it)")
            return False
        return True

    def close(self, note: str = "quit during the trial") -> None:
        """Cancel a countdown, and stop a running trial as ``interrupted`` (the window
        is closing), with ``note``."""
        self._start_at = None
        if self.active is not None:
            self.stop("interrupted", note=note)


def trial_summary(r: Any) -> str:
    """One line on a stopped trial (status, prompt, counts, drops, sync, QA) and its notes."""
    c = r.counts
    q = (r.sync or {}).get("quality") or {}
    sync = f"sync {q.get('method', 'fit')}" if r.sync else f"no sync ({r.sync_error})"
    qa = (r.qa or {}).get("status", "no qa")
    dropped = sum((c.get("dropped") or {}).values())
    line = (
        f"trial {r.id}: {r.status}  {r.kind.value} {r.prompt.text!r}  "
        f"{c.get('frames', 0)} frames, {c.get('audio_samples', 0)} samples, "
        f"dropped {dropped}, {sync}, qa {qa}"
    )
    return line + "".join(f"\n  note: {n}" for n in r.notes)
