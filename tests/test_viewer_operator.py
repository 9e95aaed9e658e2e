"""The operator window drives a whole simulated session by key presses (pytest-qt,
offscreen); the trial states are asserted in session.json. The participant
window follows the prompt, the recording state and its font size."""

from __future__ import annotations

import json

import pytest
from PySide6 import QtCore

from emacap.acquisition import AudioSettings, Protocol, Session
from emacap.acquisition.device_audio import device_audio
from emacap.acquisition.monitor import QaMonitor
from emacap.acquisition.protocol import TrialKind, load_prompts
from emacap.acquisition.recorder import Recorder
from emacap.devices import open_device
from emacap.viewer.operator import OperatorWindow, ParticipantWindow, TrialControl
from emacap.viewer.qtapp import application

Key = QtCore.Qt.Key


@pytest.fixture
def rig(tmp_path):
    prompts = tmp_path / "p.txt"
    prompts.write_text("the birch canoe\nslid on the planks\nglue the sheet\n")
    protocol = Protocol(load_prompts(prompts), calibration=(TrialKind.BITEPLATE,))
    dev = open_device("sim://?seed=6")
    audio = device_audio(dev)
    assert audio is not None
    session = Session.create(tmp_path / "s", subject="S1", layout=dev.simulator.layout,
                             rate_hz=dev.info.rate_hz,
                             audio=AudioSettings(audio.rate_hz, audio.channels, 1, "sim"))  # fmt: skip
    monitor = QaMonitor(session.layout, dev.info.rate_hz, sync_channel=1)
    rec = Recorder(dev, audio, taps=[monitor]).start()
    yield session, rec, monitor, protocol.plan()
    rec.close()
    session.close()
    dev.close()


def _trials(session):
    return json.loads((session.directory / "session.json").read_text())["trials"]


def test_a_whole_session_by_keys(qtbot, rig):
    session, rec, monitor, plan = rig
    application(offscreen=True)
    participant = ParticipantWindow(font_pt=40)
    qtbot.addWidget(participant)
    control = TrialControl(session, rec, plan)
    win = OperatorWindow(control, monitor, participant)
    qtbot.addWidget(win)
    win.show()
    qtbot.waitExposed(win)
    assert [p.kind for p in plan] == [TrialKind.BITEPLATE] + [TrialKind.SPEECH] * 3
    assert "bite plate" in participant.prompt.text()  # the calibration step's instruction

    def record():
        qtbot.keyClick(win, Key.Key_Space)
        assert control.recording and participant.indicator.text() == "● REC"
        qtbot.wait(400)
        qtbot.keyClick(win, Key.Key_Space)
        assert not control.recording and participant.indicator.text() == ""

    record()  # biteplate
    assert participant.prompt.text() == "the birch canoe"
    record()  # trial 2: the birch canoe
    qtbot.keyClick(win, Key.Key_B)  # it was bad
    assert _trials(session)[1]["status"] == "bad"
    qtbot.keyClick(win, Key.Key_R)  # and is retaken
    assert participant.prompt.text() == "the birch canoe" and "retake of trial 2" in win.prompt.text()
    record()  # trial 3: the retake
    qtbot.keyClick(win, Key.Key_T)  # a note on it
    qtbot.keyClicks(win.note_edit, "cough at the end")
    qtbot.keyClick(win.note_edit, Key.Key_Return)
    qtbot.keyClick(win, Key.Key_N)  # skip "slid on the planks"
    assert participant.prompt.text() == "glue the sheet"
    qtbot.keyClick(win, Key.Key_Space)
    qtbot.wait(300)
    qtbot.keyClick(win, Key.Key_Q)  # quit while recording: asked first
    assert control.recording and win.message.text() == win.QUIT_ASK
    qtbot.keyClick(win, Key.Key_Y)  # confirmed: trial 4 interrupted
    assert not control.recording

    trials = _trials(session)
    assert [(t["kind"], t["prompt"]["text"], t["status"], t["retake_of"]) for t in trials] == [
        ("biteplate", plan[0].text, "ok", None),
        ("speech", "the birch canoe", "retake", None),  # marked bad, then retaken
        ("speech", "the birch canoe", "ok", 2),
        ("speech", "glue the sheet", "interrupted", None),
    ]
    assert "cough at the end" in trials[2]["notes"]
    assert all(t["counts"]["frames"] > 50 for t in trials)


def test_keys_that_need_a_stopped_trial_say_so_and_change_nothing(qtbot, rig):
    session, rec, monitor, plan = rig
    application(offscreen=True)
    control = TrialControl(session, rec, plan)
    win = OperatorWindow(control, monitor)
    qtbot.addWidget(win)
    qtbot.keyClick(win, Key.Key_Space)
    for k in (Key.Key_N, Key.Key_R, Key.Key_B):
        qtbot.keyClick(win, k)
        assert win.message.text() == "stop the trial first (Space)"
    assert control.i == 0 and control.recording
    qtbot.wait(300)
    qtbot.keyClick(win, Key.Key_Space)
    assert [t["status"] for t in _trials(session)] == ["ok"]
    assert win.progress.value() == 1 and win.progress.format() == "1 of 4 trials"


