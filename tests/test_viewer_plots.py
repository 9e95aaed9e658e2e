"""emacap.viewer.plots: the figures drawn from real (simulated and mview) recordings.

Every figure is rendered to a PNG, decoded again and checked for its pixel size
and for not being blank; the artists are checked for what each figure promises
(dropouts shaded, references marked, the loose moment drawn, residuals right).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from matplotlib.collections import PolyCollection
from matplotlib.image import imread

from emacap.calibration import qa_report
from emacap.cli.main import main
from emacap.errors import UsageError
from emacap.formats import read_pos, read_recording, read_wav
from emacap.sync import synchronize
from emacap.viewer._figure import decimate_line, envelope
from emacap.viewer.plot_trial import spectrogram_db
from emacap.viewer.plots import (
    qa_figure,
    reference_distances,
    resolve_sensors,
    save_png,
    sync_figure,
    trial_figure,
)

MVIEW = Path(__file__).parent / "data" / "mview" / "F01_B01_S01_R01_N.mat"
DPI = 50  # small images keep the tests fast; the layout is the same at any dpi


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 4 s simulated trial with dropouts, 40 ppm drift and the left mastoid coming loose."""
    out = tmp_path_factory.mktemp("sim")
    rc = main(
        ["simulate", "--out", str(out), "--trials", "1", "--seconds", "4", "--seed", "2",
         "--dropout-rate", "0.002", "--loose", "LMA:2.5:3", "--drift-ppm", "40",
         "--pulse-period", "50"]
    )  # fmt: skip
    assert rc == 0
    return out


def _small_figure():  # noqa: ANN202
    """A one-line figure, for tests of the file handling rather than the drawing."""
    from emacap.viewer._figure import new_figure

    fig = new_figure((4.0, 3.0))
    fig.add_subplot().plot([0, 1], [1, 0])
    return fig


def _suptitle(fig) -> str:  # noqa: ANN001
    # Figure.get_suptitle is matplotlib >= 3.8; the dependency allows 3.7
    get = getattr(fig, "get_suptitle", None)
    return get() if get else fig._suptitle.get_text()


def _check_png(path: Path, size_in: tuple[float, float], dpi: int = DPI) -> np.ndarray:
    img = imread(str(path))
    h, w = img.shape[:2]
    # Agg truncates figsize × dpi to whole pixels
    assert abs(w - size_in[0] * dpi) < 1 and abs(h - size_in[1] * dpi) < 1, (w, h)
    rgb = img[:, :, :3]
    assert rgb.std() > 0.05, "blank image"
    return rgb


def test_trial_figure_sim(session: Path, tmp_path: Path) -> None:
    rec = read_recording(session / "trials" / "0001.pos")
    fig = trial_figure(rec)
    out = save_png(fig, tmp_path / "trial.png", dpi=DPI)
    _check_png(out, tuple(fig.get_size_inches()))
    axes = fig.get_axes()
    # waveform + spectrogram + legend box + 10 articulators × (x, z) + two midsagittal views
    assert len(axes) == 3 + 2 * 10 + 2
    labels = {ax.get_ylabel().split("\n")[0] for ax in axes}
    assert {"TD", "TT", "LJ"} <= labels and "UI" not in labels  # references are not strips
    assert any(ax.get_title(loc="left") == "x (mm, device frame)" for ax in axes)
    assert any(ax.get_title(loc="left") == "z (mm, device frame)" for ax in axes)
    # dropout spans are shaded: the strip of every sensor that lost frames has a fill
    lost = ~rec.frames.valid()
    for ax in axes:
        name = ax.get_ylabel().split("\n")[0]
        if name in rec.layout.names:  # a strip (the midsagittal views' ylabel is "z (mm)")
            ch = rec.layout.index(name)
            fills = [c for c in ax.collections if isinstance(c, PolyCollection)]
            assert bool(fills) == bool(lost[:, ch].any()), name
    # the three references are marked ▲ in the full midsagittal view
    mid = next(ax for ax in axes if ax.get_title() == "midsagittal plane (x–z)")
    triangles = [ln for ln in mid.get_lines() if ln.get_marker() == "^"]
    assert len(triangles) == len(rec.layout.references) == 3
    # no two sensor labels overlap in either midsagittal view, as drawn
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    for ax in axes:
        if not ax.get_title().startswith(("midsagittal", "articulators")):
            continue
        boxes = [(t.get_text(), t.get_window_extent(renderer)) for t in ax.texts
                 if t.get_text() in rec.layout.names]  # fmt: skip
        boxes = [(a, b) for a, b in boxes if b.width > 1]  # clipped ones (off the close-up) are not drawn
        assert len(boxes) >= 10
        for i, (a, ba) in enumerate(boxes):
            for b, bb in boxes[i + 1 :]:
                assert not ba.overlaps(bb), f"{ax.get_title()}: labels {a} and {b} overlap"


