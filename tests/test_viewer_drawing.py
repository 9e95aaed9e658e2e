"""Pictures a phonetician trusts (issue 17, item 3): the views read as the docs say,
checked in the pixels of the widgets (offscreen) or in their state."""

from __future__ import annotations

import numpy as np
import pytest
from PySide6 import QtCore, QtGui, QtWidgets

from emacap.model import SensorLayout
from emacap.viewer.qtapp import application
from emacap.viewer.scene import SensorGroups, palate_warning, place_labels
from emacap.viewer.widgets import SENSOR_COLOR, ArticulationPanel, AudioView


def _panel(qtbot, size=(1000, 700)) -> ArticulationPanel:
    application(offscreen=True)
    panel = ArticulationPanel()
    qtbot.addWidget(panel)
    panel.resize(*size)
    panel.show()
    qtbot.waitExposed(panel)
    return panel


def _pixels_like(image: QtGui.QImage, colour: str, tol: int = 60) -> np.ndarray:
    """(k, 2) x, y of the pixels within ``tol`` (sum of channel differences) of ``colour``."""
    target = QtGui.QColor(colour)
    w, h = image.width(), image.height()
    rgb = image.convertToFormat(QtGui.QImage.Format.Format_RGB888)
    rows = np.frombuffer(rgb.constBits(), np.uint8, rgb.bytesPerLine() * h).reshape(h, -1)
    arr = rows[:, : 3 * w].reshape(h, w, 3).astype(int)
    d = np.abs(arr - [target.red(), target.green(), target.blue()]).sum(axis=2)
    ys, xs = np.nonzero(d < tol)
    return np.column_stack([xs, ys])


def _frame(layout: SensorLayout) -> np.ndarray:
    return np.full((1, layout.n_channels, 3), np.nan, np.float32)


def test_a_left_sensor_is_drawn_on_the_screens_right_in_the_coronal_view(qtbot):
    layout = SensorLayout.builtin("medina2022")
    panel = _panel(qtbot)
    groups = SensorGroups.of(layout)
    panel.set_sensors(groups, [])
    pos = _frame(layout)
    pos[0, layout.index("BL")] = (0.0, 25.0, 10.0)  # the subject's left (+y), higher
    pos[0, layout.index("BR")] = (0.0, -25.0, -10.0)  # the subject's right, lower
    panel.coronal.fit(pos)
    panel.show_frames(np.zeros(1), pos, 250.0)
    qtbot.wait(20)
    image = panel.coronal.grab().toImage()
    dots = _pixels_like(image, SENSOR_COLOR)
    upper = dots[dots[:, 1] < image.height() / 2]
    lower = dots[dots[:, 1] >= image.height() / 2]
    assert len(upper) > 30 and len(lower) > 30
    # seen from the front, as docs/viewer.md says: the subject's left on the right
    assert upper[:, 0].mean() > image.width() / 2 > lower[:, 0].mean()


def test_axes_read_s_and_mm_at_any_range(qtbot):
    layout = SensorLayout.builtin("medina2022")
    panel = _panel(qtbot)
    groups = SensorGroups.of(layout)
    panel.set_sensors(groups, [(layout.index("TT"), 2)])
    times = 1200.0 + np.arange(1250) / 250.0  # 20 minutes into a session
    pos = np.full((1250, layout.n_channels, 3), 1500.0, np.float32)  # far from the origin
    pos += np.random.default_rng(0).normal(0, 5, pos.shape).astype(np.float32)
    panel.mid.fit(pos)
    panel.coronal.fit(pos)
    panel.show_frames(times, pos, 250.0)
    panel.audio.show_audio(np.zeros(48000, np.float32), 48000.0, float(times[-1]), 5.0)
    QtWidgets.QApplication.processEvents()
    labels = {
        "series time": panel.series.getAxis("bottom").labelString(),
        "series mm": panel.series.getAxis("left").labelString(),
        "audio time": panel.audio.plot.getAxis("bottom").labelString(),
        "mid x": panel.mid.getAxis("bottom").labelString(),
        "mid z": panel.mid.getAxis("left").labelString(),
        "coronal y": panel.coronal.getAxis("bottom").labelString(),
    }
    for what, text in labels.items():
        unit = "(s)" if "time" in what else "(mm)"
        assert unit in text and "ks" not in text and "kmm" not in text, (what, text)


