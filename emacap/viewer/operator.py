"""The operator's window for ``emacap record --gui``.

:class:`TrialControl` is the session logic with no Qt in it: the plan of
prompts and their states (:class:`~emacap.acquisition.plan.PromptPlan`), which
one is next, the countdown, start/stop, skip, retake, mark bad, notes, over an
:class:`~emacap.acquisition.session.Session` and a running
:class:`~emacap.acquisition.recorder.Recorder` (the same steps as the terminal
keys of ``emacap record``). :class:`OperatorWindow` puts buttons, keys, the plan
and the live QA warnings on it; :class:`~emacap.viewer.participant.ParticipantWindow`,
on the participant's screen, shows the prompt while its trial records.

Keys of the operator window, wherever its focus is (except while a note is
typed): Space start/stop (or cancel the countdown), N skip, R retake the last
trial, B mark the last trial bad, T write a note (Enter adds it, Escape leaves
it), Up/Down (or a click on the plan) choose the prompt recorded next, + and -
the participant's type size, Q quit (asked to confirm while the session is not
finished: Q or Y again).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from PySide6 import QtCore, QtGui, QtWidgets

from ..acquisition.control import TrialControl
from ..acquisition.plan import PromptState
from ..acquisition.protocol import CALIBRATION_TEXT, PlannedTrial
from .participant import ParticipantWindow
from .qtapp import KeyBindings

__all__ = ["TrialControl", "OperatorWindow", "ParticipantWindow"]


def prompt_text(planned: PlannedTrial | None) -> str:
    """What the participant reads: the sentence, or a calibration trial's instruction."""
    if planned is None:
        return ""
    return (
        CALIBRATION_TEXT.get(planned.kind, planned.text)
        if planned.kind.is_calibration
        else planned.text
    )


#: the plan's text colour for each state (the rest black)
_STATE_COLOURS = {
    PromptState.RECORDING: "#c0392b", PromptState.RECORDED: "#1e7b34", PromptState.RETAKEN: "#1e7b34",
    PromptState.BAD: "#c0392b", PromptState.INTERRUPTED: "#b35900", PromptState.SKIPPED: "#7f7f7f",
}  # fmt: skip


