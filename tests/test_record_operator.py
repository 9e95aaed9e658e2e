"""Operator mistakes around ``emacap record``, with real processes: a second recorder on
a held session, a foreign or another subject's folder, signals, a SIGKILL and resume,
escape codes in prompts, CSV prompts with commas."""

from __future__ import annotations

import fcntl
import json
import os
import pty
import select
import shutil
import signal
import struct
import subprocess
import sys
import termios
import time
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from emacap.acquisition.protocol import parse_prompts
from emacap.cli.main import main
from emacap.errors import FormatError

ROOT = Path(__file__).parent.parent
EMACAP = [sys.executable, "-m", "emacap"]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def _manifest(d: Path) -> dict:
    return json.loads((d / "session.json").read_text())


def _until(what, timeout: float = 30.0, proc: subprocess.Popen | None = None):
    """Poll ``what()`` until it is true, up to a deadline (no fixed sleeps)."""
    deadline = time.monotonic() + timeout
    while True:
        got = what()
        if got:
            return got
        if proc is not None and proc.poll() is not None:
            err = proc.stderr.read() if proc.stderr is not None else ""
            raise AssertionError(f"the recorder exited early ({proc.returncode}): {err!s:.2000}")
        assert time.monotonic() < deadline, "deadline passed"
        time.sleep(0.05)


def _journal(d: Path) -> list[dict]:
    try:
        return [json.loads(x) for x in (d / "journal.jsonl").read_text().splitlines() if x.strip()]
    except FileNotFoundError:
        return []


def _started(d: Path, trial: int) -> bool:
    return any(e.get("event") == "trial_started" and e.get("trial") == trial for e in _journal(d))


