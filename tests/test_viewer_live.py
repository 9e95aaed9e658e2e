"""emacap view --device: the viewer tap's rings, the live window on the simulator."""

from __future__ import annotations

import time

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from PySide6 import QtGui

from emacap.cli.main import main
from emacap.model import AudioBlock, FrameBlock, SensorLayout
from emacap.viewer.live import LiveWindow, ViewerTap
from emacap.viewer.qtapp import application


def _block(seq: np.ndarray, n_ch: int = 4) -> FrameBlock:
    n = len(seq)
    pos = np.repeat(seq.astype(np.float32)[:, None, None], n_ch, axis=1).repeat(3, axis=2)
    return FrameBlock(seq.astype(np.int64), seq * 4_000_000, np.full(n, time.monotonic_ns()),
                      pos, np.zeros((n, n_ch, 2), np.float32), np.zeros((n, n_ch), np.float32),
                      np.zeros(n, np.uint16))  # fmt: skip


def _settle(tap: ViewerTap, frames: int = 0, samples: int = 0) -> None:
    """Until the worker has stored ``frames`` frames and ``samples`` audio samples (an
    empty queue may still have its last block in the worker's hands)."""
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        v = tap.view()
        if not tap.pending and v.frames >= frames and round(v.audio_end_s * tap.audio_rate_hz) >= samples:
            return
        time.sleep(0.001)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.integers(1, 40), min_size=1, max_size=40), st.sets(st.integers(0, 800), max_size=30))
def test_the_tap_keeps_the_newest_window_and_counts_skipped_frames(sizes, holes):
    tap = ViewerTap(4, 250.0, window_s=0.4)  # 100 frames
    seqs = np.setdiff1d(np.arange(sum(sizes)), sorted(holes))
    at = 0
    for n in sizes:
        part = seqs[at:at + n]
        at += n
        if len(part):
            tap.put_frames(_block(part))
    _settle(tap, len(seqs))
    v = tap.view()
    tap.close()
    if not len(seqs):
        assert v.frames == 0
        return
    kept = seqs[-100:]
    np.testing.assert_array_equal(v.times, (kept - seqs[0]) / 250.0)
    np.testing.assert_array_equal(v.positions[:, 2, 1], kept.astype(np.float32))
    assert v.frames == len(seqs)
    assert v.missing == int(seqs[-1] - seqs[0] + 1 - len(seqs))  # holes inside the stream


def test_audio_envelope_level_clipping_and_sync_pulses():
    tap = ViewerTap(2, 250.0, audio_rate_hz=48000.0, sync_channel=1, window_s=1.0, audio_decimate=16)
    t = np.arange(48000) / 48000
    speech = 0.25 * np.sin(2 * np.pi * 300 * t)
    sync = ((np.arange(48000) % 4800) < 48).astype(np.float64)  # a pulse every 100 ms
    audio = np.column_stack([speech, sync]).astype(np.float32)
    for k in range(0, 48000, 1000):  # blocks that do not divide into columns
        tap.put_audio(AudioBlock(k, audio[k:k + 1000], 48000.0))
    _settle(tap, samples=48000)
    v = tap.view()
    assert len(v.audio_lo) == 3000 and abs(v.audio_hi.max() - 0.25) < 1e-3
    assert abs(v.peak_dbfs - 20 * np.log10(0.25)) < 0.05 and not v.clipping
    assert v.pulse_age_s is not None and abs(v.pulse_age_s - (48000 - 43200) / 48000) < 1e-9
    tap.put_audio(AudioBlock(48000, np.ones((480, 2), np.float32), 48000.0))
    _settle(tap, samples=48480)
    assert tap.view().clipping
    tap.close()


