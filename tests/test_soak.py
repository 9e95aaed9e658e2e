"""The soak test's short form (emacap.simulators.soak; benchmarks/soak.py is the long one):
a protocol recorded over TCP from the simulator with every fault, a second recorder, a
SIGKILL inside a trial, a resume and a device restart. Bounded: 35-65 s of wall time at
3x real time (a load of 10 on 2 cores); every fault waits on the recorder's trial log or
a deadline within a trial, never a fixed time."""

from __future__ import annotations

from emacap.simulators.soak import SoakPlan, run_soak


def _about(report, word: str) -> list[str]:
    return [p for p in report.problems if word in p]


def test_a_short_soak_with_every_fault(tmp_path):
    plan = SoakPlan(trials=5, trial_s=4.0, speed=3.0)
    report = run_soak(plan, tmp_path)
    print(report.summary())
    s = report.summary()
    # every prompt recorded, the cut one again after the resume
    assert len(report.trials) >= plan.trials + 1, s
    # the second recorder is refused in one line while the first records a trial, and
    # does not touch that trial
    assert report.second_recorder.get("returncode") not in (0, 3, None), s
    assert not _about(report, "second recorder"), s
    # the SIGKILL landed inside a trial, which is recovered (not lost) and its prompt
    # offered again on resume
    assert not _about(report, "SIGKILL"), s
    assert report.kill.get("open") is True, s
    # every stored frame is one the device sent; every lost one is tied to a fault
    for t in report.trials:
        assert t.frames_stored > 0, f"trial {t.id}: nothing stored\n{s}"
        assert "unexplained" not in t.lost, f"trial {t.id}: {t.lost}\n{s}"
    assert not _about(report, "never sent") and not _about(report, "no frame"), s
    # every trial's status matches its faults
    assert not _about(report, "status"), s
    for t in report.trials:
        assert t.status in t.expected_status.split("|"), f"trial {t.id}\n{s}"
    # the sync bound (0.5 audio sample against the ground truth) in every pulses trial
    assert not _about(report, "sync error"), s
    # QA flags the reference that came loose inside a trial (asserted where it did)
    assert not _about(report, "not flagged"), s
    # the recorder's memory is flat, and nothing else broke
    assert not _about(report, "memory grew"), s
    assert not report.problems, s
