"""emacap view: the replay window over simulated and real trials and recorded sessions
(pytest-qt, offscreen), its screenshots, and the display errors."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PySide6 import QtCore, QtGui

from emacap.acquisition.lock import SessionLock
from emacap.cli.main import main
from emacap.formats import read_recording, write_recording
from emacap.formats.sidecar import read_json, write_json
from emacap.model import SensorLayout
from emacap.simulators import SimConfig, simulate_trial
from emacap.viewer.qtapp import application
from emacap.viewer.replay import ReplayWindow
from emacap.viewer.scene import SensorGroups
from emacap.viewer.sources import for_viewing, open_source
from emacap.viewer.widgets import SENSOR_COLOR, AudioView

MVIEW = Path(__file__).parent / "data" / "mview" / "F01_B01_S01_R01_N.mat"
ROOT = Path(__file__).parent.parent


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("view") / "sim"
    d.mkdir()
    for k in (1, 2):
        rec, _ = simulate_trial(SimConfig(seed=3 + k), 2.0)
        write_recording(d / f"000{k}.pos", rec)
    return d


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp("view") / "session"
    prompts = d.parent / "p.txt"
    prompts.write_text("the birch canoe\nslid on the planks\n")
    assert main(["record", "--device", "sim://?seed=5", "--protocol", str(prompts), "--subject",
                 "S1", "--out", str(d), "--auto", "--auto-seconds", "0.6"]) == 0  # fmt: skip
    return d


def _window(qtbot, path, **kw):
    application(offscreen=True)
    win = ReplayWindow(open_source(path, reader=read_recording), **kw)
    qtbot.addWidget(win)
    win.resize(1200, 800)
    win.show()
    qtbot.waitExposed(win)
    return win


def _pixel_of(view, x, y):
    """Where data point (x, y) of a plot widget lands in the widget's own pixels."""
    scene = view.getViewBox().mapViewToScene(QtCore.QPointF(x, y))
    p = view.mapFromScene(scene)
    return p.x(), p.y()


def test_sensors_are_drawn_where_the_head_corrected_data_puts_them(qtbot, sim_dir):
    win = _window(qtbot, sim_dir)
    win.set_time(1.2)
    viewed = for_viewing(read_recording(sim_dir / "0001.pos"))
    expect, note = viewed.recording, viewed.note
    assert "head-corrected" in note and note in win.details.text()
    frame = expect.frames.positions[int(round(1.2 * expect.rate_hz))]
    g = SensorGroups.of(expect.layout)
    mid = win.panel.mid
    xs, ys = mid.dots.getData()
    drawn = [int(s.data()) for s in mid.dots.points()]
    assert set(drawn) == set(g.midsagittal)
    for c, x, y in zip(drawn, xs, ys, strict=True):
        np.testing.assert_allclose([x, y], frame[c, [0, 2]], atol=1e-4)
    cor_x, cor_y = win.panel.coronal.dots.getData()
    cor = [int(s.data()) for s in win.panel.coronal.dots.points()]
    assert {g.labels[c] for c in cor} >= {"BL", "BR", "LC", "LJ"}
    for c, x, y in zip(cor, cor_x, cor_y, strict=True):
        np.testing.assert_allclose([x, y], frame[c, [1, 2]], atol=1e-4)
    # the tongue contour starts at TD and ends at TT
    tx, tz = mid.tongue.getData()
    np.testing.assert_allclose([tx[0], tz[0]], frame[g.tongue[0], [0, 2]], atol=1e-4)
    np.testing.assert_allclose([tx[-1], tz[-1]], frame[g.tongue[-1], [0, 2]], atol=1e-4)
    # and in the pixels: the sensor colour where TT is, not where it is not
    qtbot.wait(50)
    image = mid.grab().toImage()
    tt = expect.layout.index("TT")
    px, py = _pixel_of(mid, *frame[tt, [0, 2]])
    target = QtGui.QColor(SENSOR_COLOR)

    def close_to_target(u, v):
        c = image.pixelColor(int(u), int(v))
        return abs(c.red() - target.red()) + abs(c.green() - target.green()) + abs(c.blue() - target.blue()) < 60

    assert close_to_target(px, py)
    assert not close_to_target(px, py - 40)


def test_page_down_steps_to_the_next_trial_and_the_slider_scrubs(qtbot, sim_dir):
    win = _window(qtbot, sim_dir)
    assert win.trial_list.count() == 2
    # the list has the focus and would take Page Down for itself
    qtbot.keyClick(win.trial_list, QtCore.Qt.Key.Key_PageDown)
    assert win.trial_list.currentRow() == 1 and "0002" in win.details.text()
    win.slider.setValue(300)
    assert win.index == 300 and win.clock.text() == f"{300 / 250:.3f} s"
    qtbot.keyClick(win.slider, QtCore.Qt.Key.Key_Right)
    assert win.index == 301
    qtbot.keyClick(win, QtCore.Qt.Key.Key_Right, QtCore.Qt.KeyboardModifier.ShiftModifier)
    assert win.index == 326
    qtbot.keyClick(win, QtCore.Qt.Key.Key_End)
    assert win.index == win.rec.frames.n_frames - 1
    qtbot.keyClick(win, QtCore.Qt.Key.Key_PageUp)
    assert win.trial_list.currentRow() == 0 and win.index == 0