def test_the_live_window_draws_the_newest_frame_where_it_is(qtbot):
    application(offscreen=True)
    layout = SensorLayout.builtin("medina2022")
    tap = ViewerTap(16, 250.0)
    win = LiveWindow(tap, layout, fps=60)
    qtbot.addWidget(win)
    rng = np.random.default_rng(0)
    pos = rng.normal(0, 20, (50, 16, 3)).astype(np.float32)
    seq = np.arange(50)
    tap.put_frames(FrameBlock(seq, seq * 4_000_000, np.full(50, time.monotonic_ns()), pos,
                              np.zeros((50, 16, 2), np.float32), np.zeros((50, 16), np.float32),
                              np.zeros(50, np.uint16)))  # fmt: skip
    _settle(tap, 50)
    v = win.refresh()
    assert v is not None and v.frames == 50
    xs, ys = win.panel.mid.dots.getData()
    drawn = [int(s.data()) for s in win.panel.mid.dots.points()]
    for c, x, y in zip(drawn, xs, ys, strict=True):
        np.testing.assert_allclose([x, y], pos[-1, c, [0, 2]])
    assert "50 frames" in win.stats.text() and "missing 0" in win.stats.text()
    assert win.latencies_ms[-1] >= 0
    tap.close()


def test_view_device_screenshot_on_the_simulator(tmp_path, capsys):
    out = tmp_path / "live.png"
    assert main(["view", "--device", "sim://?seed=3", "--time", "1.5", "--screenshot", str(out),
                 "--size", "800x600"]) == 0  # fmt: skip
    assert "800×600" in capsys.readouterr().out
    image = QtGui.QImage(str(out))
    assert (image.width(), image.height()) == (800, 600)
    assert main(["view", "--screenshot", str(out)]) == 2
    assert "either PATH or --device" in capsys.readouterr().err


def test_with_references_the_live_frames_are_head_corrected():
    from emacap.simulators import SimConfig, simulate_trial

    rec, _ = simulate_trial(SimConfig(seed=8), 4.0)  # the simulated head nods and shifts
    refs = rec.layout.references
    tap = ViewerTap(rec.layout.n_channels, rec.rate_hz, ref_channels=refs)
    assert "waiting" in tap.frame_note
    for k in range(0, 250, 5):  # the first second: held for the pose
        tap.put_frames(rec.frames[k:k + 5])
    _settle(tap, 250)
    assert tap.view().frames == 250 and "head frame" in tap.frame_note
    for k in range(250, len(rec.frames), 5):
        tap.put_frames(rec.frames[k:k + 5])
    _settle(tap, len(rec.frames))
    v = tap.view()
    tap.close()
    device = rec.frames.positions[-len(v.times):, refs]
    head = v.positions[:, refs]
    # the references stand still in the head frame while the head moves them in the device's
    assert np.nanstd(head, axis=0).max() < 0.5 < np.nanstd(device, axis=0).max()
    assert v.missing == 0 and v.frames == len(rec.frames)


def _fed_window(qtbot, rec, frames, monitor=None):
    """A live window over a tap (and monitor) fed ``frames`` of ``rec`` in 5-frame blocks."""
    from emacap.viewer.live import viewer_tap

    application(offscreen=True)
    tap = viewer_tap(rec.layout, rec.rate_hz)
    win = LiveWindow(tap, rec.layout, monitor=monitor, fps=1)
    qtbot.addWidget(win)
    win.resize(1200, 800)
    win.show()
    for k in range(0, len(frames), 5):
        tap.put_frames(frames[k:k + 5])
        if monitor is not None:
            monitor.put_frames(frames[k:k + 5])
    _settle(tap, len(frames))
    return win, tap


def test_the_live_view_draws_the_anatomical_head_frame_and_names_it(qtbot):
    from emacap.simulators import SimConfig, simulate_trial
    from emacap.viewer.headframe import ANATOMICAL

    rec, _ = simulate_trial(SimConfig(seed=8), 2.0)
    win, tap = _fed_window(qtbot, rec, rec.frames)
    v = win.refresh()
    tap.close()
    assert v is not None and tap.frame_name == ANATOMICAL
    assert win.panel.mid.plotItem.titleLabel.text.endswith("\u2014 anatomical head frame")
    assert win.panel.coronal.plotItem.titleLabel.text.endswith("\u2014 anatomical head frame")
    lma, rma = (np.nanmedian(v.positions[:, rec.layout.index(n)], axis=0) for n in ("LMA", "RMA"))
    # level and side by side, the left one at +y: not the device's tilted axes
    assert abs(lma[2] - rma[2]) < 0.5 and abs(lma[0] - rma[0]) < 0.5 and lma[1] > 40 > -40 > rma[1]


