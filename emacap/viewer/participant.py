"""The participant's screen for ``emacap record --gui``: full screen on a screen of
its own, a fixation cross (or nothing) between trials, the countdown, and the
prompt only while its trial records, in the largest type that fits.

The type is the operator's size (``font_pt``, + and - change it) or smaller: a
prompt is never clipped, however long it is and whatever the screen. The window
never takes the keyboard focus, so the operator's keys stay with the operator's
window when it opens.
"""

from __future__ import annotations

from PySide6 import QtCore, QtGui, QtWidgets

from ..errors import UsageError
from .qtapp import KeyBindings

__all__ = [
    "ParticipantWindow",
    "participant_screen",
    "fitting_size",
    "FIXATION",
    "MIN_PT",
    "MAX_PT",
]

FIXATION = "+"  #: what the participant looks at between trials
MIN_PT, MAX_PT = 8, 400  #: the type's range, in points
_WRAP = QtCore.Qt.AlignmentFlag.AlignCenter | QtCore.Qt.TextFlag.TextWordWrap


def fitting_size(font: QtGui.QFont, text: str, rect: QtCore.QRect, most_pt: int,
                 device: QtGui.QPaintDevice | None = None) -> int:  # fmt: skip
    """The largest point size, at most ``most_pt`` (and at least :data:`MIN_PT`), at
    which ``text`` word-wrapped into ``rect`` (pixels of ``device``, whose DPI turns
    points into pixels; None: the primary screen's) fits inside it."""
    probe = QtGui.QFont(font)

    def fits(pt: int) -> bool:
        probe.setPointSize(pt)
        metrics = QtGui.QFontMetrics(probe) if device is None else QtGui.QFontMetrics(probe, device)
        got = metrics.boundingRect(rect, int(_WRAP.value), text)
        return got.width() <= rect.width() and got.height() <= rect.height()

    lo, hi = MIN_PT, max(MIN_PT, most_pt)
    if not text or fits(hi):
        return hi
    while lo < hi:  # the largest size that fits: sizes fit up to a point, then do not
        mid = (lo + hi + 1) // 2
        lo, hi = (mid, hi) if fits(mid) else (lo, mid - 1)
    return lo


class ParticipantWindow(QtWidgets.QWidget):
    """The prompt in large type on the participant's screen, and ``● REC``.

    Parameters
    ----------
    font_pt:
        The prompt's type size in points (:data:`MIN_PT`-:data:`MAX_PT`); a prompt
        too long for it at the window's size is shown smaller, never clipped.
    fixation:
        Between trials show a fixation cross (:data:`FIXATION`); False: nothing.
    """

    def __init__(self, font_pt: int = 48, fixation: bool = True) -> None:
        super().__init__()
        self.setWindowTitle("emacap: prompt")
        self.setStyleSheet("background: black; color: white")
        # the operator's keys must not land here when it opens (full screen, in front)
        self.setWindowFlag(QtCore.Qt.WindowType.WindowDoesNotAcceptFocus, True)
        self.setAttribute(QtCore.Qt.WidgetAttribute.WA_ShowWithoutActivating, True)
        self.fixation = fixation
        self.indicator = QtWidgets.QLabel("")
        self.indicator.setAlignment(QtCore.Qt.AlignmentFlag.AlignRight)
        self.prompt = QtWidgets.QLabel("")
        self.prompt.setTextFormat(QtCore.Qt.TextFormat.PlainText)  # a prompt is text, never markup
        self.prompt.setWordWrap(True)
        self.prompt.setAlignment(QtCore.Qt.AlignmentFlag.AlignCenter)
        # the text follows the window's size, never the other way round (a big font
        # would otherwise grow the window past its screen)
        ignored = QtWidgets.QSizePolicy.Policy.Ignored
        self.prompt.setSizePolicy(ignored, ignored)
        self._layout = QtWidgets.QVBoxLayout(self)
        self._layout.addWidget(self.indicator)
        self._layout.addWidget(self.prompt, 1)
        self.resize(1024, 600)
        self.font_pt = 0
        self.set_font_size(font_pt)
        self.show_rest()
        key, mod = QtCore.Qt.Key, QtCore.Qt.KeyboardModifier
        bigger, smaller = (
            (lambda: self.set_font_size(self.font_pt + 4)),
            (lambda: self.set_font_size(self.font_pt - 4)),
        )
        # "+" is Shift+= on most layouts; "=" alone does it too
        self.keys = KeyBindings(self, {(key.Key_Plus, mod.NoModifier): bigger, (key.Key_Plus, mod.ShiftModifier): bigger,
                                       (key.Key_Equal, mod.NoModifier): bigger, (key.Key_Minus, mod.NoModifier): smaller})  # fmt: skip

    def set_font_size(self, pt: int) -> None:
        """The prompt's size in points (clamped to :data:`MIN_PT`-:data:`MAX_PT`)."""
        self.font_pt = max(MIN_PT, min(MAX_PT, int(pt)))
        small = self.indicator.font()
        small.setPointSize(
            max(MIN_PT, min(36, self.font_pt // 3))
        )  # it leaves the room to the prompt
        self.indicator.setFont(small)
        self._fit()

    def _fit(self) -> None:
        font = self.prompt.font()
        rect = self.prompt.contentsRect()
        font.setPointSize(fitting_size(font, self.prompt.text(), rect, self.font_pt, self.prompt))
        self.prompt.setFont(font)

    def resizeEvent(self, event: QtGui.QResizeEvent) -> None:  # noqa: N802 - Qt's name
        super().resizeEvent(event)
        self._layout.activate()  # the label's new size first, then the text fitted to it
        self._fit()

    def _show(self, text: str) -> None:
        self.prompt.setText(text)
        self._fit()

    def show_prompt(self, text: str) -> None:
        """The prompt to read (while its trial records)."""
        self._show(text)

    def show_rest(self) -> None:
        """Between trials: the fixation cross, or nothing."""
        self._show(FIXATION if self.fixation else "")

    def show_countdown(self, seconds: int) -> None:
        """The seconds left before the trial starts."""
        self._show(str(int(seconds)))

    def set_recording(self, on: bool) -> None:
        self.indicator.setText("● REC" if on else "")
        self.indicator.setStyleSheet("color: #ff3b30" if on else "")

    def show_on(self, screen: int | None) -> None:
        """Show the window full screen on screen ``screen`` (see :func:`participant_screen`),
        or, with one screen and none chosen, as a window.

        Raises
        ------
        UsageError
            ``screen`` is not one of the display's screens.
        """
        target = participant_screen(screen)
        if target is None:
            self.show()
            return
        self.setScreen(target)
        self.setGeometry(target.geometry())
        self.showFullScreen()


def participant_screen(screen: int | None) -> QtGui.QScreen | None:
    """The display's screen ``screen`` (from 0, in the order Qt lists them); None: the
    second screen if there is one, else None (a full-screen prompt on the only screen
    would hide the operator's window). Needs the ``QApplication``.

    Raises
    ------
    UsageError
        ``screen`` is not one of the display's screens.
    """
    screens = QtGui.QGuiApplication.screens()
    if screen is None and len(screens) < 2:
        return None
    k = 1 if screen is None else int(screen)
    if not 0 <= k < len(screens):
        raise UsageError(f"participant_screen: {k} is not a screen of this display "
                         f"(it has {len(screens)}: 0-{len(screens) - 1})")  # fmt: skip
    return screens[k]