def test_a_real_mview_recording_shows_its_sentence_in_the_head_frame(qtbot):
    win = _window(qtbot, MVIEW)
    assert win.prompt.text() == "The birch canoe slid on the smooth planks."
    assert "head frame" in win.details.text()
    labels = {lab.toPlainText() for lab in win.panel.mid.labels}
    assert {"TR", "TB", "TT", "UL", "LL", "JAW"} <= labels
    assert len(win.panel.mid.tongue.getData()[0]) > 3  # TR–TB–TT recognised as the tongue


def test_a_file_without_sensor_names_is_drawn_with_generic_labels(qtbot, sim_dir, tmp_path):
    generic = SensorLayout.generic(16)
    rec = read_recording(sim_dir / "0001.pos", layout=generic)  # no references: device frame
    win = _window(qtbot, sim_dir / "0001.pos")
    win.source.trials[0].load = lambda: rec
    win.open_trial(0)
    win.set_index(100)
    assert "device frame" in win.details.text()
    labels = [lab.toPlainText() for lab in win.panel.mid.labels]
    assert labels[:3] == ["Ch1", "Ch2", "Ch3"]
    xs, ys = win.panel.mid.dots.getData()
    np.testing.assert_allclose(xs[0], rec.frames.positions[100, 0, 0], atol=1e-4)


def test_the_level_meter_warns_of_clipping_only_at_full_scale(qtbot):
    application(offscreen=True)
    view = AudioView()
    qtbot.addWidget(view)
    t = np.arange(4800) / 48000
    view.show_audio((0.5 * np.sin(2 * np.pi * 200 * t)).astype(np.float32), 48000, 0.1, 5.0)
    assert view.clip.isHidden() and abs(view.peak_dbfs - 20 * np.log10(0.5)) < 0.01
    view.show_audio(np.clip(2 * np.sin(2 * np.pi * 200 * t), -1, 1).astype(np.float32), 48000, 0.1, 5.0)
    assert not view.clip.isHidden() and view.clip.text() == "CLIPPING"


def test_a_recorded_session_lists_prompts_status_sync_and_qa(qtbot, recorded):
    win = _window(qtbot, recorded)
    assert win.source.read_only is None
    assert [t.prompt for t in win.source.trials] == ["the birch canoe", "slid on the planks"]
    methods = [t["sync"]["quality"]["method"] for t in read_json(recorded / "session.json")["trials"]]
    assert [t.status for t in win.source.trials] == ["ok", "ok"]
    assert [t.sync.split(",")[0] for t in win.source.trials] == methods
    assert win.prompt.text() == "the birch canoe"
    assert "status: ok" in win.details.text() and f"sync: {methods[0]}" in win.details.text()
    qtbot.keyClick(win, QtCore.Qt.Key.Key_PageDown)
    assert win.prompt.text() == "slid on the planks" and win.rec.frames.n_frames > 100


def test_a_session_being_recorded_or_half_written_opens_read_only(recorded, tmp_path, capsys):
    d = tmp_path / "copy"
    shutil.copytree(recorded, d)
    lock = SessionLock(d)  # another recorder holds it
    try:
        src = open_source(d, reader=read_recording)
        assert src.read_only is not None and "being recorded" in src.read_only
        assert str(os.getpid()) in src.read_only
        out = tmp_path / "locked.png"
        assert main(["view", str(d), "--screenshot", str(out)]) == 0
        assert "read-only" in capsys.readouterr().out
    finally:
        lock.release()
    m = read_json(d / "session.json")
    m["trials"][1]["status"] = "recording"
    write_json(d / "session.json", m)
    src = open_source(d, reader=read_recording)
    assert "half-written" in src.read_only and "0002" in src.read_only
    assert src.trials[1].load().frames.n_frames > 0


def test_screenshot_writes_a_png_of_the_chosen_time(tmp_path, sim_dir, capsys):
    out = tmp_path / "shot.png"
    assert main(["view", str(sim_dir), "--trial", "2", "--time", "1.0",
                 "--screenshot", str(out), "--size", "900x600"]) == 0  # fmt: skip
    assert "900×600" in capsys.readouterr().out
    image = QtGui.QImage(str(out))
    assert (image.width(), image.height()) == (900, 600)
    assert main(["view", str(sim_dir), "--trial", "3", "--screenshot", str(out)]) == 2
    assert "--trial: 3 outside 1..2" in capsys.readouterr().err
    assert main(["view", str(sim_dir), "--series", "TT:w", "--screenshot", str(out)]) == 2
    assert "series" in capsys.readouterr().err


def _run_view(env, *args):
    return subprocess.run([sys.executable, "-m", "emacap", "view", str(MVIEW), *args], env=env,
                          capture_output=True, text=True, timeout=120, cwd=ROOT)  # fmt: skip


