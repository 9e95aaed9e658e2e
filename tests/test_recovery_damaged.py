"""``emacap recover`` on trial files damaged beyond a crash: cut short (a power cut),
or holding zero-filled and implausible frames. Real HDF5 files, real subprocess runs."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from emacap.acquisition import Session, read_trial_file
from emacap.cli.simulate import write_session
from emacap.model import AudioBlock
from emacap.simulators import EmaSimulator
from emacap.simulators.config import SimConfig
from emacap.simulators.engine import trial_info

ROOT = Path(__file__).parent.parent
#: A failure bound for one recover run, not a timing assert (the old code hung > 10 min).
DEADLINE_S = 60


def _unfinished_session(d: Path, seconds: float, *, close_file: bool = False) -> Path:
    """A simulated session (one finished trial) whose trial 0002 was still recording
    (``seconds`` of frames and audio flushed) when its recorder died: no stop, no close.
    ``close_file``: its writer closed the file first (state still ``recording``)."""
    cfg = SimConfig()
    write_session(d, cfg, 1, 0.5)
    s = Session.open(d)
    t = s.start_trial("cut trial", info=trial_info(cfg), flush_interval_s=1e-9)
    first = 0
    for frames, audio, _ in EmaSimulator(cfg).trial_chunks(seconds, 0.25):
        t.write_frames(frames)
        t.write_audio(AudioBlock(first, audio, cfg.audio_rate_hz))
        first += len(audio)
    t.writer.flush()
    if close_file:
        t.writer.close()
    s.journal.close()
    s._lock.release()
    return d / "trials" / "0002.h5"


@pytest.fixture(scope="module")
def cut_session(tmp_path_factory) -> Path:
    """A session whose trial 0002 was still recording (SWMR, never closed) when it died."""
    d = tmp_path_factory.mktemp("cut") / "s"
    _unfinished_session(d, 2.0)
    return d


def _recover(d: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "emacap", "recover", str(d)], cwd=ROOT,
                          capture_output=True, text=True, timeout=DEADLINE_S)  # fmt: skip


def _fields(path: Path) -> dict[str, np.ndarray]:
    with h5py.File(path, "r", swmr=True, libver="latest") as f:
        return {k: f["ema"][k][:] for k in ("seq", "positions", "host_time_ns", "device_time_ns")}


@pytest.mark.parametrize("fraction", [0.001, 0.1, 0.3, 0.6, 0.9])
def test_recover_of_a_truncated_trial_finishes_and_keeps_only_frames_that_were_on_disk(
    cut_session, tmp_path, fraction
):
    d = tmp_path / "s"
    shutil.copytree(cut_session, d)
    h5 = d / "trials" / "0002.h5"
    whole = _fields(h5)
    os.truncate(h5, int(h5.stat().st_size * fraction))
    cut_bytes = h5.read_bytes()

    r = _recover(d)  # TimeoutExpired (a failure) if HDF5 hangs

    assert r.returncode in (0, 1), r.stderr
    out = r.stdout.strip().splitlines()
    assert len(out) == 1 and out[0].startswith("trial 0002: "), r.stdout + r.stderr
    t = json.loads((d / "session.json").read_text("utf-8"))["trials"][1]
    if r.returncode == 1:  # nothing readable: said so, the trial is not called recovered
        assert "nothing recovered" in out[0] and t["status"] == "interrupted"
        assert h5.read_bytes() == cut_bytes  # the damaged file is left as it was
        return
    assert t["status"] == "recovered" and "truncated" in " ".join(t["notes"])
    kept = d / "trials" / "0002.h5.damaged"
    assert kept.read_bytes() == cut_bytes and "0002.h5.damaged" in out[0]
    got = read_trial_file(h5)
    seq = got.frames.seq
    assert np.all(np.diff(seq) == 1)  # gap-filled again
    # Every frame recovered is the frame the recorder wrote with that seq: none of
    # HDF5's zeros for data past the cut (seq 0, 0 mm) passes as a recovered frame.
    real = ~np.isnan(got.frames.positions).all(axis=(1, 2))
    at = np.searchsorted(whole["seq"], seq[real])
    assert np.array_equal(whole["seq"][at], seq[real])
    np.testing.assert_array_equal(got.frames.positions[real], whole["positions"][at])
    np.testing.assert_array_equal(got.frames.device_time_ns[real], whole["device_time_ns"][at])
    assert real.sum() > 0 and not (got.frames.positions[real] == 0).all(axis=(1, 2)).any()
    assert t["counts"]["frames"] == len(seq)


def test_recover_drops_zero_filled_and_implausible_frames_and_says_how_many(tmp_path):
    d = tmp_path / "s"
    h5 = _unfinished_session(d, 1.0, close_file=True)
    with h5py.File(h5, "r+", libver="latest") as f:  # what a bad disk leaves
        for name in f["ema"]:
            if name != "gaps":
                f["ema"][name][200:230] = 0  # 30 zero-filled frames
        f["ema"]["positions"][100:105, 3, 1] = 1e7  # 5 frames no articulograph gives
        f["ema"]["seq"][120] = 5  # a seq that goes back
    r = _recover(d)
    assert r.returncode == 0, r.stderr
    line = r.stdout.strip()
    assert "dropped 36 frames (30 zero-filled, 5 implausible, 1 seq not rising)" in line
    rec = json.loads((d / "session.json").read_text("utf-8"))["trials"][1]
    assert rec["status"] == "recovered"
    assert any("dropped 36 frames" in n for n in rec["notes"])
    got = read_trial_file(h5)
    bad = np.r_[100:105, 120, 200:230]
    assert np.isnan(got.frames.positions[bad - got.frames.seq[0]]).all()  # holes, not data
    assert rec["counts"]["filled_frames"] == 36 and got.frames.seq[0] == 0


def test_recover_kills_a_reader_that_does_not_return_and_releases_the_session(
    tmp_path, monkeypatch
):
    """The deadline: a child that never returns is killed and the trial reported."""
    from emacap.acquisition import recovery

    d = tmp_path / "s"
    _unfinished_session(d, 0.5)
    hang = tmp_path / "hang.py"
    hang.write_text("import threading\nthreading.Event().wait()\n")
    real_run = subprocess.run

    def run(cmd, **kw):  # the child: a reader stuck inside HDF5
        return real_run([sys.executable, str(hang)], **kw)

    monkeypatch.setattr(recovery.subprocess, "run", run)
    (got,) = recovery.recover_session(d, timeout_s=1.0)
    assert got.error and "did not finish reading it within 1 s" in got.error
    with Session.open(d) as again:  # the lock was released
        assert again.trials[1].status == "interrupted"


def test_a_trial_killed_before_its_first_frames_reached_the_disk_is_interrupted(tmp_path):
    # the soak's hour: the recovery of such a trial failed inside HDF5's salvage
    # ("ValueError: cannot reshape array of size 0") and said nothing useful
    d = tmp_path / "s"
    cfg = SimConfig()
    write_session(d, cfg, 1, 0.5)
    s = Session.open(d)
    s.start_trial("cut before any frame", info=trial_info(cfg), flush_interval_s=1e-9)
    s.journal.close()
    s._lock.release()
    r = _recover(d)
    assert r.returncode == 1 and "Traceback" not in r.stderr + r.stdout, r
    out = (r.stdout + r.stderr).strip().splitlines()
    assert any("trial 0002: nothing recovered" in line and "no frame of it reached the disk"
               in line for line in out), out  # fmt: skip
    trials = json.loads((d / "session.json").read_text())["trials"]
    assert trials[1]["status"] == "interrupted" and trials[0]["status"] == "ok"
