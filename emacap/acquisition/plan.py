"""The protocol's prompts as an operator works through them: each prompt's state
(pending, recording, recorded, retaken, bad, interrupted, skipped), its takes and
notes, which prompt is next, and what counts as done. No Qt and no I/O: the
operator window of ``emacap record --gui`` and its terminal console show the same
plan (through :class:`~emacap.acquisition.control.TrialControl`).

A prompt's takes are the session's own trial records
(:class:`~emacap.acquisition.session.TrialRecord`, the objects the session updates
when a trial stops, is marked or gets a note), so a state is read from what
``session.json`` says, never kept twice. Only a skip is the plan's own: nothing is
recorded of it, and a resumed session offers a skipped prompt again.

Done means what :meth:`Session.todo <emacap.acquisition.session.Session.todo>`
means: the prompt's latest take is ``ok`` or ``bad``. A skipped prompt is not
done, nor is one whose latest take was interrupted. The total is the number of
planned prompts: a retake is another take of a prompt, not another prompt.
"""

from __future__ import annotations

import enum
from collections.abc import Iterable
from dataclasses import dataclass, field

from ..errors import UsageError
from .protocol import PlannedTrial, TrialKind
from .session import DONE, TrialRecord

__all__ = ["PromptState", "PlanEntry", "PromptPlan", "as_planned"]


class PromptState(str, enum.Enum):
    """Where a planned prompt stands."""

    PENDING = "pending"  #: not recorded, not skipped
    RECORDING = "recording"  #: a take is recording now
    RECORDED = "recorded"  #: one take, ok
    RETAKEN = "retaken"  #: recorded again: the latest of several takes is ok
    BAD = "bad"  #: the latest take is marked bad
    INTERRUPTED = "interrupted"  #: the latest take was cut (a fault, a quit, a crash): to do again
    SKIPPED = "skipped"  #: passed over; it can be selected and recorded later

    @property
    def done(self) -> bool:
        """Whether the prompt counts as done (the session would not offer it again)."""
        return self in (PromptState.RECORDED, PromptState.RETAKEN, PromptState.BAD)

    @property
    def to_do(self) -> bool:
        """Whether moving on offers this prompt (skipped ones only when selected)."""
        return self in (PromptState.PENDING, PromptState.INTERRUPTED)


#: The plan's marker for each state, before the prompt's number.
MARKS = {
    PromptState.PENDING: " ", PromptState.RECORDING: "●", PromptState.RECORDED: "✓",
    PromptState.RETAKEN: "✓", PromptState.BAD: "✗", PromptState.INTERRUPTED: "!",
    PromptState.SKIPPED: "↷",
}  # fmt: skip


def as_planned(planned: PlannedTrial | str) -> PlannedTrial:
    """A planned trial; a bare text is an unplanned speech prompt (as
    :meth:`Session.start_trial <emacap.acquisition.session.Session.start_trial>` takes it)."""
    return PlannedTrial(TrialKind.SPEECH, "", planned) if isinstance(planned, str) else planned


@dataclass
class PlanEntry:
    """One planned prompt and the session's trials of it, oldest first."""

    planned: PlannedTrial
    takes: list[TrialRecord] = field(default_factory=list)
    skipped: bool = False  #: passed over and not recorded since

    @property
    def last(self) -> TrialRecord | None:
        """The latest take, which decides the state."""
        return self.takes[-1] if self.takes else None

    @property
    def state(self) -> PromptState:
        last = self.last
        if last is not None and last.status == "recording":
            return PromptState.RECORDING
        if last is not None and last.status in DONE:
            if last.status == "bad":
                return PromptState.BAD
            return PromptState.RETAKEN if len(self.takes) > 1 else PromptState.RECORDED
        if self.skipped:
            return PromptState.SKIPPED
        return PromptState.PENDING if last is None else PromptState.INTERRUPTED

    @property
    def notes(self) -> list[str]:
        """The notes on every take (the operator's, and the recorder's on faults)."""
        return [n for t in self.takes for n in t.notes]

    def describe(self) -> str:
        """``retaken, 2 takes (trials 3, 5), 1 note: cough``: the state in words."""
        words = [self.state.value]
        if self.takes:
            ids = ", ".join(str(t.id) for t in self.takes)
            words.append(f"{len(self.takes)} take{'s' if len(self.takes) > 1 else ''} "
                         f"(trial{'s' if len(self.takes) > 1 else ''} {ids})")  # fmt: skip
        notes = self.notes
        if notes:
            words.append(f"{len(notes)} note{'s' if len(notes) > 1 else ''}: {notes[-1]}")
        return ", ".join(words)