class PlanList(QtWidgets.QListWidget):
    """The plan, one row a prompt. The arrows and a click choose the prompt recorded
    next (:attr:`chosen`; rows set by the program, or by the list itself when it
    takes the focus, are no choice). Typing never jumps to a row: the letters are
    the operator's keys."""

    chosen = QtCore.Signal(int)  #: the operator moved to this row

    def keyboardSearch(self, search: str) -> None:  # noqa: N802 - Qt's name
        pass

    def _by_operator(self, handle: Callable[[Any], None], event: Any) -> None:
        before = self.currentRow()
        handle(event)
        if self.currentRow() != before and self.currentRow() >= 0:
            self.chosen.emit(self.currentRow())

    def keyPressEvent(self, event: QtGui.QKeyEvent) -> None:  # noqa: N802 - Qt's name
        self._by_operator(super().keyPressEvent, event)

    def mousePressEvent(self, event: QtGui.QMouseEvent) -> None:  # noqa: N802 - Qt's name
        self._by_operator(super().mousePressEvent, event)

    def focusInEvent(self, event: QtGui.QFocusEvent) -> None:  # noqa: N802 - Qt's name
        row = self.currentRow()
        with QtCore.QSignalBlocker(self):
            super().focusInEvent(event)  # Qt makes the first row current if none is
            self.setCurrentRow(row)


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
        The participant's window to keep in step, or None: the fixation cross (or
        nothing) between trials, the countdown (the control's ``countdown_s``), and
        the prompt while it records.
    live:
        The live view of the recorder's frames (a
        :class:`~emacap.viewer.live.LiveWindow`), or None. Whenever no trial runs,
        the session's calibration trials are looked at
        (:func:`~emacap.viewer.session_calibration.view_calibration`, computed
        again only when they change): once there is a calibration the live view
        draws in its frame, and once the palate trial is recorded, with its palate.
    """

    def __init__(self, control: TrialControl, monitor: Any = None,
                 participant: ParticipantWindow | None = None, live: Any = None) -> None:  # fmt: skip
        super().__init__()
        self.control = control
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
        self.plan = PlanList()
        self.plan.chosen.connect(self._row_chosen)
        self.message = QtWidgets.QLabel("")
        self.status = QtWidgets.QLabel("")
        for quoting in (self.message, self.status):  # they quote notes and file names
            quoting.setTextFormat(QtCore.Qt.TextFormat.PlainText)
        self.note_edit = QtWidgets.QLineEdit()
        self.note_edit.setPlaceholderText(
            "note on the last trial (T or a click; Enter adds it, Escape leaves)"
        )
        # only T or a click enter it: at the start, and after a note, the plan has the
        # focus, so the keys are the window's and are never typed into a note
        self.note_edit.setFocusPolicy(QtCore.Qt.FocusPolicy.ClickFocus)
        self.note_edit.returnPressed.connect(self._add_note)
        self._buttons(control)
        central = QtWidgets.QWidget()
        lay = QtWidgets.QVBoxLayout(central)
        lay.addWidget(self.banner)
        lay.addWidget(self.progress)
        lay.addWidget(self.prompt)
        lay.addLayout(self._button_row)
        lay.addWidget(self.note_edit)
        lay.addWidget(
            QtWidgets.QLabel(
                "protocol (calibration steps first; ↑/↓ or a click: record that prompt next)"
            )
        )
        lay.addWidget(self.plan, 1)
        lay.addWidget(self.message)
        lay.addWidget(self.status)
        self.setCentralWidget(central)
        self.resize(900, 700)
        self._keys(control)
        self._timer = QtCore.QTimer(self)
        self._timer.setInterval(250)
        self._timer.timeout.connect(self.refresh_live)
        self._timer.start()
        self._ticker = QtCore.QTimer(self)  # runs only while a countdown does
        self._ticker.setInterval(50)
        self._ticker.timeout.connect(self._tick)
        self._counted = 0  # the seconds of the countdown shown last
        self._changed(self.KEYS)
        self.plan.setFocus()

    def _buttons(self, control: TrialControl) -> None:
        self._button_row = QtWidgets.QHBoxLayout()
        self.buttons: dict[str, QtWidgets.QPushButton] = {}
        for name, label, slot in (("start", "Start (Space)", control.toggle), ("skip", "Skip (N)", control.next),
                                  ("retake", "Retake (R)", control.retake), ("bad", "Mark bad (B)", control.mark_bad),
                                  ("note", "Note (T)", self.enter_note), ("quit", "Quit (Q)", self.quit)):  # fmt: skip
            b = QtWidgets.QPushButton(label)
            b.setFocusPolicy(
                QtCore.Qt.FocusPolicy.NoFocus
            )  # Space must not press the focused button
            b.clicked.connect(slot)
            self._button_row.addWidget(b)
            self.buttons[name] = b

    def _keys(self, control: TrialControl) -> None:
        key, none = QtCore.Qt.Key, QtCore.Qt.KeyboardModifier.NoModifier
        shift = QtCore.Qt.KeyboardModifier.ShiftModifier
        bindings: dict[tuple[QtCore.Qt.Key, QtCore.Qt.KeyboardModifier], Callable[[], object]] = {
            (key.Key_Space, none): control.toggle,
            (key.Key_N, none): control.next,
            (key.Key_R, none): control.retake,
            (key.Key_B, none): control.mark_bad,
            (key.Key_T, none): self.enter_note,
            (key.Key_Q, none): self.quit,
            (key.Key_Y, none): self._confirm_quit,
            (key.Key_Escape, none): self._not_quitting,
        }  # fmt: skip
        if self.participant is not None:
            part = self.participant
            bigger, smaller = (
                (lambda: part.set_font_size(part.font_pt + 4)),
                (lambda: part.set_font_size(part.font_pt - 4)),
            )
            for k, m in ((key.Key_Plus, none), (key.Key_Plus, shift), (key.Key_Equal, none)):
                bindings[(k, m)] = bigger
            bindings[(key.Key_Minus, none)] = smaller
        # on the window and on the plan, which has the focus whenever no note is typed
        # (the buttons never take it): a key reaches the window's bindings first
        self.keys = KeyBindings(self, bindings)
        self.keys.attach(self.plan)
        if self.live is not None:  # a click into the live view does not take the keys away
            self.keys.attach(self.live)
        self._note_keys = KeyBindings(self.note_edit, {(key.Key_Escape, none): self.leave_note})

    def enter_note(self) -> None:
        """T: type a note on the last trial (Enter adds it, Escape leaves the field)."""
        self.note_edit.setFocus(QtCore.Qt.FocusReason.ShortcutFocusReason)

    def leave_note(self) -> None:
        """Escape in the note: back to the keys; what was typed stays in the field."""
        self.plan.setFocus(QtCore.Qt.FocusReason.ShortcutFocusReason)

    def _add_note(self) -> None:
        self.control.note(self.note_edit.text())
        self.note_edit.clear()
        self.leave_note()  # the keys act on the window again

    def _row_chosen(self, row: int) -> None:
        self.control.select(row)
        self._show_plan()  # refused (a trial runs): the row goes back to the cursor

    #: the first message: what the keys do
    KEYS = "keys: Space start/stop, N skip, R retake, B bad, T note, ↑/↓ choose a prompt, Q quit"
    #: what Q during a trial shows; Q again (or Y) then quits
    QUIT_ASK = "a trial is recording: Q (or Y) again quits and keeps it as interrupted"
    _quit_asked = False  # Q was pressed, and quitting needs a confirmation

    def _quit_question(self) -> str | None:
        """Why quitting needs a confirmation now, or None: a trial records or counts
        down, or the protocol is not finished."""
        c, plan = self.control, self.control.plan
        if c.recording:
            return self.QUIT_ASK
        if c.counting:
            return "a trial is counting down: Q (or Y) again quits, Escape goes on"
        if plan.done < len(plan):
            return (f"quit the session? {len(plan) - plan.done} of {len(plan)} prompts are not done: "
                    "Q (or Y) again quits, Escape goes on")  # fmt: skip
        return None

    def quit(self) -> None:
        """Q or the Quit button: close the window; while the session is not finished only
        once asked and confirmed (Q, Y or the button again)."""
        question = self._quit_question()
        if question is not None and not self._quit_asked:
            self._quit_asked = True
            self.message.setText(question)
            self.message.setStyleSheet(
                "QLabel { background: #f1c40f; font-weight: bold; padding: 4px }"
            )
            return
        self._quit_asked = True
        self.close()

    def _confirm_quit(self) -> None:
        if self._quit_asked:
            self.close()

    def _not_quitting(self) -> None:
        if self._quit_asked:
            self._changed("not quitting")

    def _tick(self) -> None:
        """While a countdown runs: start the trial when it is due, show the seconds left."""
        self.control.tick()
        left = self.control.countdown_left()
        if left is None:
            self._ticker.stop()
            return
        seconds = max(1, math.ceil(left))
        if seconds != self._counted:  # each second once, so a step's message stays until then
            self._counted = seconds
            self.message.setText(f"starting in {seconds} s (Space cancels)")
            if self.participant is not None:
                self.participant.show_countdown(seconds)

    def _changed(self, message: str) -> None:
        c, plan = self.control, self.control.plan
        self._quit_asked = False  # any step in between: Q asks again
        self.message.setText(message)
        self.message.setStyleSheet("")
        self.progress.setRange(0, max(1, len(plan)))
        self.progress.setValue(plan.done)
        self.progress.setFormat(f"{plan.done} of {len(plan)} prompts done")
        self.prompt.setText(self._prompt_line())
        self.buttons["start"].setText("Stop (Space)" if c.recording else
                                      "Cancel (Space)" if c.counting else "Start (Space)")  # fmt: skip
        self.buttons["start"].setStyleSheet(
            "background: #c0392b; color: white" if c.recording else ""
        )
        self._show_plan()
        if c.counting and not self._ticker.isActive():  # a countdown has begun
            self._counted = math.ceil(c.countdown_left() or 0)
            if self.participant is not None:
                self.participant.show_countdown(self._counted)
            self._ticker.start()
        elif not c.counting:
            self._ticker.stop()
        if self.participant is not None:
            if c.recording:
                self.participant.show_prompt(prompt_text(c.current))
            elif not c.counting:
                self.participant.show_rest()
            self.participant.set_recording(c.recording)
        if self.live is not None and not c.recording:
            self._update_calibration()

    def _prompt_line(self) -> str:
        c = self.control
        cur = c.current
        if cur is None:
            skipped = c.plan.count(PromptState.SKIPPED)
            return (f"no prompt left to do; {skipped} skipped: choose one in the plan (↑/↓ or a click)"
                    if skipped else "all prompts done")  # fmt: skip
        retake = "" if c.retake_of is None else f"  (retake of trial {c.retake_of})"
        return f"[{cur.kind.value}] {prompt_text(cur)}{retake}"

    def _show_plan(self) -> None:
        """The plan's rows, updated in place (the current row is the cursor's)."""
        plan = self.control.plan
        while self.plan.count() < len(plan):
            self.plan.addItem("")
        for k, entry in enumerate(plan.entries):
            item = self.plan.item(k)
            item.setText(plan.row(k))
            item.setForeground(QtGui.QColor(_STATE_COLOURS.get(entry.state, "black")))
            item.setToolTip("\n".join(entry.notes))
        self.plan.setCurrentRow(-1 if plan.cursor is None else plan.cursor)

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
            self.status.setStyleSheet(
                "QLabel { color: white; background: #c0392b; font-weight: bold; padding: 4px }"
                if lost
                else ""
            )

    def showEvent(self, event: QtGui.QShowEvent) -> None:  # noqa: N802 - Qt's name
        super().showEvent(event)
        # the keys work from the first press: this window active (not the prompt screen
        # or the live view that opened with it), the focus on the plan, never the note
        self.activateWindow()
        if not self.note_edit.hasFocus():
            self.plan.setFocus(QtCore.Qt.FocusReason.ActiveWindowFocusReason)

    def closeEvent(self, event: QtGui.QCloseEvent) -> None:  # noqa: N802 - Qt's name
        if self._quit_question() is not None and not self._quit_asked:
            self.quit()  # the window's close button in an unfinished session: asked too
            event.ignore()
            return
        self._timer.stop()
        self._ticker.stop()
        self.control.close()
        if self.participant is not None:  # the session is over: its prompt screen too
            self.participant.close()
        if self.live is not None:  # and its live view
            self.live.close()
        super().closeEvent(event)
