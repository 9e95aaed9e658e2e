"""The replay window plays a trial's audio through a real output device: JACK's.

scripts/run-tests.sh starts a JACK dummy server and sets EMACAP_JACK=1; without it
this test is skipped (PortAudio must find JACK when sounddevice is imported).
The speech channel holds a code naming each sample's index; the window's output
port is connected back to a capture stream on the same server, so the test reads
exactly which samples reached the output, in order, from the cursor on.
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from markers import needs_jack

from emacap.model import FrameBlock, Recording, SensorLayout

pytestmark = [pytest.mark.audio, needs_jack]

RATE = 48000
CODE = 2**20  # k / 2**21 is exact in float32 for every index of the trial


def _trial(seconds: float = 4.0) -> Recording:
    n = int(seconds * 250)
    pos = np.zeros((n, 3, 7), np.float32)
    pos[:, :, 0] = np.arange(n)[:, None] * 0.01
    k = np.arange(int(seconds * RATE))
    audio = np.stack([(k + 1) / (2 * CODE), np.zeros(len(k))], axis=1).astype(np.float32)
    return Recording(SensorLayout.generic(3), FrameBlock.from_pos_array(pos), 250.0,
                     audio=audio, audio_rate_hz=RATE)  # fmt: skip


def _loop_back() -> None:
    """Our output port into our capture port (PortAudio connects both to system:)."""
    ports = subprocess.run(["jack_lsp"], capture_output=True, text=True, check=True).stdout.split()
    outs = [p for p in ports if not p.startswith("system:") and ":out_" in p]
    ins = [p for p in ports if not p.startswith("system:") and ":in_" in p]
    assert len(outs) == 1 and len(ins) == 1, ports
    subprocess.run(["jack_connect", outs[0], ins[0]], check=True)


def _play(qtbot, win) -> tuple[np.ndarray, int, float]:
    """Space at 1.0 s, 1.5 s of playback into the loop, Space: (sample indices heard,
    the frame shown at the end, seconds played)."""
    from PySide6 import QtCore

    from emacap.devices.audio import AudioCapture

    win.set_time(1.0)
    with AudioCapture("system", RATE, channels=1, blocksize=480) as cap:
        started = time.monotonic()
        qtbot.keyClick(win, QtCore.Qt.Key.Key_Space)
        assert win.play_button.text() == "Stop"
        _loop_back()
        while time.monotonic() - started < 1.5:
            qtbot.wait(20)
        shown, played_s = win.index, time.monotonic() - started
        qtbot.keyClick(win, QtCore.Qt.Key.Key_Space)
        assert win.play_button.text() == "Play"
        time.sleep(0.1)
        blocks = []
        while (b := cap.read(timeout=0)) is not None:
            blocks.append(b)
    heard = np.concatenate([b.samples[:, 0] for b in blocks])
    heard = heard[heard != 0]
    return np.round(heard.astype(np.float64) * 2 * CODE).astype(np.int64) - 1, shown, played_s


def test_space_plays_the_audio_from_the_cursor_to_the_output(qtbot) -> None:
    from emacap.viewer.qtapp import application
    from emacap.viewer.replay import ReplayWindow
    from emacap.viewer.sources import Source, Trial

    rec = _trial()
    application(offscreen=True)
    win = ReplayWindow(Source(Path("code"), [Trial("code", lambda: rec)]))
    qtbot.addWidget(win)
    assert win.audio_device is not None and win.play_button.isEnabled(), win.play_button.toolTip()
    # The dummy driver, without real-time priority on a loaded machine, can skip a cycle
    # of the whole graph, and the loop then loses samples: such a run is played again.
    for _ in range(3):
        index, shown, played_s = _play(qtbot, win)
        if len(index) and (np.diff(index) == 1).all():
            break
    # what reached the output: the trial's samples in order, none lost or repeated,
    # from the cursor (1.0 s; the first ones played before the loop was connected)
    assert len(index) >= 0.8 * RATE, len(index)
    assert (np.diff(index) == 1).all()
    assert RATE <= index[0] < 1.5 * RATE
    # and the cursor followed the playback (its 60 fps timer: within a few ticks)
    assert shown / 250 == pytest.approx(1.0 + played_s, abs=0.1), (shown, played_s)
