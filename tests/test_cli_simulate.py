"""``emacap simulate``: sessions as ``emacap record`` writes them, truth files, options, errors."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from importlib import resources

import jsonschema
import numpy as np
import pytest

from emacap.acquisition.storage import read_trial_file, sha256_file
from emacap.cli.main import main
from emacap.formats import read_recording
from emacap.formats.pos import read_pos
from emacap.formats.trial import list_trials, read_trial
from emacap.simulators import GroundTruth
from emacap.sync.pulses import detect_edges

SCHEMA = json.loads(
    (resources.files("emacap") / "acquisition" / "session.schema.json").read_text("utf-8")
)


def test_writes_a_session(tmp_path, capsys) -> None:
    out = tmp_path / "sess"
    rc = main(
        ["simulate", "--out", str(out), "--trials", "2", "--seconds", "1.5", "--seed", "4",
         "--rate", "200", "--drift-ppm", "120", "--offset-ms", "12.5", "--json",
         "--subject", "P 01"]
    )  # fmt: skip
    assert rc == 0
    manifest = json.loads(capsys.readouterr().out)
    assert json.loads((out / "session.json").read_text()) == manifest
    jsonschema.validate(manifest, SCHEMA)  # the format emacap record writes
    assert (manifest["subject"], manifest["subject_id"], manifest["rate_hz"]) == ("P 01", "P_01", 200)
    assert [(t["name"], t["kind"], t["status"]) for t in manifest["trials"]] == [
        ("0001", "speech", "ok"), ("0002", "speech", "ok")]
    assert all(t["prompt"]["text"] for t in manifest["trials"])
    device = manifest["device"]
    assert device["url"] == "sim://?seed=4" and device["simulator"]["clock_drift_ppm"] == 120.0
    assert manifest["layout"]["name"] == "medina2022"
    assert [p.name for p in list_trials(out)] == ["0001.pos", "0002.pos"]
    # Every file is listed with its checksum; the sync was fitted on the pulses.
    for t in manifest["trials"]:
        assert sorted(f["path"] for f in t["files"]) == [
            f"trials/{t['name']}.{x}" for x in ("h5", "pos", "wav")]
        assert all(sha256_file(out / f["path"]) == f["sha256"] for f in t["files"])
        assert t["sync"]["quality"]["method"] == "pulses"
        assert t["sync"]["quality"]["drift_ppm"] == pytest.approx(120, abs=1)
    seeds = [read_trial_file(out / "trials" / f"{n}.h5").info.provenance.steps[0].params["seed"]
             for n in ("0001", "0002")]
    assert seeds == [4, 5]

    pos = read_pos(out / "trials" / "0001.pos")
    assert (pos.header.version, pos.rate_hz, pos.n_samples) == ("V003", 200.0, 300)
    assert pos.header.fields["ChannelNames"].split(",")[:3] == ["TD", "TB", "BR"]
    rec = read_recording(out / "0001")  # a trial named by its stem in the session folder
    assert rec.source == str(out / "trials" / "0001.pos")
    assert rec.layout.names[10:13] == ["UI", "LMA", "RMA"]
    assert rec.audio is not None and rec.audio.shape == (72000, 2) and rec.audio_rate_hz == 48000
    truth = GroundTruth.load(out / "trials" / "0001.truth.npz")
    assert len(truth) == 300
    expected = (0.0125 + np.arange(300) / 200 * (1 + 120e-6)) * 48000
    assert np.allclose(truth.audio_position, expected, atol=1e-6)
    # The files hold what the truth says, up to noise (and 16-bit audio).
    err = np.asarray(rec.frames.positions) - truth.positions_device()
    worn = rec.layout.articulators + rec.layout.references
    assert np.nanstd(err[:, worn]) == pytest.approx(0.15, rel=0.1)
    edges = detect_edges(rec.audio[:, 1], 48000.0).positions
    assert np.abs(edges - truth.audio_position[[0, 200]]).max() < 0.01


def test_dropped_frames_become_nan_rows(tmp_path, capsys) -> None:
    out = tmp_path / "s"
    rc = main(["simulate", "--out", str(out), "--seconds", "2", "--drop-frames", "0.05",
               "--loose", "LMA:0.5:3", "--clock-jump", "1:2"])  # fmt: skip
    assert rc == 0
    assert "wrote 1 trial(s)" in capsys.readouterr().out
    truth = GroundTruth.load(out / "trials" / "0001.truth.npz")
    frames = read_pos(out / "trials" / "0001.pos").frames()
    assert len(frames) == truth.seq[-1] + 1
    lost = np.setdiff1d(np.arange(len(frames)), truth.seq)
    assert len(lost) > 0 and np.isnan(np.asarray(frames.positions)[lost]).all()
    kinds = {e.kind for e in truth.events}
    assert {"dropped_frame", "loose_sensor", "clock_jump"} <= kinds


def test_progress_bar_on_a_terminal(tmp_path, capsys, monkeypatch) -> None:
    import sys

    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    assert main(["simulate", "--out", str(tmp_path), "--trials", "2", "--seconds", "0.5"]) == 0
    err = capsys.readouterr().err
    assert "simulating" in err and "/1.0" in err  # 2 trials x 0.5 s, counted in seconds


def test_refuses_to_overwrite(tmp_path, capsys) -> None:
    args = ["simulate", "--out", str(tmp_path), "--seconds", "0.5"]
    assert main(args) == 0
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "--force" in err and "Traceback" not in err
    assert main([*args, "--force"]) == 0


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--rate", "2000"], "--rate"),
        (["--loose", "LMA:x:3"], "--loose"),
        (["--loose", "XX:1:3"], "--loose"),
        (["--clock-jump", "1"], "--clock-jump"),
        (["--drop-frames", "2"], "--drop-frames"),
        (["--trials", "0"], "--trials"),
        (["--seconds", "-1"], "--seconds"),
        (["--seconds", "inf"], "--seconds"),
        (["--layout", "no-such-layout"], "no-such-layout"),
    ],
)
def test_bad_options_are_one_line_errors(tmp_path, capsys, argv, message) -> None:
    rc = main(["simulate", "--out", str(tmp_path / "o"), *argv])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("emacap simulate: error:") and message in err
    assert len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()  # nothing written before the options are checked


def test_fault_after_the_end_is_a_warning(tmp_path, capsys) -> None:
    rc = main(["simulate", "--out", str(tmp_path / "o"), "--seconds", "1", "--loose", "TT:5:3",
               "--clock-jump", "0.5:2"])  # fmt: skip
    assert rc == 0
    err = capsys.readouterr().err
    assert err == (
        "emacap simulate: warning: --loose at 5 s is after the end of each 1 s trial: "
        "it will not happen\n"
    )


def test_layout_the_simulator_cannot_place(tmp_path, capsys) -> None:
    layout = tmp_path / "l.json"
    layout.write_text('{"name": "x", "channels": [{"name": "UI"}, {"name": "Nose2"}]}')
    assert main(["simulate", "--out", str(tmp_path / "o"), "--layout", str(layout)]) == 2
    err = capsys.readouterr().err
    assert "--layout" in err and "'Nose2'" in err


def test_out_must_be_a_folder(tmp_path, capsys) -> None:
    (tmp_path / "f").write_text("")
    assert main(["simulate", "--out", str(tmp_path / "f"), "--seconds", "0.2"]) == 2
    assert capsys.readouterr().err == (
        f"emacap simulate: error: --out: {tmp_path / 'f'} is a file, not a session folder\n"
    )


def test_out_is_required(capsys) -> None:
    assert main(["simulate"]) == 2
    assert "--out" in capsys.readouterr().err


def test_serve_runs_the_servers_module(capsys) -> None:
    rc = main(["simulate", "--serve", "tcp://127.0.0.1:0", "--seconds", "0.3", "--seed", "1"])
    assert rc == 0
    assert "serving EMA1 (16 channels, 250 Hz)" in capsys.readouterr().out


def _serve(*extra: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "emacap", "simulate", "--serve",
                             "tcp://127.0.0.1:0", *extra], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    return proc


def test_serve_stops_by_itself_after_its_default_seconds() -> None:
    """The help says 10 s: serving without --seconds ends by itself (it ran forever)."""
    proc = _serve()
    try:
        assert "serving EMA1" in proc.stdout.readline()
        _, err = proc.communicate(timeout=120)  # 10 s of serving, on a loaded machine
    finally:
        proc.kill()
    assert proc.returncode == 0 and "served" in err and "Traceback" not in err


def test_serve_seconds_0_serves_until_stopped() -> None:
    from emacap.devices import open_device

    proc = _serve("--seconds", "0", "--seed", "2")
    try:
        line = proc.stdout.readline()
        assert "serving EMA1" in line, line
        url = line.split(" on ")[-1].strip()
        got = 0
        with open_device(url) as dev:  # 3 s of frames, in real time
            while got < 750:
                block = dev.read(timeout=30)
                assert block is not None, "no frames"
                got += len(block)
        assert proc.poll() is None  # still serving
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0 and "over 1 connection(s)" in err, err


def test_serve_seconds_must_be_a_duration(capsys) -> None:
    assert main(["simulate", "--serve", "tcp://127.0.0.1:0", "--seconds", "-1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--seconds: -1 is not a duration (0: serve until" in err


@pytest.mark.parametrize("seconds", ["1e9", "3600.5"])
def test_a_trial_longer_than_the_limit_is_refused(tmp_path, capsys, seconds) -> None:
    from emacap.cli.simulate import MAX_SECONDS

    rc = main(["simulate", "--out", str(tmp_path / "o"), "--seconds", seconds])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1
    assert "--seconds" in err and f"{MAX_SECONDS:g} s" in err
    assert not (tmp_path / "o").exists()


def test_help_names_the_limit(capsys) -> None:
    from emacap.cli.simulate import MAX_SECONDS

    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    assert f"at most {MAX_SECONDS:g}" in " ".join(capsys.readouterr().out.split())


def test_a_trial_streams_to_disk_chunk_by_chunk(tmp_path, capsys, monkeypatch) -> None:
    """Frames and audio reach the trial file as they are simulated, not all at the end."""
    import contextlib

    from emacap.cli import common
    from emacap.simulators import engine

    monkeypatch.setattr(engine, "PROGRESS_CHUNK_S", 0.5)
    out = tmp_path / "s"
    h5 = out / "trials" / "0001.h5"
    seen: list[tuple[float, int, int]] = []

    @contextlib.contextmanager
    def watch(total, desc="", unit="", enabled=True):
        def advance(s):
            data = read_trial_file(h5)  # what a reader (or recovery) finds on disk now
            seen.append((s, len(data.frames), len(data.audio)))
        yield advance

    monkeypatch.setattr(common, "progress_amount", watch)
    assert main(["simulate", "--out", str(out), "--seconds", "2", "--drop-frames", "0.1"]) == 0
    assert [s for s, _, _ in seen] == [0.5] * 4
    # chunk i is in the trial file when it is announced (a hole at a chunk's end is
    # filled when the next delivered frame comes)
    final = read_trial_file(h5)
    for i, (_, frames_on_disk, samples_on_disk) in enumerate(seen):
        assert frames_on_disk >= len(final.frames) * (i + 1) / 4 - 10
        assert samples_on_disk == len(final.audio) * (i + 1) / 4
    truth = GroundTruth.load(out / "trials" / "0001.truth.npz")
    frames = read_pos(out / "trials" / "0001.pos").frames()
    assert len(frames) == truth.seq[-1] + 1  # sample index = seq across chunk borders
    lost = np.setdiff1d(np.arange(len(frames)), truth.seq)
    assert len(lost) > 0 and np.isnan(np.asarray(frames.positions)[lost]).all()


def test_serve_with_out_is_refused_in_one_line(tmp_path, capsys) -> None:
    rc = main(["simulate", "--serve", "tcp://127.0.0.1:0", "--out", str(tmp_path / "o"),
               "--seconds", "0.2"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1
    assert "--out" in err and "--serve writes no files" in err and "emacap capture" in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("present", ["session.json", "journal.jsonl", "layout.toml", "0007.pos",
                                     "0003.truth.npz", "trials/0002.h5", "calibration/0001.pos"])
def test_a_folder_holding_a_session_is_refused_without_force(tmp_path, capsys, present) -> None:
    (tmp_path / present).parent.mkdir(exist_ok=True)
    (tmp_path / present).write_text("{}")
    rc = main(["simulate", "--out", str(tmp_path), "--seconds", "0.2"])
    err = capsys.readouterr().err
    assert rc == 2 and present in err and "--force" in err
    assert sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*") if p.is_file()) == [
        present]


def test_force_replaces_the_whole_old_session(tmp_path, capsys) -> None:
    assert main(["simulate", "--out", str(tmp_path), "--trials", "3", "--seconds", "0.2"]) == 0
    (tmp_path / "notes.txt").write_text("mine")
    (tmp_path / "trials" / "0003.TextGrid").write_text("someone's labels")
    (tmp_path / "0009.pos").write_bytes((tmp_path / "trials" / "0002.pos").read_bytes())  # old flat
    assert main(["simulate", "--out", str(tmp_path), "--trials", "1", "--seconds", "0.3",
                 "--force"]) == 0
    assert [p.name for p in list_trials(tmp_path)] == ["0001.pos"]
    assert sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*") if p.is_file()) == [
        ".lock", "journal.jsonl", "notes.txt", "session.json", "trials/0001.h5", "trials/0001.pos",
        "trials/0001.truth.npz", "trials/0001.wav", "trials/0003.TextGrid"]
    manifest = json.loads((tmp_path / "session.json").read_text())
    assert [t["name"] for t in manifest["trials"]] == ["0001"]
    events = [json.loads(line)["event"] for line in (tmp_path / "journal.jsonl").read_text().splitlines()]
    assert events.count("session_created") == 1  # the old journal went with its session
    assert read_pos(tmp_path / "trials" / "0001.pos").n_samples == 75


def test_force_does_not_remove_a_session_a_recorder_holds(tmp_path, capsys) -> None:
    from emacap.acquisition.lock import SessionLock

    assert main(["simulate", "--out", str(tmp_path), "--trials", "2", "--seconds", "0.2"]) == 0
    before = sorted(p.name for p in (tmp_path / "trials").iterdir())
    lock = SessionLock(tmp_path)  # a recorder working on it
    try:
        rc = main(["simulate", "--out", str(tmp_path), "--seconds", "0.2", "--force"])
    finally:
        lock.release()
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "in use by another recorder" in err
    assert sorted(p.name for p in (tmp_path / "trials").iterdir()) == before
    assert len(json.loads((tmp_path / "session.json").read_text())["trials"]) == 2


def test_an_empty_or_unrelated_folder_is_fine(tmp_path, capsys) -> None:
    (tmp_path / "README").write_text("x")
    assert main(["simulate", "--out", str(tmp_path), "--seconds", "0.2"]) == 0
    assert (tmp_path / "README").read_text() == "x"


def test_a_simulated_trial_says_what_it_is(tmp_path, capsys) -> None:
    from emacap.simulators import SimConfig
    from emacap.simulators.engine import simulated_layout

    assert main(["simulate", "--out", str(tmp_path), "--seconds", "0.2", "--seed", "5",
                 "--biteplate"]) == 0
    rec = read_trial(tmp_path / "trials" / "0001.pos")
    assert rec.info.frame.value == "device" and rec.info.sync_channel == 1
    assert "simulator" in rec.info.provenance.sources
    assert [s.name for s in rec.info.provenance.steps] == ["simulate", "record"]
    assert rec.info.text  # its prompt
    config = SimConfig.from_dict(rec.info.provenance.steps[0].params)
    assert config.seed == 5 and config.biteplate and config.task == "speech"
    # the layout as worn: the spare channels carry the biteplate's sensors, by name and role
    worn = simulated_layout(config)
    assert rec.layout.names == worn.names and rec.layout.names[13:] == ["BPF", "BPL", "BPR"]
    assert [c.role for c in rec.layout.channels] == [c.role for c in worn.channels]
    assert {c.role.value for c in rec.layout.channels[13:]} == {"biteplate"}
