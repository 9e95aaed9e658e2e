"""The replay view's rows under the waveform (issue 17, item 4): the spectrogram in
dBFS, word and phone labels, one sensor's tangential speed and the whole-trial
overview; and the bad input of the issue (no audio, unknown names, one frame),
each drawing what it has and saying what it lacks. pytest-qt, offscreen."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from PySide6 import QtCore, QtGui

from emacap.formats import read_recording, write_recording
from emacap.formats.textgrid import write_textgrid
from emacap.kinematics import span_frames, speed
from emacap.model import Channel, ChannelRole, FrameBlock, Recording, SensorLayout
from emacap.recording_info import CoordinateFrame, Interval, RecordingInfo
from emacap.simulators import SimConfig, simulate_trial
from emacap.viewer.qtapp import application
from emacap.viewer.replay import ReplayWindow, audio_positions
from emacap.viewer.sources import Source, Trial, open_source
from emacap.viewer.spectrogram import MAX_COLUMNS, SpectrogramColumns, SpectrogramView
from emacap.viewer.tracks import SPEED_SPAN_S

MVIEW = Path(__file__).parent / "data" / "mview" / "F01_B01_S01_R01_N.mat"
RATE, AUDIO = 250.0, 48000


def _show(qtbot, win, size=(1200, 900)):
    qtbot.addWidget(win)
    win.resize(*size)
    win.show()
    qtbot.waitExposed(win)
    return win


def _window(qtbot, source, **kw):
    application(offscreen=True)
    return _show(qtbot, ReplayWindow(source, **kw))


def _one(rec, name="trial"):
    return Source(Path(name), [Trial(name, lambda: rec)])


def _x_pixel(plot, t):
    """The window x (px) where time ``t`` lands in a plot widget's view box."""
    vb = plot.getViewBox()
    p = plot.mapFromScene(vb.mapViewToScene(QtCore.QPointF(t, 0)))
    return plot.mapTo(plot.window(), p).x()


def _tone(seconds, hz=1000.0, amp=0.5):
    t = np.arange(int(seconds * AUDIO)) / AUDIO
    return (amp * np.sin(2 * np.pi * hz * t)).astype(np.float32)


def test_a_1khz_tone_peaks_in_the_1khz_row_at_its_level_in_dbfs(qtbot):
    application(offscreen=True)
    view = _show(qtbot, SpectrogramView(), (900, 160))
    x = _tone(6.0)
    view.set_audio(x, AUDIO)
    start, end = 1 * AUDIO, 6 * AUDIO
    view.show_window(start, end, end, 6.0, AUDIO, (1.0, 6.0))
    levels, _, _ = view.columns.window(start, end)  # the window's own columns
    freqs = view.columns.freqs
    assert levels.shape[1] == len(freqs) and freqs[-1] <= 8000 and 0 < len(levels) <= MAX_COLUMNS
    assert view.levels.shape[1] == len(freqs)  # the image: the window and a page beyond it
    inside = levels[5:-5]
    peak_rows = np.argmax(inside, axis=1)
    assert set(freqs[peak_rows]) == {1000.0}
    # amplitude 0.5 is -6.02 dB re full scale; far from the tone, the window's leakage only
    np.testing.assert_allclose(inside.max(axis=1), 20 * np.log10(0.5), atol=0.5)
    assert inside[:, freqs >= 3000].max() < -60
    assert view.scale.getAxis("right").labelText == "dBFS"
    assert view.scale.getViewBox().viewRange()[1] == pytest.approx([-90, 0])
    # in the pixels: dark at 1 kHz, white at 5 kHz, at the same time
    qtbot.wait(20)
    image = view.plot.grab().toImage()
    vb = view.plot.getViewBox()

    def grey(t, khz):
        p = view.plot.mapFromScene(vb.mapViewToScene(QtCore.QPointF(t, khz)))
        return QtGui.QColor(image.pixel(p.x(), p.y())).lightness()

    assert grey(3.0, 1.0) < 80 and grey(3.0, 5.0) > 200


