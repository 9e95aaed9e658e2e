"""The operator window drives a whole simulated session by key presses (pytest-qt,
offscreen); the trial states are asserted in session.json. The participant
window follows the prompt, the recording state and its font size."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from PySide6 import QtCore, QtGui
from PySide6.QtWidgets import QApplication

from emacap.acquisition import AudioSettings, Protocol, Session
from emacap.acquisition.device_audio import device_audio
from emacap.acquisition.monitor import QaMonitor
from emacap.acquisition.plan import PromptState
from emacap.acquisition.protocol import TrialKind, load_prompts
from emacap.acquisition.recorder import Recorder
from emacap.acquisition.session import TrialRecord
from emacap.devices import open_device
from emacap.errors import UsageError
from emacap.formats.sidecar import read_json
from emacap.viewer.operator import OperatorWindow, ParticipantWindow, TrialControl
from emacap.viewer.participant import FIXATION, MAX_PT
from emacap.viewer.qtapp import application

Key = QtCore.Qt.Key
ROOT = Path(__file__).parent.parent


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


def _manifest_trials(directory):
    """session.json's trials through the session's own reader."""
    return [TrialRecord.from_dict(t) for t in read_json(directory / "session.json")["trials"]]


def _operator(qtbot, control, monitor=None, participant=None):
    win = OperatorWindow(control, monitor, participant)
    qtbot.addWidget(win)
    win.show()
    qtbot.waitExposed(win)
    qtbot.waitUntil(lambda: QApplication.focusWidget() is not None, timeout=5000)
    return win


def _press(qtbot, win, key, text: str | None = None):
    """A real key event on whatever widget has the focus (as a keyboard sends it)."""
    focused = QApplication.focusWidget()
    assert focused is not None and focused.window() is win, focused
    if text is None:
        qtbot.keyClick(focused, key)
    else:
        qtbot.keyClicks(focused, text)


def _record(qtbot, win, seconds: float = 0.3):
    """Space, until the trial has ``seconds`` of device time, Space."""
    control, rec = win.control, win.control.recorder
    _press(qtbot, win, Key.Key_Space)
    qtbot.waitUntil(lambda: control.recording, timeout=10000)
    qtbot.waitUntil(lambda: rec.status().seconds >= seconds, timeout=10000)
    _press(qtbot, win, Key.Key_Space)
    assert not control.recording


def test_the_keys_work_from_the_start_and_are_never_typed_into_the_note(qtbot, rig):
    session, rec, monitor, plan = rig
    application(offscreen=True)
    control = TrialControl(session, rec, plan)
    win = _operator(qtbot, control, monitor)
    assert QApplication.focusWidget() is not win.note_edit
    _record(qtbot, win)  # Space works at once
    assert [t["status"] for t in _trials(session)] == ["ok"]
    _press(qtbot, win, Key.Key_X)  # a key of no step: nothing typed anywhere
    _press(qtbot, win, Key.Key_Q)  # Q quits (asks first: the protocol is not finished)
    assert win.isVisible() and win.message.text().startswith("quit the session?")
    _press(qtbot, win, Key.Key_Escape)
    assert win.note_edit.text() == "" and win.message.text() == "not quitting"
    _press(qtbot, win, Key.Key_T)  # T enters the note; there the letters are text
    assert QApplication.focusWidget() is win.note_edit
    _press(qtbot, win, None, "xq n")
    assert win.note_edit.text() == "xq n" and win.isVisible() and control.plan.cursor == 1
    _press(qtbot, win, Key.Key_Escape)  # Escape leaves it, nothing journalled
    assert QApplication.focusWidget() is win.plan
    assert not read_json(session.directory / "session.json").get("notes")
    assert _trials(session)[0]["notes"] == []
    _press(qtbot, win, Key.Key_N)  # a key again, not text
    assert control.plan.cursor == 2 and win.note_edit.text() == "xq n"
    qtbot.mouseClick(win.note_edit, QtCore.Qt.MouseButton.LeftButton)  # a click enters it too
    assert QApplication.focusWidget() is win.note_edit
    _press(qtbot, win, None, "!")
    _press(qtbot, win, Key.Key_Return)  # Enter adds the note to the last trial, and leaves
    assert _trials(session)[0]["notes"] == ["xq n!"] and QApplication.focusWidget() is win.plan
    _press(qtbot, win, Key.Key_Q)
    _press(qtbot, win, Key.Key_Q)  # confirmed
    assert not win.isVisible()


def test_a_protocol_run_from_the_keyboard_and_the_plan_agree_with_session_json(qtbot, rig):
    """A retake, a skip recorded later, a note and a bad mark, all by key presses on the
    focused widget; the total stays the plan's; each prompt's takes and state are
    what session.json (read back through the session's reader) says."""
    session, rec, monitor, plan = rig
    application(offscreen=True)
    participant = ParticipantWindow(font_pt=40)
    qtbot.addWidget(participant)
    control = TrialControl(session, rec, plan)
    win = _operator(qtbot, control, monitor, participant)
    rows = lambda: [win.plan.item(k).text() for k in range(win.plan.count())]  # noqa: E731
    assert len(rows()) == 4 and win.progress.format() == "0 of 4 prompts done"
    assert participant.prompt.text() == FIXATION  # between trials: no prompt yet

    _record(qtbot, win)  # 1: biteplate
    _record(qtbot, win)  # 2: the birch canoe
    _press(qtbot, win, Key.Key_R)  # retaken
    assert (
        "retake of trial 2" in win.prompt.text() and win.progress.format() == "2 of 4 prompts done"
    )
    _record(qtbot, win)  # 3: its retake
    assert win.plan.count() == 4 and win.progress.format() == "2 of 4 prompts done"  # not 2 of 5
    assert rows()[1].startswith("✓") and "retaken, 2 takes (trials 2, 3)" in rows()[1]
    _press(qtbot, win, Key.Key_N)  # skip "slid on the planks"
    assert rows()[2].startswith("↷") and "[skipped]" in rows()[2]
    assert win.buttons["skip"].text() == "Skip (N)"
    _record(qtbot, win)  # 4: glue the sheet
    _press(qtbot, win, Key.Key_B)  # bad
    _press(qtbot, win, Key.Key_T)
    _press(qtbot, win, None, "cough at the end")
    _press(qtbot, win, Key.Key_Return)
    assert QApplication.focusWidget() is win.plan
    assert (
        rows()[3].startswith("✗") and "bad, 1 take (trial 4), 1 note: cough at the end" in rows()[3]
    )
    # the skipped prompt is neither ticked nor done, and nothing else is left
    assert win.progress.format() == "3 of 4 prompts done" and control.current is None
    assert "1 skipped" in win.prompt.text()
    _press(qtbot, win, Key.Key_Q)  # not finished: asked
    assert win.isVisible() and win.message.text().startswith("quit the session? 1 of 4")
    _press(qtbot, win, Key.Key_Escape)
    for _ in range(3):  # back to the skipped prompt: down the plan from its top
        _press(qtbot, win, Key.Key_Down)
    assert control.current == plan[2] and control.retake_of is None
    _record(qtbot, win)  # 5: slid on the planks, recorded later
    assert rows()[2].startswith("✓") and "recorded, 1 take (trial 5)" in rows()[2]
    assert (
        win.progress.format() == "4 of 4 prompts done" and win.prompt.text() == "all prompts done"
    )
    assert participant.prompt.text() == FIXATION
    _press(qtbot, win, Key.Key_Q)  # finished: Q quits at once
    assert not win.isVisible()

    trials = _manifest_trials(session.directory)
    assert [(t.id, t.prompt.text, t.status, t.retake_of) for t in trials] == [
        (1, plan[0].text, "ok", None),
        (2, "the birch canoe", "retake", None),
        (3, "the birch canoe", "ok", 2),
        (4, "glue the sheet", "bad", None),
        (5, "slid on the planks", "ok", None),
    ]
    assert "cough at the end" in trials[3].notes
    # the plan, prompt by prompt, as session.json has it
    for entry in control.plan.entries:
        mine = [t for t in trials if t.prompt == entry.planned]
        assert [t.id for t in entry.takes] == [t.id for t in mine]
        assert [t.status for t in entry.takes] == [t.status for t in mine]
        assert entry.notes == [n for t in mine for n in t.notes]
    assert [e.state for e in control.plan.entries] == [
        PromptState.RECORDED,
        PromptState.RETAKEN,
        PromptState.RECORDED,
        PromptState.BAD,
    ]
    assert control.plan.done == 4 and all(t.counts["frames"] > 50 for t in trials)


def test_a_click_on_the_plan_chooses_the_prompt_recorded_next(qtbot, rig):
    session, rec, monitor, plan = rig
    application(offscreen=True)
    control = TrialControl(session, rec, plan)
    win = _operator(qtbot, control, monitor)
    item = win.plan.item(3)
    qtbot.mouseClick(win.plan.viewport(), QtCore.Qt.MouseButton.LeftButton,
                     pos=win.plan.visualItemRect(item).center())  # fmt: skip
    assert control.current == plan[3] and win.prompt.text().endswith("glue the sheet")
    _press(qtbot, win, Key.Key_Space)  # recording: a click changes nothing
    qtbot.waitUntil(lambda: control.recording, timeout=10000)
    qtbot.mouseClick(win.plan.viewport(), QtCore.Qt.MouseButton.LeftButton,
                     pos=win.plan.visualItemRect(win.plan.item(0)).center())  # fmt: skip
    assert control.current == plan[3] and win.plan.currentRow() == 3
    assert win.message.text() == "stop the trial first (Space)"
    qtbot.waitUntil(lambda: rec.status().seconds >= 0.3, timeout=10000)
    _press(qtbot, win, Key.Key_Space)
    assert control.current == plan[0]  # then on from the first prompt still to do
    assert [t["prompt"]["text"] for t in _trials(session)] == ["glue the sheet"]


def test_keys_that_need_a_stopped_trial_say_so_and_change_nothing(qtbot, rig):
    session, rec, monitor, plan = rig
    application(offscreen=True)
    control = TrialControl(session, rec, plan)
    win = _operator(qtbot, control, monitor)
    _press(qtbot, win, Key.Key_Space)
    for k in (Key.Key_N, Key.Key_R, Key.Key_B, Key.Key_Down):
        _press(qtbot, win, k)
        assert win.message.text() == "stop the trial first (Space)"
    assert control.plan.cursor == 0 and control.recording
    qtbot.waitUntil(lambda: rec.status().seconds >= 0.3, timeout=10000)
    _press(qtbot, win, Key.Key_Space)
    assert [t["status"] for t in _trials(session)] == ["ok"]
    assert win.progress.value() == 1 and win.progress.format() == "1 of 4 prompts done"


def test_quit_during_a_trial_and_the_quit_button_ask_first(qtbot, rig):
    session, rec, monitor, plan = rig
    application(offscreen=True)
    control = TrialControl(session, rec, plan)
    win = _operator(qtbot, control, monitor)
    quit_button = win.buttons["quit"]
    assert quit_button.text() == "Quit (Q)"
    qtbot.mouseClick(quit_button, QtCore.Qt.MouseButton.LeftButton)  # nothing done yet: asked
    assert win.isVisible() and "4 of 4 prompts are not done" in win.message.text()
    _press(qtbot, win, Key.Key_Escape)
    win.close()  # the window's own close button asks too
    assert win.isVisible() and "not done" in win.message.text()
    _press(qtbot, win, Key.Key_Escape)
    _press(qtbot, win, Key.Key_Space)
    qtbot.waitUntil(lambda: rec.status().seconds >= 0.3, timeout=10000)
    _press(qtbot, win, Key.Key_Q)
    assert control.recording and win.message.text() == win.QUIT_ASK
    qtbot.mouseClick(quit_button, QtCore.Qt.MouseButton.LeftButton)  # confirmed by the button
    assert not control.recording and not win.isVisible()
    assert [t["status"] for t in _trials(session)] == ["interrupted"]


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
    control = TrialControl(session, rec, plan, countdown_s=1)
    win = _operator(qtbot, control, monitor, participant)
    _press(qtbot, win, Key.Key_Space)
    assert control.counting and not control.recording and participant.prompt.text() == "1"
    _press(qtbot, win, Key.Key_Space)  # Space during the countdown cancels it
    assert not control.counting and participant.prompt.text() == FIXATION
    _press(qtbot, win, Key.Key_Space)
    assert win.buttons["start"].text() == "Cancel (Space)"
    _press(qtbot, win, Key.Key_N)  # no other step while it counts
    assert "counting down" in win.message.text() and control.plan.cursor == 0
    qtbot.waitUntil(lambda: control.recording, timeout=5000)
    assert participant.indicator.text() == "● REC" and "bite plate" in participant.prompt.text()
    qtbot.waitUntil(lambda: rec.status().seconds >= 0.3, timeout=10000)
    _press(qtbot, win, Key.Key_Space)  # stopping needs no countdown
    assert [t["status"] for t in _trials(session)] == ["ok"]
    assert participant.prompt.text() == FIXATION and participant.indicator.text() == ""


def test_participant_font_size_keys(qtbot):
    application(offscreen=True)
    p = ParticipantWindow(font_pt=40)
    qtbot.addWidget(p)
    qtbot.keyClick(p, Key.Key_Plus)
    assert p.font_pt == 44 and p.prompt.font().pointSize() == 44  # the cross fits at 44
    qtbot.keyClick(p, Key.Key_Plus, QtCore.Qt.KeyboardModifier.ShiftModifier)  # "+" as typed
    qtbot.keyClick(p, Key.Key_Minus)
    qtbot.keyClick(p, Key.Key_Minus)
    qtbot.keyClick(p, Key.Key_Minus)
    assert p.font_pt == 36
    p.set_font_size(1000)
    assert p.font_pt == MAX_PT
    p.show_rest()
    assert p.prompt.text() == FIXATION
    blank = ParticipantWindow(fixation=False)
    qtbot.addWidget(blank)
    assert blank.prompt.text() == ""


def _fits(label) -> bool:
    rect = label.contentsRect()
    flags = int((QtCore.Qt.AlignmentFlag.AlignCenter | QtCore.Qt.TextFlag.TextWordWrap).value)
    got = QtGui.QFontMetrics(label.font(), label).boundingRect(rect, flags, label.text())
    return rect.contains(got) and got.width() <= rect.width() and got.height() <= rect.height()


@pytest.mark.parametrize("size", [(1252, 216), (800, 600), (1920, 1080)])
def test_the_prompt_is_fitted_to_the_window_never_clipped(qtbot, size):
    application(offscreen=True)
    p = ParticipantWindow(font_pt=MAX_PT)
    qtbot.addWidget(p)
    p.resize(*size)
    p.show()
    qtbot.waitExposed(p)
    long = "The quick brown fox jumps over the lazy dog while the birch canoe slid on the smooth planks"
    p.show_prompt(long)
    assert p.size().width() <= size[0] and p.size().height() <= size[1]  # the text never grows it
    assert p.prompt.font().pointSize() < MAX_PT and _fits(p.prompt)
    p.show_prompt("Supercalifragilisticexpialidocious")  # one word, wider than the window at 400 pt
    assert _fits(p.prompt)
    p.resize(size[0] // 2, size[1] // 2)  # a smaller window: fitted again
    qtbot.waitUntil(lambda: p.prompt.width() <= size[0] // 2, timeout=5000)
    assert _fits(p.prompt)
    p.show_prompt("ba")  # a short prompt at the operator's size, if it fits
    assert _fits(p.prompt)


def test_the_participant_window_goes_full_screen_on_the_chosen_screen(qtbot):
    application(offscreen=True)
    p = ParticipantWindow()
    qtbot.addWidget(p)
    with pytest.raises(
        UsageError, match=r"participant_screen: 3 is not a screen of this display \(it has 1: 0-0\)"
    ):
        p.show_on(3)
    p.show_on(0)
    qtbot.waitExposed(p)
    screen = QApplication.screens()[0]
    assert p.isFullScreen() and p.screen() is screen
    assert p.windowFlags() & QtCore.Qt.WindowType.WindowDoesNotAcceptFocus  # never takes the keys


_SECOND_SCREEN = """
import json, sys
from emacap.viewer.participant import ParticipantWindow
from emacap.viewer.qtapp import application
from PySide6.QtWidgets import QApplication
app = application(offscreen=False)  # the offscreen platform of QT_QPA_PLATFORM, with 2 screens
p = ParticipantWindow(font_pt=400)
p.show_on(int(sys.argv[1]) if len(sys.argv) > 1 else None)
p.show_prompt("The birch canoe slid on the smooth planks")
for _ in range(20):
    app.processEvents()
g = p.geometry()
print(json.dumps({"screen": p.screen().name(), "full": p.isFullScreen(),
                  "geometry": [g.x(), g.y(), g.width(), g.height()], "pt": p.prompt.font().pointSize()}))
"""


@pytest.mark.parametrize(
    "arg, name", [(["1"], "participant"), ([], "participant"), (["0"], "operator")]
)
def test_on_a_two_screen_display_the_participant_window_fills_the_chosen_screen(
    tmp_path, arg, name
):
    config = {"screens": [
        {"name": "operator", "x": 0, "y": 0, "width": 1280, "height": 800, "logicalDpi": 96, "logicalBaseDpi": 96, "dpr": 1},
        {"name": "participant", "x": 1280, "y": 0, "width": 1920, "height": 1080, "logicalDpi": 96, "logicalBaseDpi": 96, "dpr": 1},
    ]}  # fmt: skip
    cfg = tmp_path / "screens.json"
    cfg.write_text(json.dumps(config))
    env = {**os.environ, "QT_QPA_PLATFORM": f"offscreen:configfile={cfg}", "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-c", _SECOND_SCREEN, *arg], env=env, capture_output=True,
                       text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout.strip().splitlines()[-1])
    want = next(s for s in config["screens"] if s["name"] == name)
    assert got["screen"] == name and got["full"]
    assert got["geometry"] == [want["x"], want["y"], want["width"], want["height"]]
    assert got["pt"] < 400  # fitted, not clipped


def test_record_gui_runs_the_operator_window_until_q(qtbot, tmp_path, capsys):
    """``emacap record --gui``: the operator window opens on the session, with the live
    view; keys on the focused widget skip the calibration (n n n), record a trial after
    the --countdown (Space, Space), mark it bad (b) and quit (q, asked: the calibration
    was skipped, y); session.json says so."""
    from PySide6.QtTest import QTest

    from emacap.cli.main import main

    application(offscreen=True)
    prompts = tmp_path / "p.txt"
    prompts.write_text("the birch canoe\n")
    d = tmp_path / "s"
    pressed: list[str] = []

    def drive() -> None:
        win = next((w for w in QApplication.topLevelWidgets()
                    if isinstance(w, OperatorWindow) and w.isVisible()), None)  # fmt: skip
        if win is None or QApplication.focusWidget() is None:
            QtCore.QTimer.singleShot(50, drive)
            return
        from emacap.viewer.live import LiveWindow

        pressed.extend(type(w).__name__ for w in QApplication.topLevelWidgets()
                       if isinstance(w, LiveWindow) and w.isVisible())  # fmt: skip
        c = win.control

        def until(what) -> None:
            deadline = time.monotonic() + 20
            while not what() and time.monotonic() < deadline:
                QTest.qWait(20)

        for key, then in ((Key.Key_N, None), (Key.Key_N, None), (Key.Key_N, None),
                          (Key.Key_Space, lambda: c.recording and c.recorder.status().seconds >= 0.3),
                          (Key.Key_Space, None), (Key.Key_B, None), (Key.Key_Q, None),
                          (Key.Key_Y, None)):  # fmt: skip
            if key is Key.Key_Space and not c.recording:
                pressed.append(f"counting {c.counting}")
            QTest.keyClick(QApplication.focusWidget(), key)
            pressed.append(key.name)
            if then is not None:
                until(then)

    QtCore.QTimer.singleShot(100, drive)
    rc = main(["record", "--device", "sim://?seed=8", "--protocol", str(prompts),
               "--subject", "G1", "--out", str(d), "--gui", "--font-size", "30",
               "--countdown", "0.5"])  # fmt: skip
    assert rc == 0 and pressed[-1] == "Key_Y"
    assert pressed[0] == "LiveWindow"  # the operator sees the frames as they come
    assert "counting False" in pressed  # Space started a countdown, not the trial
    trials = _trials_of(d)
    assert [(t["kind"], t["status"]) for t in trials] == [("speech", "bad")]
    assert trials[0]["counts"]["frames"] > 0
    out = capsys.readouterr().out
    assert "1 trial(s): 1 bad" in out
    assert "plan: 1 of 4 prompts done (1 bad), 3 skipped" in out


@pytest.mark.parametrize("extra, error", [
    (["--countdown", "-1"], "--countdown: -1"),
    (["--gui", "--participant-screen", "5"], "--participant-screen: 5 is not a screen of this display (it has 1: 0-0)"),
    (["--gui", "--font-size", "500"], "--font-size: 500 pt is not between 8 and 400"),
])  # fmt: skip
def test_record_refuses_a_bad_countdown_or_screen_in_one_line_before_the_folder(
    tmp_path, capsys, extra, error
):
    from emacap.cli.main import main

    application(offscreen=True)
    prompts = tmp_path / "p.txt"
    prompts.write_text("one\n")
    rc = main(["record", "--device", "sim://", "--protocol", str(prompts), "--subject", "G1",
               "--out", str(tmp_path / "s"), *extra])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and error in err[0], err
    assert not (tmp_path / "s").exists()  # refused before the session folder was made


def _trials_of(d):
    return json.loads((d / "session.json").read_text())["trials"]


def test_prompt_text_is_shown_as_text_not_markup(qtbot):
    participant = ParticipantWindow(font_pt=40)
    qtbot.addWidget(participant)
    assert participant.prompt.textFormat() is QtCore.Qt.TextFormat.PlainText