def test_trial_figure_mview_window_and_sensors(tmp_path: Path) -> None:
    rec = read_recording(MVIEW)
    sensors = resolve_sensors(rec.layout, "TT,tb,3")  # TT twice (name and number): once
    assert sensors == [2, 1]
    fig = trial_figure(rec, sensors=sensors, start_s=0.5, end_s=1.5)
    out = save_png(fig, tmp_path / "m.png", dpi=DPI)
    _check_png(out, tuple(fig.get_size_inches()))
    strip = next(ax for ax in fig.get_axes() if ax.get_ylabel() == "TT")
    assert strip.get_xlim() == pytest.approx((0.5, 1.5))
    assert any(ax.get_title(loc="left") == "x (mm, head frame)" for ax in fig.get_axes())
    words = [t.get_text() for ax in fig.get_axes() for t in ax.texts]
    assert "canoe" in words  # mview word labels inside the window are drawn
    assert "planks" not in words  # … and those outside are not


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"start_s": 2.0, "end_s": 2.0}, "empty time range"),
        ({"start_s": 9.0}, "outside the trial"),
        ({"end_s": -1.0}, "outside the trial"),
        ({"sensors": [99]}, "--sensors: channel 100 out of range"),
        ({"sensors": []}, "no tracked sensor"),
    ],
)
def test_trial_figure_bad_input(kw: dict, match: str) -> None:
    rec = read_recording(MVIEW)
    with pytest.raises(UsageError, match=match):
        trial_figure(rec, **kw)


def test_resolve_sensors_names_the_option() -> None:
    rec = read_recording(MVIEW)
    with pytest.raises(UsageError, match=r"^--sensors: no channel 'XX'"):
        resolve_sensors(rec.layout, "TT,XX")


def _residual_axes(fig):  # noqa: ANN001, ANN202
    return next(ax for ax in fig.get_axes() if ax.get_title(loc="left") == "pulse-fit residuals")


def test_sync_figure_and_residuals(session: Path, tmp_path: Path) -> None:
    pos = read_pos(session / "trials" / "0001.pos")
    audio, sr = read_wav(session / "trials" / "0001.wav")
    result = synchronize(pos.frames(), audio, frame_rate_hz=pos.rate_hz, audio_rate_hz=sr,
                         pulse_period=50)  # fmt: skip
    q, p = result.quality, result.pulses
    assert p is not None and p.used.all() and int(p.used.sum()) == q.pulses_used >= 19
    fig = sync_figure(result, audio[:, 1], title="0001.pos ↔ 0001.wav")
    title = _suptitle(fig)
    assert abs(q.drift_ppm - 40.0) < 0.5
    assert f"sync by pulses, drift {q.drift_ppm:+.2f} ppm" in title
    assert f"residual RMS {q.residual_rms_us:.2f} µs, max {q.residual_max_us:.2f} µs" in title
    # the points drawn are the fit's residuals, at their frames' times
    line = next(ln for ln in _residual_axes(fig).get_lines() if ln.get_marker() == "o")
    assert np.allclose(line.get_xdata(), p.seq / pos.rate_hz)
    assert np.allclose(line.get_ydata(), p.residual_us(result.model))
    out = save_png(fig, tmp_path / "sync.png", dpi=DPI)
    _check_png(out, (12.8, 8.0))
    zoom = next(ax for ax in fig.get_axes() if ax.get_title(loc="left").startswith("one leading"))
    legend = [t.get_text() for t in zoom.get_legend().get_texts()]
    assert any("sub-sample crossing" in t for t in legend)


