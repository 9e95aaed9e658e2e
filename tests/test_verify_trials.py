"""A session's trial files checked against session.json: ``info``, ``qa`` and ``view``
name a deleted, truncated or replaced file (exit 1) and never skip its trial.
Real sessions (``write_session``), real files, ``emacap`` in a subprocess."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from emacap.acquisition.verify import verify_trial
from emacap.cli.simulate import write_session
from emacap.simulators.config import SimConfig

ROOT = Path(__file__).parent.parent


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("verify") / "s"
    write_session(d, SimConfig(), 2, 0.5)
    return d


def _emacap(*argv: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "QT_QPA_PLATFORM": "offscreen"}
    return subprocess.run([sys.executable, "-m", "emacap", *argv], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)  # fmt: skip


def _delete(p: Path) -> None:
    p.unlink()


def _truncate(p: Path) -> None:
    os.truncate(p, p.stat().st_size // 3)


def _random(p: Path) -> None:  # same size, other bytes: only the sha256 sees it
    p.write_bytes(os.urandom(p.stat().st_size))


DAMAGE = {"deleted": (_delete, "missing"), "truncated": (_truncate, "damaged"),
          "random": (_random, "damaged")}  # fmt: skip


@pytest.mark.parametrize("suffix", [".h5", ".pos"])
@pytest.mark.parametrize("how", sorted(DAMAGE))
def test_info_and_qa_name_a_damaged_trial_file_and_exit_1(session, tmp_path, how, suffix):
    d = tmp_path / "s"
    shutil.copytree(session, d)
    damage, status = DAMAGE[how]
    damage(d / "trials" / f"0001{suffix}")
    name = f"trials/0001{suffix}"

    cheap = how != "random"  # a size check sees deletion and truncation
    info = _emacap("info", str(d))
    assert info.returncode == (1 if cheap else 0), info.stderr
    full = _emacap("info", "--verify", "--json", str(d))
    assert full.returncode == 1 and full.stderr.count("\n") == 1
    t1, t2 = json.loads(full.stdout)["trials"]
    assert t1["files"]["status"] == status and t2["files"]["status"] == "ok"
    assert [q["path"] for q in t1["files"]["problems"]] == [name]
    text = _emacap("info", "--verify", str(d))
    assert f"trial 0001: {status}: {name}: " in text.stdout
    assert text.stdout.splitlines()[2].split()[2] == status  # the status column

    qa = _emacap("qa", str(d))
    assert qa.returncode == 1
    assert f"trial 0001: {status}: {name}" in qa.stderr  # reported, not skipped
    assert qa.stdout.count("QA ") == 1 and "0002.pos" in qa.stdout
    assert "Traceback" not in qa.stderr + info.stderr + full.stderr


def test_info_and_qa_of_an_intact_session_pass_and_verify_checks_every_file(session):
    assert _emacap("info", "--verify", str(session)).returncode == 0
    qa = _emacap("qa", str(session))
    assert qa.returncode == 0 and qa.stdout.count("QA ") == 2
    m = json.loads((session / "session.json").read_text("utf-8"))
    for t in m["trials"]:
        check = verify_trial(session, t, full=True)
        assert check.status == "ok" and check.full and len(t["files"]) == 3


def test_qa_reports_a_trial_still_recording_instead_of_skipping_it(session, tmp_path):
    d = tmp_path / "s"
    shutil.copytree(session, d)
    m = json.loads((d / "session.json").read_text("utf-8"))
    m["trials"][1].update(status="recording", files=[])
    (d / "trials" / "0002.pos").unlink()
    (d / "session.json").write_text(json.dumps(m), "utf-8")
    qa = _emacap("qa", str(d))
    assert qa.returncode == 1 and "trial 0002: not finished" in qa.stderr
    assert "emacap recover" in qa.stderr and qa.stdout.count("QA ") == 1


def test_a_manifest_path_outside_the_session_is_not_followed(session, tmp_path):
    m = json.loads((session / "session.json").read_text("utf-8"))
    t = dict(m["trials"][0], files=[{"path": "../../etc/passwd", "bytes": 1, "sha256": "0"}])
    check = verify_trial(session, t, full=True)
    assert check.status == "missing" and "inside the session" in check.to_text()


@pytest.mark.parametrize("where", ["session", "file"])
def test_view_of_a_truncated_h5_is_one_line_not_an_internal_error(session, tmp_path, where):
    d = tmp_path / "s"
    shutil.copytree(session, d)
    h5 = d / "trials" / "0001.h5"
    _truncate(h5)
    r = _emacap("view", str(d if where == "session" else h5), "--screenshot",
                str(tmp_path / "v.png"))  # fmt: skip
    assert r.returncode == 1, r.stderr
    err = [ln for ln in r.stderr.splitlines() if "error" in ln]
    assert len(err) == 1 and "0001.h5" in err[0]
    assert ("damaged: trials/0001.h5" if where == "session" else "truncated: ") in err[0]