class PromptPlan:
    """The planned prompts, their states, and the one recorded next (the cursor).

    Parameters
    ----------
    planned:
        The protocol's trials in recording order (:meth:`Protocol.plan
        <emacap.acquisition.protocol.Protocol.plan>`), or bare prompt texts.
    trials:
        The session's trials so far (a resumed session's): each is a take of the
        first planned prompt equal to its own, not done yet if there is such.
    """

    def __init__(
        self, planned: Iterable[PlannedTrial | str], trials: Iterable[TrialRecord] = ()
    ) -> None:
        self.entries = [PlanEntry(as_planned(p)) for p in planned]
        for t in trials:
            if t.status != "recording":
                self._attach(t)
        #: index of the prompt Space records, None when no prompt is left to do
        self.cursor: int | None = self._next_to_do(-1)

    def __len__(self) -> int:
        return len(self.entries)

    @property
    def current(self) -> PlanEntry | None:
        return None if self.cursor is None else self.entries[self.cursor]

    @property
    def done(self) -> int:
        """How many prompts are done (of ``len(plan)``)."""
        return sum(e.state.done for e in self.entries)

    def count(self, state: PromptState) -> int:
        return sum(e.state is state for e in self.entries)

    def index_of(self, trial_id: int) -> int | None:
        """The prompt that trial ``trial_id`` is a take of, if it is one of the plan's."""
        return next(
            (k for k, e in enumerate(self.entries) if any(t.id == trial_id for t in e.takes)), None
        )

    def _attach(self, trial: TrialRecord) -> int | None:
        same = [k for k, e in enumerate(self.entries) if e.planned == trial.prompt]
        if not same:
            return None
        k = next((k for k in same if not self.entries[k].state.done), same[0])
        self.entries[k].takes.append(trial)
        return k

    def add(self, trial: TrialRecord) -> int:
        """The prompt of ``trial`` (one of an earlier run outside this plan) as a planned
        prompt with that take, at the end; its index."""
        self.entries.append(PlanEntry(trial.prompt, [trial]))
        return len(self.entries) - 1

    def _next_to_do(self, after: int) -> int | None:
        """The first prompt to do after index ``after``, wrapping round to the start."""
        n = len(self.entries)
        for step in range(1, n + 1):
            k = (after + step) % n
            if self.entries[k].state.to_do:
                return k
        return None

    def select(self, k: int) -> PlanEntry:
        """Make prompt ``k`` (from 0) the one recorded next: a skipped prompt recorded
        later, or a recorded one recorded again."""
        if not 0 <= k < len(self.entries):
            raise UsageError(f"prompt: {k + 1} is not one of the plan's 1-{len(self.entries)}")
        self.cursor = k
        return self.entries[k]

    def take(self, trial: TrialRecord) -> None:
        """``trial`` has started as a take of the current prompt (no longer skipped)."""
        entry = self.current
        if entry is None:
            raise UsageError("no prompt is selected to record")
        entry.takes.append(trial)
        entry.skipped = False

    def advance(self, after: int | None = None) -> None:
        """Move to the next prompt to do after ``after`` (default: the current one)."""
        start = self.cursor if after is None else after
        self.cursor = self._next_to_do(-1 if start is None else start)

    def skip(self) -> None:
        """Pass over the current prompt (marked skipped unless done) and move on."""
        entry = self.current
        if entry is not None and not entry.state.done:
            entry.skipped = True
        self.advance()

    def row(self, k: int) -> str:
        """Prompt ``k`` as the plan lists it: ``✓  3. speech: the birch canoe  [recorded, 1 take (trial 3)]``;
        the current prompt has ``▶`` after the state's marker."""
        e = self.entries[k]
        here = "▶" if k == self.cursor else " "
        p = e.planned
        text = p.text.replace("\n", " ")
        rate = "" if p.rate in (None, "normal") else f" ({p.rate})"
        return f"{MARKS[e.state]}{here} {k + 1}. {p.kind.value}{rate}: {text}  [{e.describe()}]"

    def summary(self) -> str:
        """``3 of 5 prompts done (1 retaken, 1 bad), 1 skipped, 1 to do``."""
        of = f"{self.done} of {len(self)} prompts done"
        extra = [
            f"{self.count(s)} {s.value}"
            for s in (PromptState.RETAKEN, PromptState.BAD)
            if self.count(s)
        ]
        out = of + (f" ({', '.join(extra)})" if extra else "")
        rest = [
            f"{self.count(s)} {s.value}"
            for s in (PromptState.SKIPPED, PromptState.INTERRUPTED)
            if self.count(s)
        ]
        left = self.count(PromptState.PENDING)
        return ", ".join([out, *rest, *([f"{left} to do"] if left else [])])