def test_a_step_computes_only_the_new_columns_and_moves_the_view_over_the_image(qtbot):
    application(offscreen=True)
    rng = np.random.default_rng(1)
    x = (0.1 * rng.standard_normal(10 * AUDIO)).astype(np.float32)
    cols = SpectrogramColumns(x, AUDIO)
    end = 7 * AUDIO
    before, _, hop = cols.window(end - 5 * AUDIO, end)
    before = before.copy()
    after, _, _ = cols.window(end - 5 * AUDIO + hop, end + hop)
    assert len(after) == len(before)
    np.testing.assert_array_equal(after[:-1], before[1:])  # kept, not computed again
    # and each column is its own stretch's power: the same as computed alone
    alone, _, _ = SpectrogramColumns(x, AUDIO).window(end - 5 * AUDIO + hop, end + hop)
    np.testing.assert_allclose(alone, after, atol=1e-4)
    # the view: a step within the page drawn moves the view only, the image stays
    view = SpectrogramView()
    qtbot.addWidget(view)
    view.set_audio(x, AUDIO)
    view.show_window(end - 5 * AUDIO, end, end, 7.0, AUDIO, (2.0, 7.0))
    image = view.image.image
    view.show_window(end - 5 * AUDIO + hop, end + hop, end + hop, 7.0 + hop / AUDIO, AUDIO,
                     (2.0 + hop / AUDIO, 7.0 + hop / AUDIO))  # fmt: skip
    assert view.image.image is image
    assert view.plot.getViewBox().viewRange()[0] == pytest.approx([2.0 + hop / AUDIO, 7.0 + hop / AUDIO])


def test_the_spectrogram_lies_on_the_trials_audio_axis_through_its_sync_model(qtbot):
    """A tone burst heard with frame 250 (1.0 s) starts at 1.0 s in the spectrogram, as
    in the waveform, though the EMA starts 50 ms into the audio; and the spectrogram,
    labels, speed and waveform put one time at one x."""
    from emacap.sync import synchronize_recording

    rec, _ = simulate_trial(SimConfig(seed=9, clock_offset_s=0.05), 3.0)
    rec = synchronize_recording(rec).attach_to(rec)
    at = audio_positions(rec)
    audio = rec.audio.copy()
    burst = int(round(at[250]))
    audio[:, 0] = 0.0
    audio[burst : burst + 4800, 0] = _tone(0.1, 2000.0)
    rec = replace(rec, audio=audio, info=rec.info.replace(words=(Interval(0.5, 1.0, "canoe"),)))
    win = _window(qtbot, _one(rec))
    win.set_time(2.0)
    spec = win.spectrogram
    levels, first, hop = spec.columns.window(*_audio_window(win))
    row = int(np.argmin(np.abs(spec.columns.freqs - 2000)))
    loud = np.flatnonzero(levels[:, row] > -20)
    # column i covers first + i*hop samples; through the model that is at_s + (s - at)/rate
    onset_s = 2.0 + (first + loud[0] * hop - at[500]) / AUDIO
    assert abs(onset_s - 1.0) < 0.012  # within the 8 ms window and a column
    qtbot.wait(20)
    xs = [_x_pixel(p, 1.0) for p in (win.panel.audio.plot, spec.plot, win.labels.plot, win.speed.plot,
                                        win.panel.series)]  # fmt: skip
    assert max(xs) - min(xs) <= 1, xs


def _audio_window(win):
    at = float(audio_positions(win.rec)[win.index])
    end = int(round(at)) + 1
    return end - int(round(win.panel.series.window_s * AUDIO)), end


def test_mview_words_and_phones_are_drawn_at_their_times(qtbot):
    win = _window(qtbot, open_source(MVIEW, reader=read_recording))
    win.zoom(0.2, 1.4)  # a 1.2 s window: every word wide enough for its text
    words = {w.label: w for w in win.rec.info.words}
    assert [t.name for t in win.labels.tiers] == ["words", "phones"]
    shown = {win.labels.tiers[k].text[i]: (k, i) for k, i in win.labels.shown}
    assert {"THE", "BIRCH", "CANOE", "SLID"} <= set(shown) and "sp" not in shown
    canoe = words["CANOE"]
    item = win.labels.texts[win.labels.shown.index(shown["CANOE"])]
    assert item.isVisible() and item.toPlainText() == "CANOE"
    assert abs(item.pos().x() - 0.5 * (canoe.start_s + canoe.end_s)) < 1e-9
    x, y = win.labels.boundaries.getData()
    for t in (canoe.start_s, canoe.end_s):
        assert np.isclose(x, t).sum() >= 2  # a boundary through its row
    # in the pixels: a boundary's grey line at CANOE's start, white just beside it
    qtbot.wait(20)
    plot = win.labels.plot
    image = plot.grab().toImage()
    vb = plot.getViewBox()
    p = plot.mapFromScene(vb.mapViewToScene(QtCore.QPointF(canoe.start_s, 1.5)))
    assert min(QtGui.QColor(image.pixel(p.x() + d, p.y())).lightness() for d in (-1, 0, 1)) < 200
    assert QtGui.QColor(image.pixel(p.x() + 6, p.y() + 6)).lightness() > 240
    phones = [win.labels.tiers[1].text[i] for k, i in win.labels.shown if k == 1]
    assert "B" in phones and "K" in phones


