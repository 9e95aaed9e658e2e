"""record --gui's live view: after the calibration trials it draws the recorder's frames
in the session calibration's frame, and once the palate trial is recorded, its palate."""

from __future__ import annotations

import time

import numpy as np
import pytest
from PySide6 import QtCore
from PySide6.QtWidgets import QApplication

from emacap.acquisition import AudioSettings, Protocol, Session
from emacap.acquisition.device_audio import device_audio
from emacap.acquisition.monitor import QaMonitor
from emacap.acquisition.protocol import Prompt, TrialKind
from emacap.acquisition.recorder import Recorder
from emacap.devices import open_device
from emacap.viewer.live import LiveWindow, ViewerTap
from emacap.viewer.operator import OperatorWindow, TrialControl
from emacap.viewer.qtapp import application
from emacap.viewer.session_calibration import view_calibration

Key = QtCore.Qt.Key


@pytest.fixture
def rig(tmp_path):
    protocol = Protocol((Prompt("1", "the birch canoe"),),
                        calibration=(TrialKind.BITEPLATE, TrialKind.PALATE))  # fmt: skip
    dev = open_device("sim://?seed=6")
    audio = device_audio(dev)
    layout = dev.simulator.layout
    session = Session.create(tmp_path / "s", subject="S1", layout=layout, rate_hz=dev.info.rate_hz,
                             audio=AudioSettings(audio.rate_hz, audio.channels, 1, "sim"))  # fmt: skip
    monitor = QaMonitor(layout, dev.info.rate_hz, sync_channel=1)
    tap = ViewerTap(layout.n_channels, dev.info.rate_hz, ref_channels=layout.references)
    rec = Recorder(dev, audio, taps=[monitor, tap]).start()
    yield session, rec, monitor, tap, protocol.plan()
    rec.close()
    tap.close()
    session.close()
    dev.close()


def test_the_live_view_takes_the_calibration_frame_and_then_the_palate(qtbot, rig):
    session, rec, monitor, tap, plan = rig
    application(offscreen=True)
    live = LiveWindow(tap, session.layout)
    win = OperatorWindow(TrialControl(session, rec, plan), monitor, live=live)
    qtbot.addWidget(live)
    qtbot.addWidget(win)
    win.show()
    qtbot.waitUntil(lambda: QApplication.focusWidget() is not None, timeout=5000)
    assert "first second" in tap.frame_note or "waiting" in tap.frame_note

    def record(seconds: float, at=QApplication.focusWidget) -> None:
        """Space, until the trial has that much device time, Space (on ``at()``)."""
        qtbot.keyClick(at(), Key.Key_Space)
        qtbot.waitUntil(lambda: rec.status().seconds >= seconds, timeout=15000)
        qtbot.keyClick(at(), Key.Key_Space)

    record(0.8)  # the biteplate trial: the calibration, no palate yet
    assert tap.frame_note.endswith("(the session's calibration)"), tap.frame_note
    assert len(live.panel.mid.palate.getData()[0] or []) == 0
    record(1.5, at=lambda: live)  # the palate trial, keys pressed on the live view
    view = view_calibration(session.directory)
    assert view.palate is not None and len(view.palate) > 5, view.notes
    x, z = live.panel.mid.palate.getData()
    np.testing.assert_array_equal(np.column_stack([x, z]), view.palate)
    # the frames that come now are in that frame: the references sit at the pose's positions
    refs = view.calibration.channels_in(live.sensor_layout)
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and not np.isfinite(tap.view().positions[-1:, refs]).all():
        qtbot.wait(50)
    qtbot.wait(300)
    now = tap.view().positions[-50:, refs]
    assert np.nanmax(np.abs(now - view.calibration.reference_pose.positions)) < 1.0
