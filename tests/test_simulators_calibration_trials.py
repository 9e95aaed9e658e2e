"""A simulated biteplate session shows the method: its biteplate, palate and rest trials,
the occlusal frame its biteplate trial gives, and that frame in the export, each
checked against the simulator's ground truth."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from emacap.acquisition.session_calibration import calibrate_from_trials, last_good, load_trial
from emacap.calibration.headcorr import head_correct
from emacap.calibration.palate import trace_palate
from emacap.cli.main import main
from emacap.export import export_corpus
from emacap.simulators import EmaSimulator, FaultConfig, GroundTruth, SimConfig
from emacap.simulators.articulation import palate_height, rest_position
from emacap.simulators.session_writer import write_session

#: Where emacap's occlusal frame (origin "ui") has its origin in the simulator's head
#: frame: the upper-incisor sensor dropped onto the biteplane (z = 0); the head frame's
#: own origin is the incisal edge, 2 mm in front of it. The axes are the same.
ORIGIN = rest_position("UI") * [1.0, 1.0, 0.0]
#: The calibration's error on noise-free positions, mm: a frame made from 1500 frames
#: with σ 0.15 mm noise, seen at sensors up to 110 mm away (measured: 0.040 mm at most)
FRAME_TOLERANCE_MM = 0.1


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("bp") / "s"
    write_session(d, SimConfig(seed=21, biteplate=True), 2, 4.0)
    return d


def _manifest(d: Path) -> dict:
    return json.loads((d / "session.json").read_text())


def _truth(d: Path, entry: dict) -> GroundTruth:
    folder = "calibration" if entry["kind"] != "speech" else "trials"
    return GroundTruth.load(d / folder / f"{entry['name']}.truth.npz")


def test_the_session_has_its_calibration_trials_with_the_biteplate_sensors(session) -> None:
    trials = _manifest(session)["trials"]
    assert [(t["name"], t["kind"], t["status"]) for t in trials] == [
        ("0001", "speech", "ok"), ("0002", "speech", "ok"), ("0003", "biteplate", "ok"),
        ("0004", "palate", "ok"), ("0005", "rest", "ok")]  # fmt: skip
    assert all(t["qa"]["status"] == "ok" for t in trials), [t["qa"] for t in trials]
    bite = load_trial(session, trials[2])
    roles = {c.name: c.role.value for c in bite.layout}
    assert [roles[n] for n in ("BPF", "BPL", "BPR")] == ["biteplate"] * 3
    bp = [bite.layout.names.index(n) for n in ("BPF", "BPL", "BPR")]
    assert np.isfinite(bite.frames.positions[:, bp]).all()
    # held on the occlusal plane: z = 0 in the head frame, the whole trial
    truth = _truth(session, trials[2])
    assert np.abs(truth.positions_head[:, bp, 2]).max() == 0.0
    # the biteplate and rest trials are silent and still; the palate trial silent
    for t in trials[2:]:
        audio = load_trial(session, t).audio[:, 0]
        assert np.abs(audio).max() == 0.0, t["kind"]


def test_the_occlusal_frame_of_the_biteplate_trial_is_the_true_one(session) -> None:
    manifest = _manifest(session)
    notes: list[str] = []
    cal = calibrate_from_trials(session, manifest, notes)
    assert notes == ["calibration: trial 0003 (biteplate), occlusal frame from channels "
                     "BPF, BPL, BPR"]  # fmt: skip
    assert cal.occlusal is not None and cal.biteplate == ("BPF", "BPL", "BPR")
    # every trial's noise-free device positions, through the calibration, land on the
    # true head-frame positions (shifted to the occlusal origin), whatever the head did
    for entry in manifest["trials"]:
        rec = load_trial(session, entry)
        truth = _truth(session, entry)
        exact = dataclasses.replace(rec.frames, positions=truth.positions_device().astype(np.float32))
        out = head_correct(exact, cal.channels_in(rec.layout), cal.reference_pose,
                           output_transform=cal.occlusal.transform, rotate_angles=False)  # fmt: skip
        err = np.linalg.norm(out.positions - (truth.positions_head - ORIGIN), axis=2)
        worn = np.isfinite(truth.positions_head[0, :, 0])
        assert np.isfinite(err[:, worn]).all()
        assert err[:, worn].max() < FRAME_TOLERANCE_MM, (entry["name"], err[:, worn].max())
        assert truth.summary()["head_max_rotation_deg"] > 1.0  # the head did move


def test_the_palate_trace_covers_the_palate_under_its_surface(session) -> None:
    manifest = _manifest(session)
    cal = calibrate_from_trials(session, manifest)
    rec = load_trial(session, last_good(manifest, "palate"))
    tip = rec.layout.names.index("TT")
    trace = trace_palate(rec.frames, tip, cal.channels_in(rec.layout), cal.reference_pose,
                         cal.occlusal.transform)  # fmt: skip
    x, z = (trace.contour + ORIGIN[[0, 2]]).T  # in the head frame
    length = np.hypot(np.diff(x), np.diff(z)).sum()
    assert length >= 30.0, length  # measured 55 mm
    # from the alveolar ridge (x ≈ -8) to the velum (x ≈ -60)
    assert x.max() > -10.0 and x.min() < -55.0, (x.min(), x.max())
    # the sensor's centre is 2.5 mm under the surface it touches: every contour point
    # lies under the simulated palate, within 3.5 mm of it
    below = palate_height(x) - z
    assert below.min() > 0.0 and below.max() < 3.5, below
    assert abs(np.median(below) - 2.5) < 0.5, below
    # the viewer draws the session in that calibration, with that palate
    from emacap.viewer.session_calibration import view_calibration

    view = view_calibration(session)
    assert view.notes == ("calibration: trial 0003 (biteplate), occlusal frame from channels "
                          "BPF, BPL, BPR", "palate: trial 0004 traced by TT")  # fmt: skip
    vx, vz = (view.palate + ORIGIN[[0, 2]]).T
    assert np.hypot(np.diff(vx), np.diff(vz)).sum() >= 30.0
    assert np.all(palate_height(vx) - vz > 0.0)


def test_the_export_corrects_with_that_calibration(session, tmp_path) -> None:
    export_corpus([session], tmp_path / "corpus", workers=1)
    corpus = json.loads((tmp_path / "corpus" / "corpus.json").read_text())
    assert corpus["frame"]["name"] == "occlusal"
    landmarks = corpus["landmarks"]
    entries = [json.loads(line) for line in (tmp_path / "corpus" / "manifest.jsonl").open()]
    assert [e["trial"] for e in entries] == ["0001", "0002"]  # the speech trials only
    for e in entries:
        ema = np.load(tmp_path / "corpus" / "ema" / f"{e['id']}.npy")
        truth = _truth(session, {"kind": "speech", "name": e["trial"]})
        cols = [truth.channel_names.index(n) for n in landmarks]
        # 250 Hz, 50 frames/s: frame k is EMA sample 5k (docs/corpus-format.md)
        expect = truth.positions_head[::5][: len(ema)][:, cols] - ORIGIN
        err = np.linalg.norm(ema - expect, axis=2)
        # measured: median 0.10 mm, p99 0.29 mm (sensor noise, the 20 Hz low-pass)
        assert np.median(err) < 0.2 and np.percentile(err, 99) < 0.6, (e["id"], err.max())


def test_simulate_biteplate_says_what_it_wrote(tmp_path, capsys) -> None:
    assert main(["simulate", "--out", str(tmp_path / "s"), "--seconds", "1", "--biteplate"]) == 0
    assert capsys.readouterr().out == (f"wrote 1 trial(s) of 1 s, and calibration trials "
                                       f"(biteplate, palate, rest) to {tmp_path / 's'}\n")  # fmt: skip
    device = _manifest(tmp_path / "s")["device"]
    assert device["url"] == "sim://?seed=0&biteplate=1"


# --- switching tasks in a live stream (sim://, cued at each trial's start) -------------


def test_a_task_switch_is_the_same_however_the_frames_are_pulled() -> None:
    cfg = SimConfig(seed=4, biteplate=True)
    plain = EmaSimulator(cfg).next_frames(600)
    a = EmaSimulator(cfg)
    before = a.next_frames(600)
    a.set_task("palate")
    after = a.next_frames(1500)
    b = EmaSimulator(cfg)
    pieces = [b.next_frames(100) for _ in range(6)]
    b.set_task("palate")
    pieces += [b.next_frames(300) for _ in range(5)]
    together = np.concatenate([before.positions, after.positions])
    np.testing.assert_array_equal(together, np.concatenate([p.positions for p in pieces]))
    np.testing.assert_array_equal(before.positions, plain.positions)  # the past stays
    assert list(after.seq) == list(range(600, 2100))
    # from the switch on, the tongue tip traces the palate 2.5 mm under its surface
    tt = a.truth.positions_head[600 + 250 :, a.layout.names.index("TT")].astype(np.float64)
    gap = palate_height(tt[:, 0], tt[:, 1]) - tt[:, 2]
    assert np.abs(gap - 2.5).max() < 0.05 and tt[:, 0].min() < -55.0
    # the audio's own motion stream switched at the same instant: silence follows
    audio = a.next_audio(48000 * 8).samples[:, 0]
    assert np.abs(audio[48000 * 4 :]).max() < 1e-6 and np.abs(audio[: 48000 * 2]).max() > 0.05


def test_a_task_switch_keeps_the_faults_of_the_frames_it_renders_again() -> None:
    faults = FaultConfig(dropout_rate=0.002, dropped_frame_rate=0.002)
    cfg = SimConfig(seed=6, faults=faults)
    runs = []
    for pieces in ((700, 1300), (350, 350, 650, 650)):
        sim = EmaSimulator(cfg)
        got = [sim.next_frames(n) for n in pieces[: len(pieces) // 2]]
        sim.set_task("rest")
        got += [sim.next_frames(n) for n in pieces[len(pieces) // 2 :]]
        runs.append((np.concatenate([g.positions for g in got]),
                     np.concatenate([g.seq for g in got]), sim.truth.events))  # fmt: skip
    (pos_a, seq_a, ev_a), (pos_b, seq_b, ev_b) = runs
    np.testing.assert_array_equal(pos_a, pos_b)
    np.testing.assert_array_equal(seq_a, seq_b)
    assert len(np.unique(seq_a)) == len(seq_a) == 2000 and np.all(np.diff(seq_a) > 0)
    assert [(e.kind, e.seq, e.channel) for e in ev_a] == [(e.kind, e.seq, e.channel) for e in ev_b]
    assert {e.kind for e in ev_a} == {"dropout", "dropped_frame"}


def test_record_calibrate_on_sim_biteplate_records_the_method(tmp_path, capsys) -> None:
    """``record --device sim://?biteplate=1 --calibrate``: the simulated subject does what
    each trial asks (cued as it starts), so the session calibrates itself."""
    prompts = tmp_path / "p.txt"
    prompts.write_text("the birch canoe\n")
    d = tmp_path / "rec"
    assert main(["record", "--device", "sim://?seed=5&biteplate=1", "--protocol", str(prompts),
                 "--subject", "S1", "--out", str(d), "--auto", "--calibrate"]) == 0  # fmt: skip
    manifest = _manifest(d)
    assert [t["kind"] for t in manifest["trials"]] == ["biteplate", "palate", "rest", "speech"]
    assert manifest["layout"]["channels"][13]["name"] == "BPF"
    notes: list[str] = []
    cal = calibrate_from_trials(d, manifest, notes)
    assert cal.occlusal is not None, notes
    assert notes == ["calibration: trial 0001 (biteplate), occlusal frame from channels "
                     "BPF, BPL, BPR"]  # fmt: skip
    # the occlusal axes: the biteplane's normal and the mastoids' line, as the simulator
    # placed them (the biteplate's points in the occlusal frame are its true shape)
    pts = cal.occlusal.points
    for name, key in (("BPF", "front"), ("BPL", "left"), ("BPR", "right")):
        np.testing.assert_allclose(pts[key], rest_position(name) - ORIGIN, atol=0.1)
    # the palate trial traced the palate, the speech trial speaks
    rec = load_trial(d, last_good(manifest, "palate"))
    tip = rec.layout.names.index("TT")
    trace = trace_palate(rec.frames, tip, cal.channels_in(rec.layout), cal.reference_pose,
                         cal.occlusal.transform)  # fmt: skip
    x, z = (trace.contour + ORIGIN[[0, 2]]).T
    assert np.hypot(np.diff(x), np.diff(z)).sum() >= 30.0 and x.min() < -50.0
    speech = load_trial(d, last_good(manifest, "speech"))
    assert np.abs(speech.audio[:, 0]).max() > 0.05


def test_unknown_sim_options_are_refused_naming_them(tmp_path, capsys) -> None:
    from emacap.devices import open_device
    from emacap.errors import UsageError

    with pytest.raises(UsageError, match=r"^sim://\?bitplate=1: unknown option 'bitplate' "):
        open_device("sim://?bitplate=1")
    prompts = tmp_path / "p.txt"
    prompts.write_text("x\n")
    assert main(["record", "--device", "sim://?seed=1&bite=1", "--protocol", str(prompts),
                 "--subject", "S1", "--out", str(tmp_path / "r"), "--auto"]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unknown option 'bite'" in err, err
    with open_device("sim://?biteplate=1") as dev:
        assert dev.info.sensor_names[13:] == ["BPF", "BPL", "BPR"]
        assert dev.info.sensor_roles[13:] == ["biteplate"] * 3