def _highlighted(bar: QtWidgets.QProgressBar) -> int:
    """Pixels of the bar drawn in the highlight colour (its filled part)."""
    colour = bar.palette().color(QtGui.QPalette.ColorRole.Highlight).name()
    return len(_pixels_like(bar.grab().toImage(), colour, tol=40))


def test_the_level_meter_shows_what_it_reads(qtbot):
    application(offscreen=True)
    audio = AudioView()
    qtbot.addWidget(audio)
    audio.resize(500, 200)
    audio.show()
    qtbot.waitExposed(audio)
    # before any audio (a trial without audio), and after silence: empty, "< -60 dBFS"
    assert audio.level.text() == "< -60 dBFS"
    assert _highlighted(audio.meter) < 5
    audio.show_audio(np.zeros(4800, np.float32), 48000.0, 0.1, 5.0)
    assert audio.level.text() == "< -60 dBFS" and _highlighted(audio.meter) < 5
    audio.show_audio(np.full(4800, 0.5, np.float32), 48000.0, 0.1, 5.0)  # -6 dBFS: nine tenths
    assert audio.level.text() == "-6 dBFS"
    full = audio.meter.height() * audio.meter.width()
    assert _highlighted(audio.meter) > 0.25 * full  # the bar's frame and margins are not filled


def test_labels_of_coinciding_sensors_do_not_overlap(qtbot):
    from emacap.simulators import SimConfig, simulate_trial

    rec, _ = simulate_trial(SimConfig(seed=3), 0.2)
    layout = rec.layout
    pos = rec.frames.positions[-1:].copy()
    pos[0, layout.index("RMA"), [0, 2]] = pos[0, layout.index("LMA"), [0, 2]]  # seen from the side
    panel = _panel(qtbot)
    panel.set_sensors(SensorGroups.of(layout), [])
    panel.mid.fit(pos)
    panel.coronal.fit(pos)
    panel.show_frames(np.zeros(1), pos, rec.rate_hz)
    qtbot.wait(50)  # the paint, and the placing the new transform asks for after it
    for view in (panel.mid, panel.coronal):
        shown = [lab for lab in view.labels if lab.isVisible()]
        names = {lab.toPlainText() for lab in shown}
        assert view is panel.coronal or {"LMA", "RMA"} <= names
        boxes = [lab.mapRectToScene(lab.boundingRect()) for lab in shown]
        for i, a in enumerate(boxes):
            for j in range(i):
                assert not a.intersects(boxes[j]), (shown[i].toPlainText(), shown[j].toPlainText())


@pytest.mark.parametrize("n", [2, 6, 12])
def test_placed_labels_never_overlap_each_other(n):
    rng = np.random.default_rng(n)
    at = rng.uniform(100, 140, (n, 2))  # crowded points
    at[1] = at[0]
    sizes = np.tile([30.0, 14.0], (n, 1))
    corners = place_labels(at, sizes)
    boxes = np.hstack([corners, corners + sizes])
    for i in range(n):
        for j in range(i):
            w = min(boxes[i, 2], boxes[j, 2]) - max(boxes[i, 0], boxes[j, 0])
            h = min(boxes[i, 3], boxes[j, 3]) - max(boxes[i, 1], boxes[j, 1])
            assert w <= 0 or h <= 0


def test_the_legend_has_a_background(qtbot):
    layout = SensorLayout.builtin("medina2022")
    panel = _panel(qtbot)
    panel.set_sensors(SensorGroups.of(layout), [(layout.index("TT"), 2), (layout.index("LL"), 2)])
    times = np.arange(1250) / 250.0
    pos = np.zeros((1250, layout.n_channels, 3), np.float32)
    panel.show_frames(times, pos, 250.0)
    legend = panel.series.plotItem.legend
    import pyqtgraph as pg

    # a wide bright green band across the whole plot, under the legend (not one of its entries)
    vb = panel.series.getViewBox()
    vb.disableAutoRange()
    (x0, x1), (y0, y1) = vb.viewRange()
    band = pg.FillBetweenItem(pg.PlotCurveItem([x0, x1], [y0] * 2), pg.PlotCurveItem([x0, x1], [y1] * 2),
                              brush="#00ff00")  # fmt: skip
    band.setZValue(-100)  # under the curves, as data is
    panel.series.addItem(band)
    qtbot.wait(20)
    box = panel.series.mapFromScene(legend.sceneBoundingRect()).boundingRect()
    image = panel.series.grab().toImage()
    green = _pixels_like(image, "#00ff00", tol=30)
    inside = ((green[:, 0] > box.left() + 2) & (green[:, 0] < box.right() - 2)
              & (green[:, 1] > box.top() + 2) & (green[:, 1] < box.bottom() - 2))  # fmt: skip
    assert len(green) > 1000  # the band is drawn around the legend
    assert inside.sum() == 0  # and the legend covers it


