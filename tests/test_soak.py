"""The soak test's short form (emacap.simulators.soak; benchmarks/soak.py is the long one):
a protocol recorded over TCP from the simulator with every fault, a second recorder, a
SIGKILL and a resume. Bounded: about 30 s of wall time at twice real time."""

from __future__ import annotations

from emacap.simulators.soak import SoakPlan, run_soak


def test_a_short_soak_loses_nothing_no_fault_explains_and_refuses_the_second_recorder(tmp_path):
    report = run_soak(SoakPlan(trials=6, trial_s=2.0, speed=2.0), tmp_path)
    print(report.summary())
    assert len(report.trials) >= 6, report.summary()
    # the second recorder is refused in one line, and the first goes on
    assert report.second_recorder["returncode"] not in (0, None), report.second_recorder
    assert len(report.second_recorder["stderr"].splitlines()) == 1, report.second_recorder
    # every stored frame is one the device sent, and every lost one is tied to a fault
    for t in report.trials:
        assert t.frames_stored > 0, f"trial {t.id}: nothing stored"
        assert "unexplained" not in t.lost, f"trial {t.id}: {t.lost} (faults {t.faults})"
    assert not [p for p in report.problems if "never sent" in p or "no frame" in p], \
        report.problems
    # the recorder's memory is flat
    assert not [p for p in report.problems if "memory grew" in p], report.problems
    # not asserted yet (see report.problems and docs/benchmarks.md, "Soak"): each trial's
    # status against its faults and the sync bound, whose harness checks are unverified
