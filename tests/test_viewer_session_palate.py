"""A session's palate in the replay view: traced from its palate trial through the
calibration of its biteplate trial, drawn with every trial in that one frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from emacap.acquisition import Session
from emacap.acquisition.protocol import Prompt, Protocol, TrialKind
from emacap.acquisition.session import AudioSettings
from emacap.acquisition.session_calibration import biteplate_channels
from emacap.acquisition.storage import read_trial_file
from emacap.calibration.palate import PalateTrace, trace_palate
from emacap.calibration.session import calibrate_session
from emacap.cli.main import main
from emacap.formats import read_recording
from emacap.formats.sidecar import read_json, write_json
from emacap.model import AudioBlock
from emacap.simulators import EmaSimulator, SimConfig
from emacap.simulators.articulation import palate_height
from emacap.viewer.qtapp import application
from emacap.viewer.replay import ReplayWindow
from emacap.viewer.session_calibration import view_calibration
from emacap.viewer.sources import open_source

REFS, BITEPLATE, TT = [10, 11, 12], [13, 14, 15], 4  # medina2022: UI LMA RMA, Ch14-16, TT


def _session(d: Path, kinds: tuple[TrialKind, ...], seconds: float = 2.0) -> Path:
    """A session as emacap record writes it: calibration trials first, then one prompt;
    the simulator wears a biteplate on the spare channels throughout."""
    config = SimConfig(seed=11, biteplate=True)
    protocol = Protocol((Prompt("0001", "the birch canoe"),), calibration=kinds)
    with Session.create(d, subject="S1", layout=config.layout, rate_hz=config.rate_hz,
                        audio=AudioSettings(config.audio_rate_hz, 2, 1, "simulator"),
                        protocol=protocol) as session:  # fmt: skip
        for i, planned in enumerate(protocol.plan()):
            cfg = config.replace(seed=config.seed + i)
            trial = session.start_trial(planned)
            first = 0
            for frames, audio, _ in EmaSimulator(cfg).trial_chunks(seconds, 1.0):
                trial.write_frames(frames)
                trial.write_audio(AudioBlock(first, audio, cfg.audio_rate_hz,
                                             adc_time=first / cfg.audio_rate_hz))  # fmt: skip
                first += len(audio)
            trial.stop()
    return d


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory) -> Path:
    return _session(tmp_path_factory.mktemp("palate") / "s",
                    (TrialKind.BITEPLATE, TrialKind.PALATE))  # fmt: skip


def _window(qtbot, path: Path, **kw) -> ReplayWindow:
    application(offscreen=True)
    win = ReplayWindow(open_source(path, reader=read_recording), **kw)
    qtbot.addWidget(win)
    return win


def _trial(d: Path, name: str):
    return read_trial_file(d / "calibration" / f"{name}.h5").to_recording()


def test_the_palate_trial_traced_through_the_biteplate_calibration_is_drawn(qtbot, calibrated):
    # the oracle: the calibration steps by hand, with the channels named
    bite, palate = _trial(calibrated, "0001"), _trial(calibrated, "0002")
    cal = calibrate_session(bite, REFS, biteplate=bite, bp_channels=BITEPLATE)
    expect = trace_palate(palate.frames, TT, REFS, cal.reference_pose, cal.occlusal.transform).contour
    win = _window(qtbot, calibrated)
    x, z = win.panel.mid.palate.getData()
    np.testing.assert_allclose(np.column_stack([x, z]), expect, atol=1e-9)
    assert len(x) > 10
    # in the occlusal frame the simulator's biteplate defines, the traced contour lies under
    # the simulated palate and reaches it where the tip touches it (alveolars, in front)
    below = palate_height(x, 0.0) - z
    assert np.all(below > -1.0) and below.min() < 3.0, below
    # every trial is drawn in that frame, the speech trial too
    assert win.session_calibration.calibration.occlusal is not None
    win.trial_list.setCurrentRow(2)
    assert "occlusal frame (head-corrected by session calibration)" in win.details.text()
    assert "palate: trial 0002 traced by TT" in win.details.text()


def test_it_is_computed_once_and_the_given_palate_wins(qtbot, calibrated, tmp_path):
    first = view_calibration(calibrated)
    assert view_calibration(calibrated) is first
    assert biteplate_channels(_trial(calibrated, "0001")) == BITEPLATE
    mine = PalateTrace(np.zeros((0, 3)), np.array([[0.0, 1.0], [10.0, 2.0]]))
    win = _window(qtbot, calibrated, palate=mine.contour)
    assert list(win.panel.mid.palate.getData()[1]) == [1.0, 2.0]
    # a palate trace the session names is read, not traced again
    mine.save(tmp_path / "palate.json")
    copy = tmp_path / "named"
    import shutil

    shutil.copytree(calibrated, copy)
    m = read_json(copy / "session.json")
    m["palate"] = str(tmp_path / "palate.json")
    write_json(copy / "session.json", m)
    assert main(["view", str(copy), "--screenshot", str(tmp_path / "v.png")]) == 0
    assert view_calibration(copy).palate.tolist() == [[0.0, 1.0], [10.0, 2.0]]


def test_without_a_biteplate_the_palate_is_drawn_in_the_head_frame_on_its_trace(qtbot, tmp_path):
    d = _session(tmp_path / "s", (TrialKind.REST, TrialKind.PALATE), seconds=2.0)
    win = _window(qtbot, d)
    assert "calibration: trial 0001 (rest), head frame" in win.details.text()
    x, z = win.panel.mid.palate.getData()
    win.trial_list.setCurrentRow(1)  # the palate trial, drawn in the same frame
    assert "head frame (device axes) (head-corrected by session calibration)" in win.details.text()
    tip = win.rec.frames.positions[:, TT]
    # the contour is the top of the tip's own path, where the window draws that path
    assert np.nanmin(tip[:, 0]) - 1 <= x.min() and x.max() <= np.nanmax(tip[:, 0]) + 1
    assert np.median(z) > np.nanmedian(tip[:, 2]) and z.max() <= np.nanmax(tip[:, 2]) + 0.5
    # a palate trial marked bad is no palate
    m = read_json(d / "session.json")
    m["trials"][1]["status"] = "bad"
    write_json(d / "session.json", m)
    win = _window(qtbot, d)
    assert len(win.panel.mid.palate.getData()[0] or []) == 0
    assert "palate: none (no palate trial yet)" in win.details.text()


def test_the_export_corrects_the_session_as_the_view_draws_it(calibrated, tmp_path) -> None:
    """One session calibration for both: the biteplate trial's occlusal frame, not the
    first speech trial's head frame; the same EMA as with that calibration named."""
    import shutil
    import warnings

    from emacap.export import ExportSettings, export_corpus

    settings = ExportSettings(train_fraction=1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a 2-s trial: notes about its edges
        export_corpus([calibrated], tmp_path / "c", settings, workers=1)
    assert read_json(tmp_path / "c" / "corpus.json")["frame"]["name"] == "occlusal"
    # the view's calibration, saved and named by the manifest of a copy: the same corpus EMA
    named = tmp_path / "named"
    shutil.copytree(calibrated, named)
    view_calibration(calibrated).calibration.save(named / "cal.json")
    m = read_json(named / "session.json")
    m["calibration"] = "cal.json"
    write_json(named / "session.json", m)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        export_corpus([named], tmp_path / "n", settings, workers=1)
    (a,) = sorted((tmp_path / "c" / "ema").glob("*.npy"))
    (b,) = sorted((tmp_path / "n" / "ema").glob("*.npy"))
    np.testing.assert_array_equal(np.load(a), np.load(b))