def test_sync_figure_marks_a_rejected_edge(session: Path) -> None:
    """A pulse delayed by 10 samples (a glitch in the sync line) is drawn apart, as rejected."""
    pos = read_pos(session / "trials" / "0001.pos")
    audio, sr = read_wav(session / "trials" / "0001.wav")
    sync = audio[:, 1].copy()
    edge = int(round(2.0 * sr))  # the pulse of frame 500 (seq % 50 == 0), 2 s in
    sync[edge - 30 : edge + 200] = np.roll(sync[edge - 30 : edge + 200], 10)
    faulty = np.column_stack([audio[:, 0], sync])
    result = synchronize(pos.frames(), faulty, frame_rate_hz=pos.rate_hz, audio_rate_hz=sr,
                         pulse_period=50)  # fmt: skip
    p = result.pulses
    assert p is not None and p.seq[~p.used].tolist() == [500]
    ax = _residual_axes(sync_figure(result, sync))
    # ≈ 208 µs late: far off the scale of the others, so drawn ▲ at the top at 2.0 s, with its value
    (mark,) = [ln for ln in ax.get_lines() if ln.get_marker() == "^"]
    assert mark.get_xdata()[0] == 2.0 and mark.get_ydata()[0] > 0.9 * ax.get_ylim()[1]
    late = 10 / sr * 1e6
    (label,) = [t for t in ax.texts if t.get_text().endswith(" µs")]
    assert float(label.get_text().split()[0]) == pytest.approx(late, rel=0.05)
    assert any("1 rejected edge(s) off the scale" in t.get_text() for t in ax.texts)


def test_qa_figure_marks_the_loose_reference(session: Path, tmp_path: Path) -> None:
    rec = read_recording(session / "trials" / "0001.pos")
    report = qa_report(rec)
    assert report.loose_sensor == "LMA"
    fig = qa_figure(rec, report)
    out = save_png(fig, tmp_path / "qa.png", dpi=DPI)
    _check_png(out, (12.8, 8.0))
    rig = next(ax for ax in fig.get_axes() if ax.get_title(loc="left").startswith("reference"))
    xs = [ln.get_xdata()[0] for ln in rig.get_lines() if len(ln.get_xdata()) == 2]
    assert any(x == pytest.approx(report.loose_at_s) for x in xs)  # the axvline
    assert any("LMA came loose" in t.get_text() for t in rig.texts)
    # distances drawn are the report's pairs, with the report's means
    for (a, b, d), p in zip(reference_distances(rec, report), report.rigidity, strict=True):
        assert (a, b) == (p.a, p.b)
        assert np.nanmean(d) == pytest.approx(p.mean_mm, abs=1e-6)


def test_qa_figure_without_rms_or_references(tmp_path: Path) -> None:
    rec = read_recording(MVIEW)  # mview: no rms, no reference sensors
    fig = qa_figure(rec, qa_report(rec))
    texts = [t.get_text() for ax in fig.get_axes() for t in ax.texts]
    assert any("stores no rms" in t for t in texts)
    assert any("no reference sensor pairs" in t for t in texts)
    _check_png(save_png(fig, tmp_path / "q.png", dpi=DPI), (12.8, 8.0))


def test_save_png_is_atomic(tmp_path: Path) -> None:
    """A figure that fails to draw leaves the previous image and no temporary file."""
    from matplotlib.artist import Artist

    class Broken(Artist):
        def draw(self, renderer):  # noqa: ANN001 - matplotlib's signature
            raise RuntimeError("injected draw failure")

    target = tmp_path / "keep.png"
    target.write_bytes(b"old image")
    fig = _small_figure()
    fig.add_artist(Broken())
    with pytest.raises(RuntimeError, match="injected"):
        save_png(fig, target, dpi=DPI)
    assert target.read_bytes() == b"old image"
    assert os.listdir(tmp_path) == ["keep.png"]