def test_a_lost_reference_leaves_the_head_drawn_with_the_last_good_pose(qtbot):
    from emacap.simulators import SimConfig, simulate_trial

    rec, _ = simulate_trial(SimConfig(seed=8), 2.0)
    lma = rec.layout.index("LMA")
    frames = rec.frames[:]
    frames.positions[-20:, lma] = np.nan  # the newest 80 ms without the left mastoid
    win, tap = _fed_window(qtbot, rec, frames)
    v = win.refresh()
    tap.close()
    mid = win.panel.mid
    drawn = {int(s.data()) for s in mid.dots.points()}
    assert drawn == set(mid.channels) - {lma}  # every sensor but the lost one: never a blank head
    assert v is not None and v.held == "head pose held (last good pose): LMA not tracked"
    assert mid.notice.isVisible() and "LMA not tracked" in mid.notice.toPlainText()
    assert "LMA not tracked" in win.panel.coronal.notice.toPlainText()


def test_a_lost_sensor_is_marked_where_it_was_last_seen_and_warnings_are_listed(qtbot):
    from emacap.acquisition.monitor import QaMonitor
    from emacap.simulators import SimConfig, simulate_trial

    rec, _ = simulate_trial(SimConfig(seed=8), 2.5)
    tt = rec.layout.index("TT")
    frames = rec.frames[:]
    frames.positions[-100:, tt] = np.nan  # the tongue tip lost for the last 0.4 s
    monitor = QaMonitor(rec.layout, rec.rate_hz, sync_channel=None)
    win, tap = _fed_window(qtbot, rec, frames, monitor)
    deadline = time.monotonic() + 10
    while monitor.pending and time.monotonic() < deadline:
        time.sleep(0.001)
    v = win.refresh()
    tap.close()
    monitor.close()
    assert v is not None
    last = v.positions[-101, tt]  # the last frame it was tracked in, as drawn
    xs, ys = win.panel.mid.lost.getData()
    np.testing.assert_allclose(np.column_stack([xs, ys]), [last[[0, 2]]], atol=1e-4)
    label = win.panel.mid.labels[win.panel.mid.channels.index(tt)]
    assert label.isVisible() and label.toPlainText() == "TT"
    assert "lost: TT" in win.panel.mid.notice.toPlainText()
    assert any(w.sensor == "TT" for w in monitor.warnings())
    assert "TT" in win.history.text() and " s " in win.history.text()


def test_live_audio_lies_on_the_frames_time_axis_by_the_host_clock():
    tap = ViewerTap(4, 250.0, audio_rate_hz=48000.0, window_s=5.0)
    t0 = 10_000_000_000
    seq = np.arange(1000)
    block = _block(seq)
    block.host_time_ns[:] = t0 + seq * 4_000_000  # received as sampled, 4 ms apart
    tap.put_frames(block)
    # the sound card's own count starts late (its clock is not the device's) and its
    # newest block came in 200 ms before the newest frame
    for k in range(10):
        tap.put_audio(AudioBlock(k * 4800, np.zeros((4800, 1), np.float32), 48000.0,
                                 host_time_ns=t0 + 999 * 4_000_000 - 200_000_000 - (9 - k) * 100_000_000))  # fmt: skip
    _settle(tap, 1000, 48000)
    v = tap.view()
    tap.close()
    assert abs(v.audio_end_s - 1.0) < 1e-9  # the audio's own clock: 1 s of samples
    assert abs(v.audio_at_s - (v.times[-1] - 0.2)) < 1e-9  # on the frames' axis: 0.2 s before the newest
