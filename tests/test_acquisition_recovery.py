"""Faults with real processes: SIGKILL of a recorder mid-trial, then ``emacap recover``;
a second recorder on a held session."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np

from emacap.acquisition import Session, read_trial_file
from emacap.acquisition.storage import sha256_file
from emacap.cli.main import main
from emacap.model import SensorLayout

TESTS = Path(__file__).parent

# A recorder at real pace: 20 ms blocks (5 frames, 2 x 480 audio samples), each
# block's last stored frame printed once its write returned.
RECORDER = f"""
import sys, time
sys.path.insert(0, {str(TESTS)!r})
from synthetic import make_trial
from emacap.acquisition import Session
from emacap.model import SensorLayout
tr = make_trial(4.0, host_jitter_s=0.0005, sync_flags=True)
s = Session.create(sys.argv[1], subject="S01", layout=SensorLayout.generic(2))
def feed(t, n_blocks):
    for k in range(n_blocks):
        t.write_frames(tr.frames[5 * k : 5 * k + 5])
        t.write_audio(tr.blocks[2 * k])
        t.write_audio(tr.blocks[2 * k + 1])
        print(5 * k + 5, flush=True)
        time.sleep(0.02)
t = s.start_trial("the first trial")
feed(t, 25)
t.stop()
print("finished", flush=True)
t = s.start_trial("the second trial")
feed(t, 190)
"""


def test_sigkill_mid_trial_keeps_finished_trials_and_recover_saves_all_but_half_a_second(
    tmp_path, capsys
):
    d = tmp_path / "session"
    kill_after = int(np.random.default_rng().integers(200, 450))  # frames into trial 2
    proc = subprocess.Popen([sys.executable, "-c", RECORDER, str(d)], stdout=subprocess.PIPE,
                            text=True, cwd=TESTS.parent)  # fmt: skip
    assert proc.stdout is not None
    second = False
    for line in proc.stdout:
        if line.strip() == "finished":
            second = True
        elif second and int(line) >= kill_after:
            break
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)
    last = int(([kill_after] + [int(x) for x in proc.stdout.read().split()])[-1])
    manifest = json.loads((d / "session.json").read_text("utf-8"))
    first, cut = manifest["trials"]
    assert first["status"] == "ok" and cut["status"] == "recording"
    sums = {f["path"]: f["sha256"] for f in first["files"]}
    assert sorted(sums) == ["trials/0001.h5", "trials/0001.pos", "trials/0001.wav"]
    assert all(sha256_file(d / p) == h for p, h in sums.items())

    assert main(["recover", str(d)]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and out[0].startswith("trial 0002: recovered ")
    manifest = json.loads((d / "session.json").read_text("utf-8"))
    first2, rec = manifest["trials"]
    assert first2 == first  # untouched
    assert all(sha256_file(d / p) == h for p, h in sums.items())
    assert rec["status"] == "recovered"
    assert last - 0.5 * 250 <= rec["counts"]["frames"] <= last + 5
    assert rec["counts"]["audio_duration_s"] >= last / 250 - 0.5
    for f in rec["files"]:
        assert sha256_file(d / f["path"]) == f["sha256"]
    data = read_trial_file(d / "trials" / "0002.h5")
    assert data.state == "recovered" and len(data.frames) == rec["counts"]["frames"]
    assert rec["sync"] is not None and json.loads(json.dumps(data.synchronize().to_dict())) == rec["sync"]
    assert main(["recover", str(d)]) == 0  # nothing left to do
    assert "no trial needed recovering" in capsys.readouterr().out


def test_a_second_recorder_is_refused_by_the_lock(tmp_path):
    d = tmp_path / "s"
    with Session.create(d, subject="S01", layout=SensorLayout.generic(2)):
        r = subprocess.run([sys.executable, "-m", "emacap", "recover", str(d)],
                           capture_output=True, text=True, cwd=TESTS.parent)  # fmt: skip
        assert r.returncode == 1
        err = r.stderr.strip().splitlines()
        assert len(err) == 1 and "in use by another recorder (pid" in err[0]
        assert f"pid {os.getpid()}" in err[0]
    r = subprocess.run([sys.executable, "-m", "emacap", "recover", str(d)],
                       capture_output=True, text=True, cwd=TESTS.parent)  # fmt: skip
    assert r.returncode == 0, r.stderr


def test_recover_reports_a_trial_whose_file_is_gone_and_json(tmp_path, capsys):
    d = tmp_path / "s"
    s = Session.create(d, subject="S01", layout=SensorLayout.generic(2))
    s.start_trial("cut before its file was written")
    s.journal.close()
    s._lock.release()  # as a killed process would: no stop, no close
    (d / "trials" / "0001.h5").unlink()
    assert main(["recover", "--json", str(d)]) == 1
    (got,) = json.loads(capsys.readouterr().out)
    assert got["trial"] == 1 and got["frames"] == 0 and "not a readable HDF5 trial file" in got["error"]
    t = json.loads((d / "session.json").read_text("utf-8"))["trials"][0]
    assert t["status"] == "interrupted" and "0001.h5" in t["error"]