def test_a_textgrid_beside_the_wav_labels_the_trial(qtbot, tmp_path):
    rec, _ = simulate_trial(SimConfig(seed=4), 2.0)
    write_recording(tmp_path / "0001.pos", rec)
    info = RecordingInfo(words=(Interval(0.3, 0.9, "hello"), Interval(0.9, 1.6, "world")),
                         phones=(Interval(0.3, 0.5, "h"),))  # fmt: skip
    write_textgrid(tmp_path / "0001.TextGrid", info, 2.0)
    win = _window(qtbot, open_source(tmp_path / "0001.pos", reader=read_recording))
    win.set_time(1.8)
    texts = {win.labels.tiers[k].text[i] for k, i in win.labels.shown}
    assert {"hello", "world", "h"} <= texts
    item = win.labels.texts[[win.labels.tiers[k].text[i] for k, i in win.labels.shown].index("world")]
    assert abs(item.pos().x() - 1.25) < 1e-9


def test_a_click_on_the_overview_moves_the_cursor_and_a_drag_zooms(qtbot):
    rec, _ = simulate_trial(SimConfig(seed=6), 4.0)
    win = _window(qtbot, _one(rec))
    ov = win.overview
    assert ov.what == "audio envelope"
    t, y = ov.trace.getData()
    assert 0 <= t.min() and t.max() <= 4.0 and len(t) <= 4000
    qtbot.wait(20)
    vb = ov.plot.getViewBox()
    target = ov.plot.mapFromScene(vb.mapViewToScene(QtCore.QPointF(2.5, 0)))
    qtbot.mouseClick(ov.plot.viewport(), QtCore.Qt.MouseButton.LeftButton, pos=target)
    assert abs(win.index / RATE - 2.5) < 2 * 4.0 / vb.width()  # within two pixels
    assert ov.now_line.value() == pytest.approx(win.index / RATE)
    assert ov.region.getRegion() == pytest.approx((win.index / RATE - 5.0, win.index / RATE)) or \
        ov.region.getRegion()[0] == 0.0
    # dragging the region's edges: the window it spans is what the traces show
    ov.region.setRegion((1.0, 2.0))
    assert win.panel.series.window_s == pytest.approx(1.0) and win.index == 500
    lo, hi = win.panel.series.getViewBox().viewRange()[0]
    assert (lo, hi) == pytest.approx((1.0, 2.0))
    assert win.spectrogram.plot.getViewBox().viewRange()[0] == pytest.approx([1.0, 2.0])


def _circle_trial(n_frames=1000, radius=10.0, hz=1.0, names=("TT", "UL", "LL")):
    t = np.arange(n_frames) / RATE
    pos = np.zeros((n_frames, len(names), 7), np.float32)
    pos[:, 0, 0] = radius * np.cos(2 * np.pi * hz * t)
    pos[:, 0, 2] = radius * np.sin(2 * np.pi * hz * t)
    pos[:, 1:, 0] = 5.0
    pos[:, 1:, 2] = np.arange(1, len(names))[None, :] * 10.0
    layout = SensorLayout("circle", tuple(Channel(n, ChannelRole.ARTICULATOR) for n in names))
    return Recording(layout, FrameBlock.from_pos_array(pos, RATE), RATE,
                     info=RecordingInfo(frame=CoordinateFrame.HEAD))  # fmt: skip


