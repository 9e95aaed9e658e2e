"""The Qt application of the interactive views, and pictures of widgets.

Qt aborts the whole process (``qFatal``) when its platform plugin cannot start,
say ``xcb`` without a display. :func:`application` checks first and raises a
:class:`DisplayError` with one line instead: with ``offscreen=True`` the
``offscreen`` platform is used (no display needed), otherwise the platform Qt
would pick is tried in a child process before this one commits to it.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING

from PySide6 import QtCore

from ..atomic import atomic_path
from ..errors import EmaError

if TYPE_CHECKING:
    from PySide6.QtWidgets import QApplication, QWidget

__all__ = ["DisplayError", "KeyBindings", "application", "grab_png"]

_PROBE = "from PySide6.QtGui import QGuiApplication as A; A([]); print(A.platformName())"
_PROBE_TIMEOUT_S = 20.0


class DisplayError(EmaError):
    """No platform Qt can draw on (no display, and no offscreen platform)."""


def _plugin_dir() -> Path:
    import PySide6

    return Path(PySide6.__file__).parent / "Qt" / "plugins" / "platforms"


def _check_platform(name: str) -> None:
    plugins = _plugin_dir()
    if plugins.is_dir() and not any(plugins.glob(f"libq{name}.*")):
        have = sorted(p.name[4:].split(".")[0] for p in plugins.glob("libq*"))
        raise DisplayError(f"Qt platform {name!r} is not installed (have: {', '.join(have)})")


def _probe_display() -> None:
    env = dict(os.environ)
    if not env.get("QT_QPA_PLATFORM") and not (env.get("DISPLAY") or env.get("WAYLAND_DISPLAY")):
        raise DisplayError(
            "no display to open a window on (DISPLAY and WAYLAND_DISPLAY are unset); "
            "a screenshot renders offscreen without one"
        )
    try:
        r = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True,
                           text=True, timeout=_PROBE_TIMEOUT_S)  # fmt: skip
    except subprocess.TimeoutExpired:
        raise DisplayError(f"the display did not answer within {_PROBE_TIMEOUT_S:g} s") from None
    if r.returncode != 0:
        lines = [ln.strip() for ln in r.stderr.splitlines() if ln.strip()]
        why = next((ln for ln in lines if "could not" in ln.lower() or "cannot" in ln.lower()),
                   lines[-1] if lines else f"exit status {r.returncode}")  # fmt: skip
        raise DisplayError(f"Qt cannot open the display: {why}")


def application(*, offscreen: bool) -> QApplication:
    """The process's ``QApplication``, made on first call.

    Parameters
    ----------
    offscreen : bool
        Render without a display (``QT_QPA_PLATFORM=offscreen``), for pictures
        and tests; otherwise open windows on the display.

    Raises
    ------
    DisplayError
        The platform cannot start (one line, naming why).
    """
    import pyqtgraph as pg
    from PySide6.QtWidgets import QApplication

    # white plots with black text read in print and on a projector
    pg.setConfigOptions(antialias=True, background="w", foreground="k")
    app = QApplication.instance()
    if app is not None:
        return app  # type: ignore[return-value]
    if offscreen:
        os.environ["QT_QPA_PLATFORM"] = "offscreen"
        from PySide6.QtCore import QtMsgType, qInstallMessageHandler

        # the offscreen plugin warns about window features it has no use for
        # ("does not support propagateSizeHints()"); errors still get through
        def quiet(kind: QtMsgType, _context: object, message: str) -> None:
            if kind in (QtMsgType.QtCriticalMsg, QtMsgType.QtFatalMsg):
                sys.stderr.write(message + "\n")

        qInstallMessageHandler(quiet)
    platform = os.environ.get("QT_QPA_PLATFORM", "").split(":")[0]
    if platform:
        _check_platform(platform)
    if platform != "offscreen":
        _probe_display()
    return QApplication(sys.argv[:1])


def grab_png(widget: QWidget, path: str | os.PathLike[str]) -> tuple[int, int]:
    """Render ``widget`` (laid out and painted first) to a PNG, atomically.

    Returns its (width, height) in pixels.
    """
    from PySide6.QtWidgets import QApplication

    widget.show()
    QApplication.processEvents()
    image = widget.grab().toImage()
    p = Path(path)
    with atomic_path(p) as tmp:
        # the stubs want the format as bytes, PySide itself a str
        if not image.save(str(tmp), "PNG"):  # type: ignore[call-overload]
            raise EmaError(f"{p}: cannot write the PNG")
    return image.width(), image.height()


class KeyBindings(QtCore.QObject):
    """Keys that act wherever the focus is in a window.

    ``QShortcut`` needs an active window (an offscreen or test window is not
    one) and loses to a focused list or slider that uses the same key (Page
    Down, the arrows). An event filter on the window and on each such child
    sees the key first.

    ``bindings`` maps ``(Qt.Key, Qt.KeyboardModifier)`` to what to call.
    """

    def __init__(self, parent: QWidget,
                 bindings: Mapping[tuple[QtCore.Qt.Key, QtCore.Qt.KeyboardModifier], Callable[[], object]]) -> None:  # fmt: skip
        super().__init__(parent)
        self.bindings = dict(bindings)
        self.attach(parent)

    def attach(self, *widgets: QtCore.QObject) -> None:
        for w in widgets:
            w.installEventFilter(self)

    def eventFilter(self, watched: QtCore.QObject, event: QtCore.QEvent) -> bool:  # noqa: N802 - Qt's name
        if event.type() is QtCore.QEvent.Type.KeyPress:
            from PySide6.QtGui import QKeyEvent

            assert isinstance(event, QKeyEvent)
            mods = event.modifiers() & ~QtCore.Qt.KeyboardModifier.KeypadModifier
            action = self.bindings.get((QtCore.Qt.Key(event.key()), QtCore.Qt.KeyboardModifier(mods.value)))
            if action is not None:
                action()
                return True
        return False