def test_a_short_palate_trace_is_warned_of_on_the_view(qtbot):
    panel = _panel(qtbot)
    x = np.linspace(-15.0, -2.0, 30)
    short = np.column_stack([x, 10 - 0.01 * x**2])  # 13 mm: the simulator's stub
    panel.mid.set_palate(short)
    assert panel.mid.notice.isVisible()
    assert "13 mm" in panel.mid.notice.toPlainText() and "30 mm" in panel.mid.notice.toPlainText()
    qtbot.wait(20)
    image = panel.mid.grab().toImage()
    red = _pixels_like(image, "#c0392b", tol=90)
    assert len(red) > 20 and red[:, 1].mean() < image.height() / 3  # words at the top
    x = np.linspace(-45.0, -2.0, 60)
    panel.mid.set_palate(np.column_stack([x, 10 - 0.01 * x**2]))
    assert not panel.mid.notice.isVisible()
    assert palate_warning(None) is None


def test_the_head_views_name_their_frame(qtbot):
    panel = _panel(qtbot)
    panel.set_frame("anatomical head frame (UI, mastoid midpoint, LMA–RMA)", anatomical=True)
    assert panel.mid.plotItem.titleLabel.text == "midsagittal \u2014 anatomical head frame"
    assert "anterior" in panel.mid.getAxis("bottom").labelString()
    panel.set_frame("device frame", anatomical=False)
    assert "device frame" in panel.coronal.plotItem.titleLabel.text
    assert "anterior" not in panel.mid.getAxis("bottom").labelString()
    assert "up" not in panel.mid.getAxis("left").labelString()
    panel.set_held("head pose held from 1.20 s: LMA not tracked")
    assert panel.mid.notice.isVisible() and "LMA" in panel.coronal.notice.toPlainText()
    panel.set_held(None)
    assert not panel.coronal.notice.isVisible()


def test_traces_and_waveform_share_one_time_axis(qtbot):
    layout = SensorLayout.builtin("medina2022")
    panel = _panel(qtbot, (1200, 760))
    panel.set_sensors(SensorGroups.of(layout), [(layout.index("TT"), 2)])
    times = np.arange(1250) / 250.0
    panel.show_frames(times, np.zeros((1250, layout.n_channels, 3), np.float32), 250.0)
    panel.audio.show_audio(np.zeros(5 * 48000, np.float32), 48000.0, float(times[-1]), 5.0)
    QtWidgets.QApplication.processEvents()

    def x_in_panel(plot, t):
        scene = plot.getViewBox().mapViewToScene(QtCore.QPointF(t, 0.0))
        return plot.mapTo(panel, plot.mapFromScene(scene)).x()

    for t in (0.5, 2.5, 4.5):
        assert abs(x_in_panel(panel.series, t) - x_in_panel(panel.audio.plot, t)) <= 1, t


def test_an_ag501_files_axes_read_mm(qtbot, data_dir):
    from emacap.formats import read_recording
    from emacap.viewer.replay import ReplayWindow
    from emacap.viewer.sources import open_source

    application(offscreen=True)
    win = ReplayWindow(open_source(data_dir / "ag50x" / "artk_ag501.pos", reader=read_recording))
    qtbot.addWidget(win)
    win.resize(1200, 760)
    win.show()
    qtbot.waitExposed(win)
    assert win.error is None, win.error
    win.set_time(0.5)
    QtWidgets.QApplication.processEvents()
    for plot, side in ((win.panel.mid, "bottom"), (win.panel.mid, "left"), (win.panel.coronal, "bottom"),
                       (win.panel.series, "left")):  # fmt: skip
        text = plot.getAxis(side).labelString()
        assert "(mm)" in text and "kmm" not in text, text