def test_the_speed_trace_is_the_kinematics_of_a_known_motion(qtbot):
    rec = _circle_trial()
    win = _window(qtbot, _one(rec))
    assert win.speed.channel == 0 and win.speed_choice.currentText() == "TT"
    win.set_time(3.0)
    t, v = win.speed.curve.getData()
    span = span_frames(RATE, SPEED_SPAN_S)
    expect = speed(rec.frames.positions[:, 0], RATE, span)
    k = np.round(t * RATE - span / 2).astype(int)
    np.testing.assert_allclose(v, expect[k], rtol=1e-6)
    # the 5 s window from the trial's start, each speed at the middle of its span
    assert t[0] == pytest.approx(span / 2 / RATE) and t[-1] == pytest.approx(3.0, abs=1.01 / RATE)
    # 10 mm at 1 Hz: 62.8 mm/s, less the chord's shortening over 20 ms
    dt = span / RATE
    np.testing.assert_allclose(v, 2 * 10.0 * np.sin(np.pi * dt) / dt, rtol=1e-3)
    assert "TT tangential speed" in win.speed.label.toPlainText()
    # another sensor chosen: its speed (UL does not move)
    win.speed_choice.setCurrentText("UL")
    assert win.speed.channel == 1 and np.nanmax(win.speed.curve.getData()[1]) < 1e-3


def test_a_trial_without_audio_draws_the_rest_and_says_so(qtbot):
    rec, _ = simulate_trial(SimConfig(seed=5), 2.0)
    rec = replace(rec, audio=None, audio_rate_hz=None)
    win = _window(qtbot, _one(rec))
    win.set_time(1.5)
    assert win.error is None
    assert win.spectrogram.said() == "no audio in this trial: no spectrogram"
    assert win.spectrogram.note.isVisible() and win.labels.note.isVisible()  # on the picture
    assert win.labels.said() == "no word or phone labels in this recording"
    assert win.overview.said() == "no audio: TD z shown"
    t, y = win.overview.trace.getData()
    assert len(t) > 10 and np.isfinite(y).any()  # the sensor's trace instead
    assert len(win.speed.curve.getData()[0]) > 100 and win.speed.said() == ""


def test_a_layout_with_unknown_names_says_whose_speed_it_draws(qtbot, tmp_path):
    names = ["coil_a", "wand", "Sensor 7"]
    rng = np.random.default_rng(4)
    pos = rng.normal(0, 15, (100, 3, 7)).astype(np.float32)
    layout = SensorLayout("lab", tuple(Channel(n) for n in names))
    write_recording(tmp_path / "odd.pos", Recording(layout, FrameBlock.from_pos_array(pos), 250.0))
    win = _window(qtbot, open_source(tmp_path / "odd.pos", reader=read_recording))
    win.set_index(60)
    assert win.error is None
    assert win.speed.said() == "no tongue tip (TT) in this layout: the speed of coil_a"
    assert win.speed.channel == 0 and len(win.speed.curve.getData()[0]) > 10
    assert [win.speed_choice.itemText(i) for i in range(win.speed_choice.count())] == names


def test_a_one_frame_trial_draws_its_frame_and_says_what_it_cannot(qtbot):
    rec, _ = simulate_trial(SimConfig(seed=5), 1.0)
    rec = replace(rec, frames=rec.frames[:1], audio=rec.audio[:192])
    win = _window(qtbot, _one(rec))
    assert win.error is None and len(win.times) == 1
    assert win.speed.said() == "one frame in this trial: no speed (it takes two)"
    assert win.spectrogram.said() == "audio too short for a spectrogram (192 samples < 384)"
    assert len(win.panel.mid.dots.getData()[0]) > 3  # the frame is drawn
    qtbot.keyClick(win, QtCore.Qt.Key.Key_Right)
    qtbot.keyClick(win, QtCore.Qt.Key.Key_End)
    assert win.index == 0 and win.error is None


def test_a_tier_finds_the_labels_of_a_window_as_a_scan_of_them_all_would():
    from emacap.viewer.annotations import Tier

    rng = np.random.default_rng(2)
    starts = rng.uniform(0, 100, 300)
    spans = rng.exponential(0.5, 300)  # some overlap, some nested
    tier = Tier.of("words", [Interval(float(a), float(a + d), str(i))
                             for i, (a, d) in enumerate(zip(starts, spans, strict=True))])  # fmt: skip
    for t0 in rng.uniform(-5, 105, 200):
        t1 = t0 + rng.uniform(0, 10)
        got = {tier.text[i] for i in tier.visible(t0, t1)}
        assert got == {str(i) for i in range(300) if starts[i] + spans[i] > t0 and starts[i] < t1}
    assert len(Tier.of("phones", []).visible(0, 1)) == 0
