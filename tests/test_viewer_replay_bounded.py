"""The replay view keeps only what it draws (pytest-qt, offscreen): a trial corrected
block by block from its mapped file draws what the whole-trial path
(``headframe.view_frame``) draws, held head poses included; the window holds no view
of the file; and a trial without audio shows no waveform, never the previous trial's."""

from __future__ import annotations

import mmap
from dataclasses import replace

import numpy as np
import pytest
from PySide6 import QtCore

from emacap.calibration.qa import qa_report
from emacap.formats import read_recording, write_recording
from emacap.simulators import SimConfig, simulate_trial
from emacap.simulators.config import FaultConfig
from emacap.viewer import sources
from emacap.viewer.headframe import view_frame
from emacap.viewer.qtapp import application
from emacap.viewer.replay import ReplayWindow
from emacap.viewer.scene import status_from_qa
from emacap.viewer.sources import open_source

#: Blocks this short (2 s) put five seams into the 12 s trial.
BLOCK_FRAMES = 500


@pytest.fixture(scope="module")
def dropouts(tmp_path_factory):
    """A 12 s simulated trial with dropout bursts: a fifth of its frames lack a sensor,
    and some lack references enough that they cannot be head-corrected."""
    path = tmp_path_factory.mktemp("bounded") / "0001.pos"
    faults = FaultConfig(dropout_rate=0.003, dropout_mean_frames=15)
    rec, _ = simulate_trial(SimConfig(seed=7, faults=faults), 12.0)
    write_recording(path, rec)
    return path


def _window(qtbot, path):
    application(offscreen=True)
    win = ReplayWindow(open_source(path, reader=read_recording))
    qtbot.addWidget(win)
    win.resize(1200, 800)
    win.show()
    qtbot.waitExposed(win)
    assert win.error is None, win.error
    return win


def _whole_trial(path):
    """The whole-trial path: every frame corrected at once, the file's map kept."""
    return view_frame(read_recording(path))


def _drawn(view):
    """(channels, (k, 2) positions) of the dots a plane view draws."""
    channels = [int(s.data()) for s in view.dots.points()]
    xs, ys = view.dots.getData()
    return channels, np.column_stack([xs, ys])


def test_corrected_in_blocks_the_view_draws_what_the_whole_trial_path_draws(
    qtbot, dropouts, monkeypatch
):
    monkeypatch.setattr(sources, "BLOCK_FRAMES", BLOCK_FRAMES)
    whole = _whole_trial(dropouts)
    pos = whole.recording.frames.positions
    win = _window(qtbot, dropouts)
    assert whole.note in win.details.text() and "last good head pose" in whole.note
    assert win.frame.name == whole.name and win.frame.anatomical
    lost = ~np.isfinite(pos).all(axis=2)
    held = whole.held
    assert held.any() and lost.any()  # the trial has held head poses and lost sensors
    seams = list(range(BLOCK_FRAMES, len(pos), BLOCK_FRAMES))
    at = sorted({0, *seams, *(s - 1 for s in seams), int(np.flatnonzero(held)[0]),
                 int(np.flatnonzero(held)[-1]), int(np.flatnonzero(lost.any(axis=1))[-1]),
                 len(pos) - 1})  # fmt: skip
    title = win.panel.mid.notice  # the words on the head view
    for i in at:
        win.set_index(i)
        for view, axes in ((win.panel.mid, [0, 2]), (win.panel.coronal, [1, 2])):
            channels, xy = _drawn(view)
            assert channels == [c for c in view.channels if not lost[i, c]], i
            np.testing.assert_allclose(xy, pos[i][channels][:, axes], atol=1e-4)
        # the head pose: held where the whole-trial path holds it, and said so
        note = whole.held_note(i)
        assert win.frame.held_note(i) == note
        shown = title.toPlainText() if title.isVisible() else ""
        assert (note in shown) if note else ("head pose held" not in shown), i
        times, _ = win.panel.series.curves[0].getData()
        lo = i + 1 - len(times)
        for curve, (c, axis) in zip(win.panel.series.curves, win.panel.series.series, strict=True):
            np.testing.assert_allclose(curve.getData()[1], pos[lo : i + 1, c, axis], atol=1e-4)
    calibration = win.rec.info.calibration
    for key in ("head_invalid_frames", "interpolated_frames", "corrected_fraction"):
        assert calibration[key] == whole.recording.info.calibration[key], key
    expect = status_from_qa(qa_report(whole.recording))
    assert [(r.name, r.level, r.note) for r in win.panel.status.rows] == [
        (r.name, r.level, r.note) for r in expect
    ]
    np.testing.assert_allclose(
        [r.dropout_pct for r in win.panel.status.rows], [r.dropout_pct for r in expect]
    )


def _maps_a_file(a: np.ndarray) -> bool:
    base = a
    while base is not None:
        if isinstance(base, mmap.mmap):
            return True
        base = getattr(base, "base", None)
    return False


def test_the_window_keeps_the_positions_it_draws_and_lets_the_file_go(qtbot, dropouts):
    win = _window(qtbot, dropouts)
    frames = win.rec.frames
    held = {name: getattr(frames, name) for name in ("seq", "device_time_ns", "host_time_ns", "positions",
                                                      "angles", "rms", "flags", "extra")}  # fmt: skip
    assert [name for name, a in held.items() if _maps_a_file(a)] == []
    assert frames.positions.flags.owndata and frames.positions.dtype == np.float32
    # what it does not draw takes no memory: the coil angles and rms are not kept
    for name in ("angles", "rms", "extra"):
        assert held[name].strides == (0,) * held[name].ndim, name


def test_page_down_to_a_trial_without_audio_shows_no_waveform(qtbot, tmp_path):
    rec, _ = simulate_trial(SimConfig(seed=3), 2.0)
    write_recording(tmp_path / "0001.pos", rec)
    write_recording(tmp_path / "0002.pos", replace(rec, audio=None, audio_rate_hz=None))
    win = _window(qtbot, tmp_path)
    audio = win.panel.audio

    def waveform() -> int:
        x, _ = audio.wave.getData()
        return 0 if x is None else len(x)

    win.set_time(1.5)
    assert waveform() > 0 and not audio.plot.getPlotItem().titleLabel.isVisible()
    qtbot.keyClick(win.trial_list, QtCore.Qt.Key.Key_PageDown)
    assert win.trial_list.currentRow() == 1 and win.rec.audio is None
    assert waveform() == 0
    assert audio.level.text() == "< -60 dBFS" and audio.clip.isHidden()
    title = audio.plot.getPlotItem().titleLabel
    assert title.isVisible() and "no audio" in title.text
    win.set_time(1.0)
    assert waveform() == 0
    # the axis still follows the cursor, as the traces' does
    lo, hi = audio.plot.getViewBox().viewRange()[0]
    assert hi == pytest.approx(1.0, abs=1e-6) and hi - lo == pytest.approx(
        win.panel.series.window_s
    )
    qtbot.keyClick(win.trial_list, QtCore.Qt.Key.Key_PageUp)
    win.set_time(1.5)
    assert waveform() > 0 and not title.isVisible()