def test_no_display_and_no_platform_is_one_line_not_a_qt_abort():
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "QT_QPA_PLATFORM")}
    r = _run_view(env)
    assert r.returncode == 1, r.stderr
    assert r.stderr.count("\n") == 1 and "no display" in r.stderr
    r = _run_view(dict(env, QT_QPA_PLATFORM="nosuch"))
    assert r.returncode == 1 and r.stderr.count("\n") == 1
    assert "Qt platform 'nosuch' is not installed" in r.stderr
    r = _run_view(dict(env, QT_QPA_PLATFORM="xcb", DISPLAY=":87"))  # no X server there
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "cannot open the display" in r.stderr


_XVFB_SCRIPT = """
import sys
from emacap.formats import read_recording, write_recording
from emacap.viewer.qtapp import application, grab_png
from emacap.viewer.replay import ReplayWindow
from emacap.viewer.sources import open_source
app = application(offscreen=False)
assert app.platformName() == "xcb", app.platformName()
win = ReplayWindow(open_source(sys.argv[1], reader=read_recording))
win.resize(800, 600)
win.set_time(1.0)
print(grab_png(win, sys.argv[2]))
"""


@pytest.mark.skipif(shutil.which("xvfb-run") is None, reason="xvfb-run is not installed (make sysdeps)")
def test_a_real_window_under_xvfb(tmp_path):
    out = tmp_path / "xvfb.png"
    env = {k: v for k, v in os.environ.items() if k != "QT_QPA_PLATFORM"}
    r = subprocess.run(["xvfb-run", "-a", "-s", "-screen 0 1024x768x24", sys.executable, "-c",
                        _XVFB_SCRIPT, str(MVIEW), str(out)],
                       env=env, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "(800, 600)"
    image = QtGui.QImage(str(out))
    colours = {image.pixel(x, y) for x in range(0, 800, 20) for y in range(0, 600, 20)}
    assert len(colours) > 5  # drawn, not a blank window


@pytest.mark.parametrize("name", ["est/artk_esttrack.txt", "ndi_wave/Example3.tsv",
                                  "ag50x/artk_ag501.pos", "ag50x/artk_ag500.pos"])  # fmt: skip
def test_every_format_opens_with_its_sensors_where_the_data_puts_them(qtbot, name):
    path = Path(__file__).parent / "data" / name
    win = _window(qtbot, path)
    assert win.error is None, win.error
    viewed = for_viewing(read_recording(path))
    expect, note = viewed.recording, viewed.note
    assert note in win.details.text()
    i = expect.frames.n_frames // 2
    win.set_index(i)
    frame = expect.frames.positions[i]
    g = SensorGroups.of(expect.layout)
    assert [lab.toPlainText() for lab in win.panel.mid.labels] == [g.labels[c] for c in g.midsagittal]
    xs, ys = win.panel.mid.dots.getData()
    drawn = [int(s.data()) for s in win.panel.mid.dots.points()]
    assert drawn == [c for c in g.midsagittal if np.isfinite(frame[c]).all()]
    for c, x, y in zip(drawn, xs, ys, strict=True):
        np.testing.assert_allclose([x, y], frame[c, [0, 2]], atol=1e-4)


def test_a_trial_still_being_written_is_read_through_swmr(tmp_path):
    from emacap.acquisition import Session

    rec, _ = simulate_trial(SimConfig(seed=9), 1.0)
    with Session.create(tmp_path / "s", subject="S1", layout=rec.layout) as session:
        trial = session.start_trial("still talking")
        trial.write_frames(rec.frames[:150])
        trial.writer.flush()
        h5 = session.directory / trial.record.h5
        # the recorder holds the session and the file is open for writing
        src = open_source(session.directory, reader=read_recording)
        assert "being recorded" in src.read_only and str(os.getpid()) in src.read_only
        one = open_source(h5, reader=read_recording)
        assert "half-written" in one.read_only and one.trials[0].status == "recording"
        shown = one.trials[0].load()
        assert shown.frames.n_frames == 150
        np.testing.assert_array_equal(shown.frames.positions, rec.frames.positions[:150])
        trial.stop("ok")
    assert open_source(h5, reader=read_recording).read_only is None


def test_replay_places_the_audio_through_the_sync_model():
    """The waveform under a frame is the audio that frame was heard with: through the
    trial's sync model when it has one (was: by sample index, ~50 ms off for a
    recorded trial whose EMA starts into its audio), else frame 0 at sample 0."""
    from emacap.sync import synchronize_recording
    from emacap.viewer.replay import audio_positions

    rec, _ = simulate_trial(SimConfig(seed=9, clock_offset_s=0.05), 1.0)
    assert rec.info.sync is None
    np.testing.assert_allclose(audio_positions(rec)[:3], [0.0, 192.0, 384.0])
    result = synchronize_recording(rec)
    synced = result.attach_to(rec)
    at = audio_positions(synced)
    np.testing.assert_allclose(at, result.model.position(rec.frames.seq))
    assert abs(at[0] - 0.05 * 48000) < 1.0  # frame 0 was heard 50 ms into the audio