@pytest.mark.parametrize(("name", "match"), [("x.jpg", "PNG"), ("missing/x.png", "does not exist")])
def test_save_png_checks_the_path(tmp_path: Path, name: str, match: str) -> None:
    with pytest.raises(UsageError, match=match):
        save_png(_small_figure(), tmp_path / name)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-1, 1, width=32), min_size=1, max_size=300),
    st.integers(1, 50),
)
def test_envelope_bounds_every_sample(values: list[float], cols: int) -> None:
    x = np.asarray(values, np.float32)
    centre, lo, hi = envelope(x, cols)
    assert len(centre) == len(lo) == len(hi) == min(len(x), cols)
    assert lo.min() == x.min() and hi.max() == x.max()
    assert np.all(lo <= hi)
    # each sample lies inside the envelope of the chunk containing it
    # chunks are [floor(i n / k), floor((i + 1) n / k)): contiguous, sizes within one
    bounds = np.linspace(0, len(x), len(lo) + 1).astype(np.int64)
    assert np.ptp(np.diff(bounds)) <= 1
    chunk = np.searchsorted(bounds[1:-1], np.arange(len(x)), side="right")
    assert np.all((lo[chunk] <= x) & (x <= hi[chunk]))


def test_spectrogram_finds_a_tone_and_bounds_its_columns() -> None:
    sr = 16000.0
    t = np.arange(int(30 * sr)) / sr  # 30 s: far more frames than columns
    x = 0.5 * np.sin(2 * np.pi * 1000.0 * t)
    times, freqs, db = spectrogram_db(x, sr, max_columns=500)
    assert db.shape == (len(freqs), len(times)) and len(times) == 500
    peak = freqs[np.argmax(db.mean(axis=1))]
    assert abs(peak - 1000.0) <= freqs[1]
    assert times[0] >= 0 and times[-1] <= 30.0
    with pytest.raises(UsageError, match="too short"):
        spectrogram_db(x[:10], sr)


def test_png_palette_keeps_the_picture(tmp_path: Path) -> None:
    """The 256-colour PNG differs from the true-colour render by little more than rounding."""
    from PIL import Image

    from emacap.viewer._figure import render_rgb

    rec = read_recording(MVIEW)
    rec.audio = None  # strips and midsagittal view only: a quicker figure
    # two identical figures: drawing one twice moves constrained layout by a pixel here and there
    rgb = render_rgb(trial_figure(rec, sensors=[2]), DPI).astype(np.int16)
    with Image.open(save_png(trial_figure(rec, sensors=[2]), tmp_path / "p.png", dpi=DPI)) as im:
        assert im.mode == "P"
        assert im.info.get("Software") == "emacap"
        back = np.asarray(im.convert("RGB"), np.int16)
    assert back.shape == rgb.shape
    err = np.abs(back - rgb).max(axis=2)
    assert err.mean() < 0.5 and np.percentile(err, 99.9) < 32
    white = (rgb == 255).all(axis=2)
    assert (back[white] == 255).all()  # the background stays exactly white


def test_lost_frames_break_the_lines_and_are_shaded() -> None:
    rec = read_recording(MVIEW)
    keep = np.ones(len(rec.frames), bool)
    keep[100:120] = False  # 0.2 s of frames never arrived: seq jumps from 99 to 120
    rec.frames = rec.frames[np.flatnonzero(keep)]
    assert rec.frames.gaps().tolist() == [100]
    fig = trial_figure(rec, sensors=[2])
    strip = next(ax for ax in fig.get_axes() if ax.get_ylabel() == "TT")
    x = strip.get_lines()[0].get_xdata()
    assert np.isnan(x).sum() == 1  # one break, at the gap
    fills = [c for c in strip.collections if isinstance(c, PolyCollection)]
    assert len(fills) == 1  # the grey lost-frames span (no NaN dropouts in this file)
    (x0, _), (x1, _) = fills[0].get_paths()[0].get_extents().get_points()
    # it covers the slots of frames 100..119 (1.00..1.19 s at 100 Hz), and no more
    assert (x0, x1) == pytest.approx((0.995, 1.195))


