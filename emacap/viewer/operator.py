"""The operator's window and the participant's prompt screen for ``emacap record --gui``.

:class:`TrialControl` is the session logic with no Qt in it: the planned trials
still to do, which one is next, start/stop, next, retake, mark bad, notes, over
an :class:`~emacap.acquisition.session.Session` and a running
:class:`~emacap.acquisition.recorder.Recorder` (the same steps as the terminal
keys of ``emacap record``). :class:`OperatorWindow` puts buttons, keys and the
live QA warnings on it; :class:`ParticipantWindow`, for a second screen, shows
the current prompt in large type and whether it is recording.

Keys of the operator window: Space start/stop, N next, R retake the last
trial, B mark the last trial bad, T write a note (Enter adds it), Q quit.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from PySide6 import QtCore, QtGui, QtWidgets

from ..acquisition.control import TrialControl
from ..acquisition.protocol import CALIBRATION_TEXT, PlannedTrial
from .qtapp import KeyBindings

__all__ = ["TrialControl", "OperatorWindow", "ParticipantWindow"]


def prompt_text(planned: PlannedTrial | None) -> str:
    """What the participant reads: the sentence, or a calibration trial's instruction."""
    if planned is None:
        return ""
    return CALIBRATION_TEXT.get(planned.kind, planned.text) if planned.kind.is_calibration else planned.text


