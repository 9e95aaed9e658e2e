"""Shared fixtures. Test data lives in tests/data (see its README for sources)."""

from __future__ import annotations

import gc
import os
import sys
import tempfile
from pathlib import Path

import pytest
from hypothesis import settings

# CI runs the same examples every time (HYPOTHESIS_PROFILE=ci, set by .ci/run);
# local runs stay random and remember their failures in .hypothesis/.
settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("dev", print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "dev"))

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

# liblsl reads its config once, when first used, by whichever test comes first:
# keep every LSL stream of the suite on this machine.
if "LSLAPICFG" not in os.environ:
    _lsl_cfg = Path(tempfile.mkdtemp(prefix="emacap-lsl-")) / "lsl_api.cfg"
    _lsl_cfg.write_text("[ports]\nIPv6 = disable\n[multicast]\nResolveScope = machine\n")
    os.environ["LSLAPICFG"] = str(_lsl_cfg)

DATA = Path(__file__).parent / "data"


@pytest.fixture
def data_dir() -> Path:
    return DATA


@pytest.fixture
def medina_layout():
    from emacap.model import SensorLayout

    return SensorLayout.builtin("medina2022")


@pytest.fixture(autouse=True)
def _no_qt_window_outlives_its_test():
    """Hide every top-level Qt window a test leaves on screen.

    pytest-qt processes events around every later test; a view left visible by an
    earlier one was then painted, and pyqtgraph's paintEvent crashed the whole run
    (seen in full runs). Hidden widgets are not painted. (Deleting them here is
    worse: Python still holds some of their parts.)
    """
    yield
    if "PySide6.QtWidgets" not in sys.modules:  # no Qt in this run yet: nothing to hide
        return
    from PySide6.QtWidgets import QApplication

    if QApplication.instance() is None:
        return
    for w in QApplication.topLevelWidgets():
        if w.isVisible():
            w.hide()
    # Collect the test's widgets now, whole, while nothing paints: a reference cycle
    # collected later, at a random allocation, can free a view's scene before the
    # view, and the next paint of that view crashes.
    gc.collect()
