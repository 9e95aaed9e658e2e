"""``emacap record``: --auto on the simulator, and the keys through a real pty."""

from __future__ import annotations

import contextlib
import json
import os
import pty
import re
import select
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from emacap.acquisition import read_trial_file
from emacap.acquisition.recorder import auto_seconds
from emacap.cli.main import main

ROOT = Path(__file__).parent.parent


def _manifest(d: Path) -> dict:
    return json.loads((d / "session.json").read_text())


def test_auto_records_every_prompt_for_its_estimated_time_with_pre_and_post_roll(tmp_path, capsys):
    prompts = tmp_path / "p.txt"
    prompts.write_text("hello there\na much longer sentence to read aloud, slowly\n")
    d = tmp_path / "session"
    rc = main(["record", "--device", "sim://?seed=2", "--protocol", str(prompts),
               "--subject", "S 01", "--out", str(d), "--auto"])
    assert rc == 0
    m = _manifest(d)
    trials = m["trials"]
    # no calibration trials without --calibrate
    assert [t["kind"] for t in trials] == ["speech", "speech"]
    assert [t["prompt"]["text"] for t in trials] == ["hello there",
                                                   "a much longer sentence to read aloud, slowly"]
    for t in trials:
        assert t["status"] == "ok"
        want_s = auto_seconds(t["prompt"]["text"]) + 0.3  # the post-roll; pre-roll comes on top
        got_s = t["counts"]["frames"] / 250.0
        assert want_s - 0.05 <= got_s <= want_s + 0.3 + 0.25, (got_s, want_s)
        # the simulator's audio with its sync pulses: synchronized by pulses
        assert t["sync"] is not None and "pulse" in t["sync"]["quality"]["method"]
        assert abs(t["counts"]["audio_samples"] / 48000.0 - got_s) < 0.2
        data = read_trial_file(d / t["files"][0]["path"] if t["files"][0]["path"].endswith(".h5")
                               else d / f"trials/{t['name']}.h5")
        assert len(data.frames) == t["counts"]["frames"]
    assert trials[1]["counts"]["frames"] > trials[0]["counts"]["frames"] + 250
    out = capsys.readouterr().out
    assert "trial 1: ok" in out and "trial 2: ok" in out
    # emacap info lists the recorded session from its manifest
    assert main(["info", "--json", str(d)]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["format"] == "recorded-session" and rep["subject"] == "S 01"
    assert [(t["status"], t["frames"], t["audio_samples"], t["qa"]) for t in rep["trials"]] == [
        ("ok", t["counts"]["frames"], t["counts"]["audio_samples"], t["qa"]["status"])
        for t in trials]
    assert all("pulse" in t["sync"] for t in rep["trials"])
    assert main(["info", str(d)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2 + len(trials) and lines[2].startswith("0001   speech  ok")


def test_auto_records_calibration_trials_only_with_calibrate(tmp_path):
    prompts = tmp_path / "p.txt"
    prompts.write_text("hi\n")
    d = tmp_path / "session"
    assert main(["record", "--device", "sim://?seed=3", "--protocol", str(prompts),
                 "--subject", "S02", "--out", str(d), "--auto", "--calibrate",
                 "--auto-seconds", "0.4"]) == 0
    trials = _manifest(d)["trials"]
    assert [t["kind"] for t in trials] == ["biteplate", "palate", "rest", "speech"]
    assert all(t["status"] == "ok" for t in trials)
    # at least the 0.4 s asked for, at most that with the pre- and post-roll (300 ms each)
    # and a few 20 ms batches: --auto's stop is timed on the wall clock, so on a loaded
    # machine it lands a batch or two late (263 frames seen), and the pre-roll may be short
    assert all(0.4 * 250 <= t["counts"]["frames"] <= 1.0 * 250 + 25 for t in trials), [
        t["counts"]["frames"] for t in trials]
    assert (d / "calibration" / "0001.h5").is_file()


class Pty:
    """A command on a real pseudo-terminal: keys written, the screen read back."""

    def __init__(self, argv: list[str], cwd: Path) -> None:
        self.master, slave = pty.openpty()
        self.proc = subprocess.Popen(argv, stdin=slave, stdout=slave, stderr=slave, cwd=cwd,
                                     env={**os.environ, "PYTHONPATH": str(ROOT)})
        os.close(slave)
        self.screen = ""

    def expect(self, text: str, timeout: float = 60.0) -> None:  # a deadline, for a loaded machine
        deadline = time.monotonic() + timeout
        while text not in self.screen:
            left = deadline - time.monotonic()
            assert left > 0, f"{text!r} not on the screen:\n{self.screen[-2000:]}"
            ready, _, _ = select.select([self.master], [], [], left)
            if ready:
                try:
                    self.screen += os.read(self.master, 4096).decode(errors="replace")
                except OSError:  # the child closed the terminal
                    assert text in self.screen, self.screen[-2000:]

    def expect_recorded(self, seconds: float, timeout: float = 60.0) -> None:
        """Wait until the status line of the open trial shows ``seconds`` recorded."""
        mark = self.screen.rfind(": recording")
        deadline = time.monotonic() + timeout
        while not any(float(x) >= seconds
                      for x in re.findall(r"REC +([0-9.]+) s", self.screen[mark:])):
            self.expect("REC ", timeout=max(0.0, deadline - time.monotonic()))
            left = deadline - time.monotonic()
            assert left > 0, f"{seconds} s never recorded:\n{self.screen[-2000:]}"
            ready, _, _ = select.select([self.master], [], [], min(left, 0.5))
            if ready:
                with contextlib.suppress(OSError):
                    self.screen += os.read(self.master, 4096).decode(errors="replace")

    def send(self, keys: str) -> None:
        os.write(self.master, keys.encode())

    def close(self) -> int:
        try:
            return self.proc.wait(timeout=30)
        finally:
            os.close(self.master)


def test_keys_on_a_real_terminal_start_stop_mark_note_retake_and_quit(tmp_path):
    prompts = tmp_path / "p.txt"
    prompts.write_text("first prompt\nsecond prompt\nthird prompt\n")
    d = tmp_path / "session"
    t = Pty([sys.executable, "-m", "emacap", "record", "--device", "sim://?seed=4",
             "--protocol", str(prompts), "--subject", "S03", "--out", str(d)], tmp_path)
    try:
        for kind in ("biteplate", "palate", "rest"):  # calibration first: skipped here
            t.expect(f"] {kind}: ")
            t.send("n")
        t.expect("speech: first prompt")
        t.expect("sync pulses")  # the live status line
        t.send(" ")
        t.expect("trial 1: recording")
        t.expect("REC ")
        t.expect_recorded(0.6)
        t.send(" ")
        t.expect("trial 1: ok")
        t.expect("speech: second prompt")
        t.send("b")
        t.expect("trial 1: marked bad")
        t.send("t")
        t.expect("note on trial 1: ")
        t.send("sneezed\n")
        t.expect("noted: sneezed")
        t.send("r")
        t.expect("first prompt (retake of trial 1)")
        t.send(" ")
        t.expect("trial 2: recording")
        t.expect_recorded(0.4)
        t.send(" ")
        t.expect("trial 2: ok")
        t.expect("speech: second prompt")
        t.send("n")
        t.expect("speech: third prompt")
        t.send(" ")
        t.expect("trial 3: recording")
        t.expect_recorded(0.3)
        t.send("q")  # during a trial q asks first
        t.expect("q (or y) again quits")
        t.send("q")
        assert t.close() == 0
    finally:
        if t.proc.poll() is None:
            t.proc.kill()
    trials = _manifest(d)["trials"]
    assert [(x["id"], x["status"], x["prompt"]["text"]) for x in trials] == [
        (1, "retake", "first prompt"), (2, "ok", "first prompt"), (3, "interrupted", "third prompt")]
    assert trials[0]["notes"] == ["sneezed"] and trials[1]["retake_of"] == 1
    assert "quit during the trial" in trials[2]["notes"]
    assert trials[1]["counts"]["frames"] >= 0.4 * 250


def test_a_device_disconnect_mid_trial_is_a_recorded_gap_and_the_trial_goes_on(tmp_path, capsys):
    import re

    from emacap.simulators import EmaSimulator
    from emacap.simulators.config import FaultConfig, SimConfig
    from emacap.simulators.servers import TcpServer

    prompts = tmp_path / "p.txt"
    prompts.write_text("hello\n")
    d = tmp_path / "session"
    # the server drops the link every 0.6 s; StreamDevice reconnects, the simulator goes on
    config = SimConfig(seed=5, keep_truth=False, faults=FaultConfig(disconnect_every_s=0.6))
    with TcpServer(EmaSimulator(config), port=0) as server:
        rc = main(["record", "--device", server.url, "--protocol", str(prompts),
                   "--subject", "S04", "--out", str(d), "--auto", "--auto-seconds", "1.5"])
    assert rc == 0
    (t,) = _manifest(d)["trials"]
    assert t["status"] == "ok"
    gaps = [n for n in t["notes"] if n.startswith("device reconnected before frame")]
    assert gaps and not any("post-roll" in n for n in t["notes"])
    assert t["counts"]["gaps"] == len(gaps) and t["counts"]["filled_frames"] > 0
    data = read_trial_file(d / "trials" / "0001.h5")
    seq = data.frames.seq
    assert np.all(np.diff(seq) == 1)  # sample i is seq[0] + i: the gap is NaN frames
    for note in gaps:
        at = int(re.search(r"frame (\d+)", note).group(1))
        i = at - int(seq[0])
        assert 0 < i < len(seq) - 1  # frames were recorded after the reconnect
        assert np.isnan(data.frames.positions[i - 1]).all()  # the frame before it was lost
        assert not np.isnan(data.frames.positions[i]).all()


def test_a_device_that_does_not_come_back_interrupts_the_trial_and_stops_the_session(
        tmp_path, capsys):
    from emacap.simulators import EmaSimulator
    from emacap.simulators.config import FaultConfig, SimConfig
    from emacap.simulators.servers import TcpServer

    prompts = tmp_path / "p.txt"
    prompts.write_text("one\ntwo\nthree\n")
    d = tmp_path / "session"
    config = SimConfig(seed=6, keep_truth=False, faults=FaultConfig(disconnect_every_s=0.5))
    with TcpServer(EmaSimulator(config), port=0) as server:
        rc = main(["record", "--device", server.url + "?reconnect=0", "--protocol", str(prompts),
                   "--subject", "S05", "--out", str(d), "--auto", "--auto-seconds", "1.5"])
    assert rc == 1
    assert "emacap record: stopped after trial 1: " in capsys.readouterr().err
    (t,) = _manifest(d)["trials"]
    assert t["status"] == "interrupted" and any("connection lost" in n for n in t["notes"])
    assert 0 < t["counts"]["frames"] < 1.5 * 250  # what came before the loss is kept


def test_a_reopened_session_goes_on_with_the_prompts_it_has_no_kept_trial_of(tmp_path, capsys):
    prompts = tmp_path / "p.txt"
    prompts.write_text("one\ntwo\n")
    d = tmp_path / "session"
    argv = ["record", "--device", "sim://?seed=7", "--protocol", str(prompts), "--subject", "S06",
            "--out", str(d), "--auto", "--auto-seconds", "0.3"]
    assert main(argv) == 0
    prompts.write_text("one\ntwo\nthree\n")  # another protocol: appended only when asked
    assert main(argv) == 2
    assert main([*argv, "--append-to-session"]) == 0
    assert [p["prompts"] for p in _manifest(d)["protocols"]] == [2, 3]
    trials = _manifest(d)["trials"]
    assert [(t["id"], t["prompt"]["text"], t["status"]) for t in trials] == [
        (1, "one", "ok"), (2, "two", "ok"), (3, "three", "ok")]