class ParticipantWindow(QtWidgets.QWidget):
    """The prompt in large type, and a countdown or a recording indicator. + and -
    change the font size (points)."""

    def __init__(self, font_pt: int = 48) -> None:
        super().__init__()
        self.setWindowTitle("emacap: prompt")
        self.setStyleSheet("background: black; color: white")
        self.indicator = QtWidgets.QLabel("")
        self.indicator.setAlignment(QtCore.Qt.AlignmentFlag.AlignRight)
        self.prompt = QtWidgets.QLabel("")
        self.prompt.setTextFormat(QtCore.Qt.TextFormat.PlainText)  # a prompt is text, never markup
        self.prompt.setWordWrap(True)
        self.prompt.setAlignment(QtCore.Qt.AlignmentFlag.AlignCenter)
        lay = QtWidgets.QVBoxLayout(self)
        lay.addWidget(self.indicator)
        lay.addWidget(self.prompt, 1)
        self.font_pt = 0
        self.set_font_size(font_pt)
        self._count = 0
        self._countdown = QtCore.QTimer(self)
        self._countdown.setInterval(1000)
        self._countdown.timeout.connect(self._tick)
        self._then: Callable[[], None] | None = None
        key, mod = QtCore.Qt.Key, QtCore.Qt.KeyboardModifier
        bigger, smaller = (lambda: self.set_font_size(self.font_pt + 4)), (lambda: self.set_font_size(self.font_pt - 4))
        # "+" is Shift+= on most layouts; "=" alone does it too
        self.keys = KeyBindings(self, {(key.Key_Plus, mod.NoModifier): bigger, (key.Key_Plus, mod.ShiftModifier): bigger,
                                       (key.Key_Equal, mod.NoModifier): bigger, (key.Key_Minus, mod.NoModifier): smaller})  # fmt: skip

    def set_font_size(self, pt: int) -> None:
        self.font_pt = max(12, min(200, int(pt)))
        font = self.prompt.font()
        font.setPointSize(self.font_pt)
        self.prompt.setFont(font)
        small = self.indicator.font()
        small.setPointSize(max(12, self.font_pt // 2))
        self.indicator.setFont(small)

    def show_prompt(self, text: str) -> None:
        self.prompt.setText(text)

    def set_recording(self, on: bool) -> None:
        self._countdown.stop()
        self.indicator.setText("● REC" if on else "")
        self.indicator.setStyleSheet("color: #ff3b30" if on else "")

    def countdown(self, seconds: int, then: Callable[[], None]) -> None:
        """Show ``seconds`` … 1, then call ``then`` (the operator's start)."""
        self._count, self._then = int(seconds), then
        self.indicator.setText(str(self._count))
        self._countdown.start()

    def _tick(self) -> None:
        self._count -= 1
        if self._count > 0:
            self.indicator.setText(str(self._count))
            return
        self._countdown.stop()
        if self._then is not None:
            self._then()


class OperatorWindow(QtWidgets.QMainWindow):
    """Protocol progress, the session steps as buttons and keys, notes and the live QA.

    Parameters
    ----------
    control:
        The :class:`TrialControl` of the session (its ``on_change`` is taken over).
    monitor:
        The recorder's :class:`~emacap.acquisition.monitor.QaMonitor`: its active
        warnings are shown in a red banner across the window, refreshed 4 times
        a second, that stays until they clear.
    participant:
        The participant's window to keep in step, or None.
    countdown_s:
        With a participant window: Space counts down this many seconds on it
        before the trial starts (0: start at once).
    live:
        The live view of the recorder's frames (a
        :class:`~emacap.viewer.live.LiveWindow`), or None. Whenever no trial runs,
        the session's calibration trials are looked at
        (:func:`~emacap.viewer.session_calibration.view_calibration`, computed
        again only when they change): once there is a calibration the live view
        draws in its frame, and once the palate trial is recorded, with its palate.
    """

    def __init__(self, control: TrialControl, monitor: Any = None,
                 participant: ParticipantWindow | None = None, countdown_s: int = 0,
                 live: Any = None) -> None:  # fmt: skip
        super().__init__()
        self.control = control
        self.countdown_s = int(countdown_s)
        self.monitor = monitor
        self.participant = participant
        self.live = live
        self._calibration_shown: Any = None
        control.on_change = self._changed
        self.setWindowTitle(f"emacap record: {control.session.subject}")
        self.banner = QtWidgets.QLabel("")
        self.banner.setWordWrap(True)
        self.banner.setStyleSheet("QLabel { color: white; background: #c0392b; font-size: 16pt; "
                                  "font-weight: bold; padding: 6px }")  # fmt: skip
        self.banner.hide()
        self.progress = QtWidgets.QProgressBar()
        self.prompt = QtWidgets.QLabel("")
        self.prompt.setTextFormat(QtCore.Qt.TextFormat.PlainText)  # a prompt is text, never markup
        self.prompt.setWordWrap(True)
        font = self.prompt.font()
        font.setPointSize(18)
        self.prompt.setFont(font)
        self.plan = QtWidgets.QListWidget()
        self.message = QtWidgets.QLabel("")
        self.status = QtWidgets.QLabel("")
        for quoting in (self.message, self.status):  # they quote notes and file names
            quoting.setTextFormat(QtCore.Qt.TextFormat.PlainText)
        self.note_edit = QtWidgets.QLineEdit()
        self.note_edit.setPlaceholderText("note on the last trial (T, then Enter)")
        self.note_edit.returnPressed.connect(self._add_note)
        buttons = QtWidgets.QHBoxLayout()
        self.buttons: dict[str, QtWidgets.QPushButton] = {}
        for name, label, slot in (("start", "Start (Space)", self.start_stop), ("next", "Next (N)", control.next),
                                  ("retake", "Retake (R)", control.retake), ("bad", "Mark bad (B)", control.mark_bad)):  # fmt: skip
            b = QtWidgets.QPushButton(label)
            b.setFocusPolicy(QtCore.Qt.FocusPolicy.NoFocus)  # Space must not press the focused button
            b.clicked.connect(slot)
            buttons.addWidget(b)
            self.buttons[name] = b
        central = QtWidgets.QWidget()
        lay = QtWidgets.QVBoxLayout(central)
        lay.addWidget(self.banner)
        lay.addWidget(self.progress)
        lay.addWidget(self.prompt)
        lay.addLayout(buttons)
        lay.addWidget(self.note_edit)
        lay.addWidget(QtWidgets.QLabel("protocol (calibration steps first)"))
        lay.addWidget(self.plan, 1)
        lay.addWidget(self.message)
        lay.addWidget(self.status)
        self.setCentralWidget(central)
        self.resize(900, 700)
        key, none = QtCore.Qt.Key, QtCore.Qt.KeyboardModifier.NoModifier
        self.keys = KeyBindings(self, {
            (key.Key_Space, none): self.start_stop,
            (key.Key_N, none): control.next,
            (key.Key_R, none): control.retake,
            (key.Key_B, none): control.mark_bad,
            (key.Key_T, none): self.note_edit.setFocus,
            (key.Key_Q, none): self.quit,
            (key.Key_Y, none): self._confirm_quit,
        })  # fmt: skip
        self._timer = QtCore.QTimer(self)
        self._timer.setInterval(250)
        self._timer.timeout.connect(self.refresh_live)
        self._timer.start()
        self._changed("ready")

    def start_stop(self) -> None:
        """Stop the running trial, or start the next (after the countdown, if any)."""
        c = self.control
        if c.recording or self.participant is None or self.countdown_s <= 0 or c.current is None:
            c.toggle()
        else:
            self.message.setText(f"starting in {self.countdown_s} s")
            self.participant.countdown(self.countdown_s, c.start)

    def _add_note(self) -> None:
        self.control.note(self.note_edit.text())
        self.note_edit.clear()
        self.setFocus()  # the keys act on the window again

    #: what Q during a trial shows; Q again (or Y) then quits
    QUIT_ASK = "a trial is recording: Q (or Y) again quits and keeps it as interrupted"
    _quit_asked = False  # Q was pressed during a trial

    def quit(self) -> None:
        """Q: close the window; during a trial only once asked and confirmed (Q or Y again)."""
        if self.control.recording and not self._quit_asked:
            self._quit_asked = True
            self.message.setText(self.QUIT_ASK)
            return
        self._quit_asked = True
        self.close()

    def _confirm_quit(self) -> None:
        if self._quit_asked:
            self.close()

    def _changed(self, message: str) -> None:
        c = self.control
        self._quit_asked = False  # any step in between: Q asks again
        self.message.setText(message)
        self.progress.setRange(0, max(1, len(c.todo)))
        self.progress.setValue(min(c.i, len(c.todo)))
        self.progress.setFormat(f"{min(c.i, len(c.todo))} of {len(c.todo)} trials")
        cur = c.current
        retake = "" if c.retake_of is None else f"  (retake of trial {c.retake_of})"
        kind = "" if cur is None else f"[{cur.kind.value}] "
        self.prompt.setText("all prompts recorded" if cur is None else f"{kind}{prompt_text(cur)}{retake}")
        self.buttons["start"].setText("Stop (Space)" if c.recording else "Start (Space)")
        self.buttons["start"].setStyleSheet("background: #c0392b; color: white" if c.recording else "")
        self.plan.clear()
        for k, p in enumerate(c.todo):
            mark = "▶ " if k == c.i else "✓ " if k < c.i else "  "
            self.plan.addItem(f"{mark}{k + 1}. {p.kind.value}: {prompt_text(p)}")
        if self.participant is not None:
            self.participant.show_prompt(prompt_text(cur))
            self.participant.set_recording(c.recording)
        if self.live is not None and not c.recording:
            self._update_calibration()

    def _update_calibration(self) -> None:
        from .session_calibration import view_calibration

        view = view_calibration(self.control.session.directory)
        if view is not self._calibration_shown:
            self._calibration_shown = view
            self.live.show_calibration(view)

    def refresh_live(self) -> None:
        """The monitor's active warnings in the banner, and the recorder's status line."""
        if self.monitor is not None:
            active = [w.message for w in self.monitor.snapshot().active]
            self.banner.setText("\n".join(active))
            self.banner.setVisible(bool(active))
        status = getattr(self.control.recorder, "status", None)
        if status is not None:
            now = status()
            self.status.setText(now.line())
            lost = bool(getattr(now, "outage", "") or getattr(now, "failure", ""))
            # the device lost (reconnecting) or given up: the status line in red, bold
            self.status.setStyleSheet("QLabel { color: white; background: #c0392b; "
                                      "font-weight: bold; padding: 4px }" if lost else "")

    def closeEvent(self, event: QtGui.QCloseEvent) -> None:  # noqa: N802 - Qt's name
        if self.control.recording and not self._quit_asked:
            self._quit_asked = True  # the window's close button during a trial: asked too
            self.message.setText(self.QUIT_ASK)
            event.ignore()
            return
        self._timer.stop()
        self.control.close()
        if self.participant is not None:  # the session is over: its prompt screen too
            self.participant.close()
        if self.live is not None:  # and its live view
            self.live.close()
        super().closeEvent(event)
