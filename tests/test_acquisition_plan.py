"""The plan of prompts an operator works through (acquisition.plan.PromptPlan): states
read from the session's trial records, what counts as done, skips, a way back to a
skipped prompt, the total that a retake does not change, and a resumed session."""

from __future__ import annotations

import pytest

from emacap.acquisition.plan import PromptPlan, PromptState
from emacap.acquisition.protocol import Prompt, Protocol, TrialKind
from emacap.acquisition.session import TrialRecord
from emacap.errors import UsageError

PLAN = Protocol((Prompt("1", "one"), Prompt("2", "two"), Prompt("3", "three")),
                calibration=(TrialKind.BITEPLATE,)).plan()  # fmt: skip


def _trial(tid: int, k: int, status: str = "ok", **kw) -> TrialRecord:
    return TrialRecord(tid, PLAN[k].kind, PLAN[k], status, **kw)


def test_a_skip_is_neither_done_nor_ticked_and_can_be_recorded_later():
    plan = PromptPlan(PLAN)
    assert plan.cursor == 0 and len(plan) == 4 and plan.done == 0
    plan.skip()
    assert plan.entries[0].state is PromptState.SKIPPED and plan.cursor == 1
    assert plan.done == 0 and plan.row(0).startswith("↷ ") and "✓" not in plan.row(0)
    for tid, k in ((1, 1), (2, 2), (3, 3)):
        plan.take(_trial(tid, k))
        plan.advance()
    assert plan.cursor is None and plan.done == 3  # moving on never offers a skipped prompt
    assert plan.summary() == "3 of 4 prompts done, 1 skipped"
    assert plan.select(0).state is PromptState.SKIPPED  # the way back to it
    plan.take(_trial(4, 0, "recording"))
    assert plan.entries[0].state is PromptState.RECORDING and not plan.entries[0].skipped
    plan.entries[0].takes[-1].status = "ok"  # as the session records its stop
    plan.advance()
    assert plan.entries[0].state is PromptState.RECORDED and plan.done == 4 and plan.cursor is None
    with pytest.raises(UsageError, match=r"prompt: 5 is not one of the plan's 1-4"):
        plan.select(4)


def test_a_retake_is_another_take_of_the_same_prompt_not_another_prompt():
    plan = PromptPlan(PLAN)
    first = _trial(1, 0)
    plan.take(first)
    plan.advance()
    plan.select(0)
    first.status = "retake"  # the session marks it when its retake starts
    plan.take(_trial(2, 0, notes=["cough"]))
    plan.advance()
    e = plan.entries[0]
    assert len(plan) == 4 and plan.done == 1 and plan.cursor == 1
    assert e.state is PromptState.RETAKEN and [t.id for t in e.takes] == [1, 2]
    assert plan.row(0) == ("✓  1. biteplate: Hold the bite plate between the teeth, still  "
                           "[retaken, 2 takes (trials 1, 2), 1 note: cough]")  # fmt: skip
    plan.entries[0].takes[-1].status = "bad"
    assert e.state is PromptState.BAD and e.state.done and plan.row(0).startswith("✗")


def test_an_interrupted_take_is_offered_again_and_bad_counts_as_done():
    plan = PromptPlan(PLAN, [_trial(1, 0, "bad"), _trial(2, 1, "interrupted")])
    assert [e.state for e in plan.entries] == [
        PromptState.BAD,
        PromptState.INTERRUPTED,
        PromptState.PENDING,
        PromptState.PENDING,
    ]
    assert plan.cursor == 1 and plan.done == 1  # as Session.todo: bad is done, interrupted not
    plan.skip()
    assert plan.entries[1].state is PromptState.SKIPPED and plan.cursor == 2


def test_a_resumed_session_shows_its_earlier_trials_as_takes_and_starts_at_the_first_to_do():
    earlier = [_trial(1, 0), _trial(2, 1, "retake"), _trial(3, 1, retake_of=2), _trial(4, 3),
               TrialRecord(5, TrialKind.SPEECH, PLAN[2], "recording")]  # fmt: skip
    plan = PromptPlan(PLAN, earlier)
    assert [len(e.takes) for e in plan.entries] == [1, 2, 0, 1]  # a cut trial is no take yet
    assert plan.cursor == 2 and plan.summary() == "3 of 4 prompts done (1 retaken), 1 to do"


def test_bare_texts_are_speech_prompts():
    plan = PromptPlan(["a prompt"])
    assert plan.current is not None and plan.current.planned.kind is TrialKind.SPEECH
    assert plan.row(0) == " ▶ 1. speech: a prompt  [pending]"