def test_long_spectrogram_columns_average_their_span() -> None:
    """A tone switched on for 1 s of 60 s lights the columns over that second, and only them."""
    sr = 8000.0
    x = np.zeros(int(60 * sr))
    on = slice(int(30 * sr), int(31 * sr))
    x[on] = 0.5 * np.sin(2 * np.pi * 1000.0 * np.arange(on.stop - on.start) / sr)
    times, freqs, db = spectrogram_db(x, sr, max_columns=120)  # columns 0.5 s apart
    row = db[np.argmin(np.abs(freqs - 1000.0))]
    lit = times[row > row.max() - 20]
    assert lit.min() > 29.4 and lit.max() < 31.6 and len(lit) >= 2


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-1e3, 1e3) | st.just(float("nan")), min_size=1, max_size=400),
    st.integers(2, 60),
)
def test_decimate_line_keeps_peaks_and_gaps(values: list[float], max_points: int) -> None:
    v = np.asarray(values)
    t = np.arange(len(v), dtype=np.float64)
    td, vd = decimate_line(t, v, max_points)
    if len(v) <= max_points:
        assert td is t and vd is v
        return
    assert len(td) == len(vd) <= max_points and np.all(np.diff(td) >= 0)
    finite = np.isfinite(v)
    if finite.all():
        assert vd.max() == v.max() and vd.min() == v.min()  # peaks survive
    else:
        assert np.isnan(vd).any()  # a dropout still breaks the line
    # every drawn value is one of the chunk's own samples
    assert np.all(np.isin(vd[np.isfinite(vd)], v[finite]))


def test_sync_figure_without_pulses(session: Path) -> None:
    """Host-time sync (no sync channel): the pulse panels say so, the drift line is drawn."""
    from emacap.model import AudioBlock

    pos = read_pos(session / "trials" / "0001.pos")
    audio, sr = read_wav(session / "trials" / "0001.wav")
    frames = pos.frames().copy()
    frames.host_time_ns = (frames.seq * 4_000_000 + 2_000_000).astype(np.int64)  # 250 Hz
    blocks = [
        AudioBlock(i, audio[i : i + 480], sr, host_time_ns=int((i + 480) / sr * 1e9) + 2_000_000)
        for i in range(0, len(audio) - 479, 480)
    ]
    result = synchronize(frames, blocks, frame_rate_hz=pos.rate_hz, audio_rate_hz=sr,
                         sync_channel=None)  # fmt: skip
    assert result.edges is None and result.quality.method == "host-time"
    fig = sync_figure(result, audio[:, 1], title="host time")
    texts = [t.get_text() for ax in fig.get_axes() for t in ax.texts]
    assert "no sync pulse matched a pulse frame" in texts and "no detected edge to show" in texts
    drift = next(ax for ax in fig.get_axes() if ax.get_title(loc="left").startswith("drift"))
    assert len(drift.get_lines()) == 1  # the model line alone


def test_sync_figure_without_drift_draws_no_noise_steps(tmp_path: Path) -> None:
    """No drift: the drift panel spans at least one audio sample, so float noise stays flat."""
    rc = main(["simulate", "--out", str(tmp_path), "--trials", "1", "--seconds", "2",
               "--seed", "3", "--drift-ppm", "0", "--offset-ms", "0"])  # fmt: skip
    assert rc == 0
    pos = read_pos(tmp_path / "trials" / "0001.pos")
    audio, sr = read_wav(tmp_path / "trials" / "0001.wav")
    result = synchronize(pos.frames(), audio, frame_rate_hz=pos.rate_hz, audio_rate_hz=sr)
    fig = sync_figure(result, audio[:, 1])
    drift = next(ax for ax in fig.get_axes() if ax.get_title(loc="left").startswith("drift"))
    lo, hi = drift.get_ylim()
    model_line = drift.get_lines()[0].get_ydata()
    assert np.ptp(model_line) < 1e-3  # the data really is flat
    assert hi - lo >= 1e6 / sr * 0.999