def test_qa_warnings_show_in_the_banner(qtbot, rig):
    session, rec, monitor, plan = rig
    application(offscreen=True)
    win = OperatorWindow(TrialControl(session, rec, plan), monitor)
    qtbot.addWidget(win)
    # the simulator's spare channels 14-16 are unused, so nothing is lost: a sensor that
    # is, shows. Wait for the monitor to judge (lost after 200 ms untracked).
    qtbot.waitUntil(lambda: monitor.snapshot().frames > 100, timeout=5000)
    win.refresh_live()
    active = monitor.snapshot().active
    assert win.banner.isVisible() == bool(active)
    assert all(w.message in win.banner.text() for w in active)


def test_a_countdown_on_the_participant_screen_comes_before_the_start(qtbot, rig):
    session, rec, monitor, plan = rig
    application(offscreen=True)
    participant = ParticipantWindow()
    qtbot.addWidget(participant)
    control = TrialControl(session, rec, plan)
    win = OperatorWindow(control, monitor, participant, countdown_s=1)
    qtbot.addWidget(win)
    qtbot.keyClick(win, Key.Key_Space)
    assert not control.recording and participant.indicator.text() == "1"
    qtbot.waitUntil(lambda: control.recording, timeout=5000)
    assert participant.indicator.text() == "● REC"
    qtbot.wait(300)
    qtbot.keyClick(win, Key.Key_Space)  # stopping needs no countdown
    assert [t["status"] for t in _trials(session)] == ["ok"]


def test_participant_font_size_keys(qtbot):
    application(offscreen=True)
    p = ParticipantWindow(font_pt=40)
    qtbot.addWidget(p)
    qtbot.keyClick(p, Key.Key_Plus)
    assert p.font_pt == 44 and p.prompt.font().pointSize() == 44
    qtbot.keyClick(p, Key.Key_Plus, QtCore.Qt.KeyboardModifier.ShiftModifier)  # "+" as typed
    qtbot.keyClick(p, Key.Key_Minus)
    qtbot.keyClick(p, Key.Key_Minus)
    qtbot.keyClick(p, Key.Key_Minus)
    assert p.font_pt == 36
    p.set_font_size(1000)
    assert p.font_pt == 200
    started = []
    p.countdown(2, lambda: started.append(True))
    assert p.indicator.text() == "2"
    qtbot.waitUntil(lambda: started == [True], timeout=5000)


def test_record_gui_runs_the_operator_window_until_q(qtbot, tmp_path, capsys):
    """``emacap record --gui``: the operator window opens on the session, with the live
    view; keys record a trial (Space, Space), mark it bad (b) and quit (q);
    session.json says so."""
    from PySide6.QtTest import QTest
    from PySide6.QtWidgets import QApplication

    from emacap.cli.main import main

    application(offscreen=True)
    prompts = tmp_path / "p.txt"
    prompts.write_text("the birch canoe\n")
    d = tmp_path / "s"
    pressed: list[str] = []

    def drive() -> None:
        win = next((w for w in QApplication.topLevelWidgets()
                    if isinstance(w, OperatorWindow) and w.isVisible()), None)  # fmt: skip
        if win is None:
            QtCore.QTimer.singleShot(50, drive)
            return
        from emacap.viewer.live import LiveWindow

        pressed.extend(type(w).__name__ for w in QApplication.topLevelWidgets()
                       if isinstance(w, LiveWindow) and w.isVisible())  # fmt: skip
        for key, wait_ms in ((Key.Key_N, 50), (Key.Key_N, 50), (Key.Key_N, 50),
                             (Key.Key_Space, 600), (Key.Key_Space, 300), (Key.Key_B, 100),
                             (Key.Key_Q, 0)):  # fmt: skip
            QTest.keyClick(win, key)
            pressed.append(key.name)
            QTest.qWait(wait_ms)

    QtCore.QTimer.singleShot(100, drive)
    rc = main(["record", "--device", "sim://?seed=8", "--protocol", str(prompts),
               "--subject", "G1", "--out", str(d), "--gui", "--font-size", "30"])  # fmt: skip
    assert rc == 0 and pressed[-1] == "Key_Q"
    assert pressed[0] == "LiveWindow"  # the operator sees the frames as they come
    trials = _trials_of(d)
    assert [(t["kind"], t["status"]) for t in trials] == [("speech", "bad")]
    assert trials[0]["counts"]["frames"] > 0
    assert "1 trial(s): 1 bad" in capsys.readouterr().out


def _trials_of(d):
    return json.loads((d / "session.json").read_text())["trials"]


def test_prompt_text_is_shown_as_text_not_markup(qtbot):
    participant = ParticipantWindow(font_pt=40)
    qtbot.addWidget(participant)
    assert participant.prompt.textFormat() is QtCore.Qt.TextFormat.PlainText