class Pty:
    """A command on a real pseudo-terminal of ``cols`` columns: keys in, screen out."""

    def __init__(self, argv: list[str], cwd: Path, cols: int = 200) -> None:
        self.master, slave = pty.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, cols, 0, 0))
        self.proc = subprocess.Popen(argv, stdin=slave, stdout=slave, stderr=slave, cwd=cwd,
                                     env=ENV, start_new_session=True)  # fmt: skip
        os.close(slave)
        self.raw = b""

    @property
    def screen(self) -> str:
        return self.raw.decode(errors="replace")

    def expect(self, text: str, timeout: float = 30.0, since: int = 0) -> None:
        """Wait for ``text`` on the screen (after byte ``since`` of it)."""
        deadline = time.monotonic() + timeout
        while text not in self.raw[since:].decode(errors="replace"):
            left = deadline - time.monotonic()
            assert left > 0, f"{text!r} not on the screen:\n{self.screen[-2000:]}"
            ready, _, _ = select.select([self.master], [], [], left)
            if ready:
                try:
                    chunk = os.read(self.master, 4096)
                except OSError:  # the child closed the terminal
                    assert text in self.screen, self.screen[-2000:]
                    return
                self.raw += chunk

    def send(self, keys: str) -> None:
        os.write(self.master, keys.encode())

    def close(self, timeout: float = 30.0) -> int:
        try:
            return self.proc.wait(timeout=timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
            os.close(self.master)


def _record_argv(
    device: str, prompts: Path, out: Path, subject: str = "P01", *extra: str
) -> list[str]:
    return [*EMACAP, "record", "--device", device, "--protocol", str(prompts),
            "--subject", subject, "--out", str(out), *extra]  # fmt: skip


def _skip_calibration(t: Pty) -> None:
    for kind in ("biteplate", "palate", "rest"):
        t.expect(f"] {kind}: ")
        t.send("n")


# --- a second recorder ----------------------------------------------------------


def test_a_second_record_on_a_held_session_opens_nothing_and_the_first_keeps_recording(tmp_path):
    from emacap.simulators import EmaSimulator
    from emacap.simulators.config import SimConfig
    from emacap.simulators.servers import PtyServer

    prompts = tmp_path / "p.txt"
    prompts.write_text("first prompt\nsecond prompt\n")
    d = tmp_path / "session"
    with PtyServer(EmaSimulator(SimConfig(seed=3, keep_truth=False))) as server:
        first = Pty(_record_argv(server.url, prompts, d), tmp_path)
        try:
            _skip_calibration(first)
            first.expect("speech: first prompt")
            first.send(" ")
            first.expect("trial 1: recording")
            first.expect("REC ")
            commands, sent = server.stats.commands, server.stats.frames_sent
            second = subprocess.run(_record_argv(server.url, prompts, d, "P01", "--auto"),
                                    env=ENV, capture_output=True, text=True, timeout=60)  # fmt: skip
            assert second.returncode == 1
            err = second.stderr.strip().splitlines()
            assert len(err) == 1 and "in use by another recorder" in err[0], second.stderr
            assert server.stats.commands == commands  # no INFO, START or STOP on the line
            # the first recorder still receives frames, in the same open trial
            _until(lambda: server.stats.frames_sent > sent + 100, proc=first.proc)
            seen = len(first.raw)
            first.expect("REC ", since=seen)  # the trial still open after the second ran
            assert "trial 1: " not in first.raw[seen:].decode(errors="replace")
            first.send(" ")
            first.expect("trial 1: ")
            first.send("q")
            assert first.close() == 0
        finally:
            if first.proc.poll() is None:
                first.proc.kill()
    (t,) = _manifest(d)["trials"]
    assert t["counts"]["frames"] + t["counts"].get("filled_frames", 0) > 100
    # ok, or (on a loaded machine, where the simulator thread can stall) a hole in the
    # frames; never a stopped or lost device
    assert t["status"] == "ok" or all("hole" in n for n in t["notes"]), t


def test_a_foreign_folder_is_refused_before_the_device_and_nothing_in_it_changes(tmp_path, capsys):
    from emacap.simulators import EmaSimulator
    from emacap.simulators.config import SimConfig
    from emacap.simulators.servers import TcpServer

    prompts = tmp_path / "p.txt"
    prompts.write_text("one\n")
    d = tmp_path / "other"
    (d / "trials").mkdir(parents=True)
    files = {d / "trials" / "0001.pos": b"someone else's positions",
             d / "trials" / "0001.wav": b"RIFF....", d / "journal.jsonl": b'{"theirs": 1}\n'}  # fmt: skip
    for p, b in files.items():
        p.write_bytes(b)
    with TcpServer(EmaSimulator(SimConfig(seed=1, keep_truth=False)), port=0) as server:
        rc = main(["record", "--device", server.url, "--protocol", str(prompts), "--subject", "P01",
                   "--out", str(d), "--auto", "--auto-seconds", "0.3"])  # fmt: skip
        assert server.stats.connections == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--out" in err[0] and "not an emacap session" in err[0]
    assert {p: p.read_bytes() for p in files} == files
    assert sorted(p.name for p in d.rglob("*")) == [
        "0001.pos",
        "0001.wav",
        "journal.jsonl",
        "trials",
    ]


def test_another_subject_or_protocol_is_refused_unless_appended_and_the_manifest_keeps_both(
    tmp_path, capsys
):
    prompts, other = tmp_path / "p.txt", tmp_path / "q.txt"
    prompts.write_text("one\n")
    other.write_text("two\n")
    d = tmp_path / "session"

    def record(subject: str, protocol: Path, *extra: str) -> int:
        return main(["record", "--device", "sim://?seed=5", "--protocol", str(protocol),
                     "--subject", subject, "--out", str(d), "--auto", "--auto-seconds", "0.3",
                     *extra])  # fmt: skip

    assert record("P01", prompts) == 0
    capsys.readouterr()
    assert record("P02", prompts) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert (
        len(err) == 1
        and "--subject" in err[0]
        and "'P01'" in err[0]
        and "--append-to-session" in err[0]
    )
    assert record("P01", other) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--protocol" in err[0] and "--append-to-session" in err[0]
    assert len(_manifest(d)["trials"]) == 1  # nothing was recorded by the refused runs
    assert record("P02", other, "--append-to-session") == 0
    m = _manifest(d)
    assert m["subject"] == "P01" and m["subjects"] == ["P01", "P02"]
    assert [(t["prompt"]["text"], t.get("subject")) for t in m["trials"]] == [
        ("one", None),
        ("two", "P02"),
    ]
    import hashlib

    assert [(p["source"], p["sha256"]) for p in m["protocols"]] == [
        (str(f), hashlib.sha256(f.read_bytes()).hexdigest()) for f in (prompts, other)
    ]


# --- signals, a kill, resume ------------------------------------------------------


@pytest.mark.parametrize("sig, console", [(signal.SIGTERM, False), (signal.SIGHUP, True)])
def test_sigterm_and_sighup_keep_the_open_trial_as_interrupted(tmp_path, sig, console):
    prompts = tmp_path / "p.txt"
    prompts.write_text("a sentence read for a long while\n")
    d = tmp_path / "session"
    if console:
        t = Pty(_record_argv("sim://?seed=2", prompts, d), tmp_path)
        proc = t.proc
        _skip_calibration(t)
        t.send(" ")
        t.expect("trial 1: recording")
    else:
        proc = subprocess.Popen(_record_argv("sim://?seed=2", prompts, d, "P01", "--auto",
                                             "--auto-seconds", "60"),
                                env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    try:
        _until(lambda: _started(d, 1), proc=proc)
        h5 = d / "trials" / "0001.h5"
        _until(lambda: h5.is_file() and h5.stat().st_size > 20000, proc=proc)  # frames flushed
        proc.send_signal(sig)
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        if console:
            os.close(t.master)
    assert rc == 128 + sig
    (trial,) = _manifest(d)["trials"]
    assert trial["status"] == "interrupted", trial
    assert f"{signal.Signals(sig).name} during the trial" in trial["notes"]
    assert trial["counts"]["frames"] > 0 and trial["files"]  # finalized: .pos/.wav and sums


@pytest.mark.parametrize("recover_first", [True, False])
def test_after_a_sigkill_resume_recovers_the_cut_trial_and_offers_its_prompt_again(
    tmp_path, recover_first
):
    prompts = tmp_path / "p.txt"
    prompts.write_text("one\ntwo\nthree\n")
    d = tmp_path / "session"
    proc = subprocess.Popen(_record_argv("sim://?seed=9", prompts, d, "P01", "--auto",
                                         "--auto-seconds", "0.5"),
                            env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    try:
        _until(lambda: _started(d, 2), proc=proc)
        h5 = d / "trials" / "0002.h5"
        _until(lambda: h5.is_file() and h5.stat().st_size > 20000, proc=proc)
        proc.kill()
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert [t["status"] for t in _manifest(d)["trials"]] == ["ok", "recording"]
    info = subprocess.run([*EMACAP, "info", str(d)], env=ENV, capture_output=True, text=True,
                          timeout=60)  # fmt: skip
    assert f"run `emacap recover {d}`" in info.stdout, info.stdout
    if recover_first:
        rec = subprocess.run([*EMACAP, "recover", str(d)], env=ENV, capture_output=True,
                             text=True, timeout=60)  # fmt: skip
        assert rec.returncode == 0, rec.stderr
    again = subprocess.run(_record_argv("sim://?seed=9", prompts, d, "P01", "--auto",
                                        "--auto-seconds", "0.3"),
                           env=ENV, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert again.returncode == 0, again.stderr
    assert ("left by an earlier run" in again.stdout) is not recover_first
    trials = _manifest(d)["trials"]
    assert [(t["prompt"]["text"], t["status"]) for t in trials] == [
        ("one", "ok"),
        ("two", "recovered"),
        ("two", "ok"),
        ("three", "ok"),
    ]
    assert trials[1]["files"] and trials[1]["counts"]["frames"] > 0


def test_retake_and_bad_act_on_the_last_trial_of_an_earlier_run(tmp_path):
    prompts = tmp_path / "p.txt"
    prompts.write_text("one\ntwo\n")
    d = tmp_path / "session"
    assert main(["record", "--device", "sim://?seed=4", "--protocol", str(prompts), "--subject",
                 "P01", "--out", str(d), "--auto", "--auto-seconds", "0.3"]) == 0  # fmt: skip
    prompts.write_text("one\ntwo\n")
    t = Pty(_record_argv("sim://?seed=4", prompts, d), tmp_path)
    try:
        _skip_calibration(t)
        t.expect("no prompt left to do (2 of 5 prompts done, 3 skipped)")
        t.send("b")
        t.expect("trial 2: marked bad")
        t.send("r")
        t.expect("two (retake of trial 2)")
        t.send("q")
        assert t.close() == 0
    finally:
        if t.proc.poll() is None:
            t.proc.kill()
    assert [x["status"] for x in _manifest(d)["trials"]] == ["ok", "bad"]


# --- the terminal -------------------------------------------------------------------


def test_escape_codes_in_a_prompt_are_shown_as_text_and_the_status_line_never_wraps(tmp_path):
    prompts = tmp_path / "p.txt"
    prompts.write_bytes(b"\x1b[2J\x1b]0;pwned\x07read this\x1b[31m\n")
    d = tmp_path / "session"
    cols = 40
    t = Pty(_record_argv("sim://?seed=6", prompts, d), tmp_path, cols=cols)
    try:
        _skip_calibration(t)
        t.expect("speech: \\x1b[2J\\x1b]0;pwned\\x07read this\\x1b[31m")
        t.send(" ")
        t.expect("trial 1: recording")
        t.expect("REC ")
        t.send(" ")
        t.expect("trial 1: ok")
        t.expect("\\x1b[31m'")  # the trial summary escapes it too
        t.expect("frames ")  # a status line after the trial
        t.send("q")
        assert t.close() == 0
    finally:
        if t.proc.poll() is None:
            t.proc.kill()
    raw = t.raw
    for bad in (b"\x1b[2J", b"\x1b]0;", b"\x07", b"\x1b[31m"):
        assert bad not in raw, bad
    # every redraw of the status line starts with \r ESC[K and fits in one row
    status = [seg for seg in raw.split(b"\r\x1b[K")[1:] if b"\n" not in seg]  # not a message
    assert any(b"REC " in seg for seg in status)
    for seg in status:
        assert len(seg.decode(errors="replace")) < cols, seg


def test_the_console_counts_down_before_a_trial_and_skips_with_n(tmp_path):
    prompts = tmp_path / "p.txt"
    prompts.write_text("one\ntwo\n")
    d = tmp_path / "session"
    t = Pty(_record_argv("sim://?seed=6", prompts, d, "P01", "--countdown", "1"), tmp_path)
    try:
        t.expect("n skip")  # the key line calls it what it does
        _skip_calibration(t)
        t.expect("[4/5] speech: one")  # the plan's total, calibration included
        t.send(" ")
        t.expect("starting in 1 s (Space cancels)")
        counted = t.screen.index("starting in 1 s")
        t.expect("trial 1: recording")
        assert t.screen.index("trial 1: recording") > counted  # the countdown came first
        seen = len(t.raw)
        t.send(" ")
        t.expect("trial 1: ok", since=seen)
        t.expect("[5/5] speech: two")
        t.send("q")
        assert t.close() == 0
    finally:
        if t.proc.poll() is None:
            t.proc.kill()
    journal = _journal(d)
    assert [e["event"] for e in journal if e["event"].startswith("trial_")] == [
        "trial_started",
        "trial_stopped",
    ]


# --- CSV prompts --------------------------------------------------------------------

_word = st.text(st.characters(whitelist_categories=("Ll", "Lu")), min_size=1, max_size=8)
_prose = st.lists(_word, min_size=2, max_size=4).map(" ".join)


@given(head=_prose, tail=_prose, line=st.integers(1, 5))
def test_an_unquoted_comma_in_a_prompt_is_refused_naming_file_and_line(head, tail, line):
    rows = [f"{i},ok prompt {i}" for i in range(1, line)] + [f"{line},{head}, {tail}."]
    with pytest.raises(FormatError) as e:
        parse_prompts("\n".join(rows) + "\n", csv_format=True, source="prompts.csv")
    assert "prompts.csv" in str(e.value) and f"line {line}:" in str(e.value)


@given(head=_prose, tail=_prose, space=st.sampled_from(["", " "]),
       rate=st.sampled_from([None, "fast", "slow"]))  # fmt: skip
def test_a_quoted_prompt_keeps_its_commas_and_its_rate(head, tail, space, rate):
    text = f"{head}, {tail}."
    row = f'7,{space}"{text}"' + ("" if rate is None else f",{space}{rate}")
    (p,) = parse_prompts(row + "\n", csv_format=True, source="prompts.csv")
    assert (p.id, p.text, p.rate) == ("7", text, rate)


def test_a_third_cell_under_an_id_text_header_is_refused(tmp_path):
    from emacap.acquisition.protocol import load_prompts

    p = tmp_path / "p.csv"
    p.write_text("id,text\n1,Thin sticks, thick\n")
    with pytest.raises(FormatError, match=r"p\.csv.*line 2: 3 columns"):
        load_prompts(p)


@given(head=_word, tail=_word, line=st.integers(1, 4))
def test_an_unquoted_text_then_comma_space_word_is_refused_as_ambiguous(head, tail, line):
    # "1,hello, world" is the text "hello, world" far more often than "hello" at rate "world"
    rows = [f"{i},ok prompt {i},fast" for i in range(1, line)] + [f"{line},{head}, {tail}"]
    with pytest.raises(FormatError) as e:
        parse_prompts("\n".join(rows) + "\n", csv_format=True, source="prompts.csv")
    assert "prompts.csv" in str(e.value) and f"line {line}:" in str(e.value)
    assert "quote" in str(e.value) and "\n" not in str(e.value)


def test_a_rate_after_a_comma_with_no_space_or_a_quoted_text_is_still_a_rate():
    got = parse_prompts('1,hello,fast\n2, "a, b", slow\n3,"multi\nline", normal\n4,x\n',
                        csv_format=True, source="p.csv")  # fmt: skip
    assert [(p.id, p.text, p.rate) for p in got] == [
        ("1", "hello", "fast"), ("2", "a, b", "slow"), ("3", "multi\nline", "normal"),
        ("4", "x", None)]  # fmt: skip


# --- the operator window under a real X server ------------------------------------


@pytest.fixture
def xvfb(tmp_path):
    """A private Xvfb display (its number chosen by Xvfb itself), stopped afterwards."""
    missing = [tool for tool in ("Xvfb", "xdotool") if shutil.which(tool) is None]
    if missing:
        pytest.skip(f"{' and '.join(missing)} not installed (make sysdeps installs them)")
    read, write = os.pipe()
    server = subprocess.Popen(["Xvfb", "-displayfd", str(write), "-screen", "0", "1600x1000x24",
                               "-nolisten", "tcp"], pass_fds=(write,), stderr=subprocess.DEVNULL,
                              cwd=tmp_path)  # fmt: skip
    os.close(write)
    try:
        number = b""
        deadline = time.monotonic() + 30
        while not number.endswith(b"\n"):
            assert time.monotonic() < deadline and server.poll() is None, "Xvfb did not start"
            if select.select([read], [], [], 0.5)[0]:
                number += os.read(read, 16)
        yield f":{int(number)}"
    finally:
        os.close(read)
        server.terminate()
        server.wait(timeout=30)


def test_a_new_operator_runs_a_protocol_from_the_keyboard_under_xvfb(tmp_path, xvfb):
    """``record --gui`` on a real X server, driven by xdotool's key presses only: the
    whole protocol, calibration first, with a retake, a skipped prompt recorded later,
    a bad mark and a note; the plan printed at the end and session.json agree."""
    from emacap.acquisition.session import TrialRecord
    from emacap.formats.sidecar import read_json

    prompts = tmp_path / "p.txt"
    prompts.write_text("the birch canoe\nslid on the planks\nglue the sheet\n")
    d = tmp_path / "session"
    env = {**ENV, "DISPLAY": xvfb, "QT_QPA_PLATFORM": "xcb"}
    argv = _record_argv("sim://?seed=11", prompts, d, "X1", "--gui", "--participant-screen", "0")
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            cwd=tmp_path, text=True)  # fmt: skip

    def xdo(*args: str) -> str:
        return subprocess.run(["xdotool", *args], env=env, capture_output=True, text=True,
                              timeout=60, check=True).stdout  # fmt: skip

    def events(kind: str) -> list[dict]:
        return [e for e in _journal(d) if e.get("event") == kind]

    def record(
        trial: int, folder: str = "trials"
    ) -> None:  # Space, until its file has frames, Space
        xdo("key", "space")
        _until(lambda: _started(d, trial), proc=proc)
        h5 = d / folder / f"{trial:04d}.h5"
        _until(lambda: h5.is_file() and h5.stat().st_size > 20000, proc=proc)
        xdo("key", "space")
        _until(lambda: any(e.get("trial") == trial for e in events("trial_stopped")), proc=proc)

    try:
        title = ["search", "--onlyvisible", "--name", "^emacap record: X1$"]
        window = _until(lambda: subprocess.run(["xdotool", *title], env=env, capture_output=True,
                                               text=True, timeout=60).stdout.split(), proc=proc)[0]  # fmt: skip
        xdo("windowfocus", "--sync", window)  # the participant's full screen is on top of it
        for trial in (1, 2, 3):  # biteplate, palate, rest
            record(trial, "calibration")
        record(4)  # the birch canoe
        xdo("key", "r")
        record(5)  # its retake
        xdo("key", "n")  # skip "slid on the planks"
        record(6)  # glue the sheet
        xdo("key", "b")
        _until(lambda: events("status"), proc=proc)
        xdo("key", "t")
        xdo("type", "--delay", "20", "cough xq")
        xdo("key", "Return")
        _until(lambda: events("note"), proc=proc)
        xdo("key", "q")  # a prompt is not done: asked first
        xdo("key", "Escape")  # and not quitting
        xdo("key", *["Down"] * 5)  # from the top of the plan to the skipped prompt
        record(7)  # slid on the planks, recorded later
        xdo("key", "q")  # all done: Q quits at once
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    trials = [TrialRecord.from_dict(t) for t in read_json(d / "session.json")["trials"]]
    assert [(t.id, t.kind.value, t.status, t.retake_of) for t in trials[:3]] == [
        (1, "biteplate", "ok", None), (2, "palate", "ok", None), (3, "rest", "ok", None)]  # fmt: skip
    assert [(t.id, t.prompt.text, t.status, t.retake_of) for t in trials[3:]] == [
        (4, "the birch canoe", "retake", None),
        (5, "the birch canoe", "ok", 4),
        (6, "glue the sheet", "bad", None),
        (7, "slid on the planks", "ok", None),
    ]
    assert trials[5].notes[-1] == "cough xq"  # typed into the note, never taken as keys
    assert not read_json(d / "session.json").get("notes")
    # the plan as the window ended it: 6 prompts (a retake is no seventh), each done
    assert "plan: 6 of 6 prompts done (1 retaken, 1 bad)\n" in out, out
