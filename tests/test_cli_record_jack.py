"""A whole session recorded the way a lab records one: ``emacap record --auto`` with the
EMA frames from the simulator served over TCP and the audio captured through JACK.

scripts/run-tests.sh starts a JACK dummy server and sets EMACAP_JACK=1; without it
this test is skipped (PortAudio must find JACK when sounddevice is imported).

The simulator's own audio (speech on channel 0, its sync pulses on channel 1) is
played into JACK by a second stream, started with the TCP server so that its pulses
are the served frames' (as a device emits them), and looped back into the
recorder's capture once its ports exist. Each trial's sync is then fitted on the
pulses, or on host time where the pulses cannot be told apart: either is a sync
model in the manifest, and it can be redone from the trial file.
"""

from __future__ import annotations

import json
import subprocess
import threading
import time
from importlib import resources

import jsonschema
import numpy as np
import pytest
from markers import needs_jack

from emacap.acquisition.storage import read_trial_file, sha256_file
from emacap.cli.main import main

pytestmark = [pytest.mark.audio, needs_jack]

RATE = 48000
BLOCK = 480
SCHEMA = json.loads(
    (resources.files("emacap") / "acquisition" / "session.schema.json").read_text("utf-8")
)


class Player:
    """Plays ``audio`` (n, 2) into JACK from the moment it is started, then silence."""

    def __init__(self, audio: np.ndarray) -> None:
        import sounddevice as sd

        self.audio = audio.astype(np.float32)
        self.k = 0
        self.stream = sd.OutputStream(device="system", samplerate=RATE, channels=2,
                                      blocksize=BLOCK, dtype="float32", callback=self._cb)  # fmt: skip

    def _cb(self, outdata, frames, time_info, status) -> None:
        part = self.audio[self.k : self.k + frames]
        outdata[:] = 0.0
        outdata[: len(part)] = part
        self.k += frames


def _loop_back_when_the_recorder_listens(stop: threading.Event, connected: list[bool]) -> None:
    """Connect the player's outputs to the recorder's inputs as soon as they appear."""
    while not stop.is_set():
        ports = subprocess.run(["jack_lsp"], capture_output=True, text=True).stdout.split()
        mine = [p for p in ports if not p.startswith("system:")]
        outs = sorted(p for p in mine if ":out_" in p)
        ins = sorted(p for p in mine if ":in_" in p)
        if len(outs) == 2 and len(ins) == 2:
            for o, i in zip(outs, ins, strict=True):
                subprocess.run(["jack_connect", o, i], capture_output=True)
            connected.append(True)
            return
        time.sleep(0.02)


def test_a_whole_session_over_tcp_with_audio_through_jack(tmp_path, capsys):
    from emacap.simulators import EmaSimulator
    from emacap.simulators.config import SimConfig
    from emacap.simulators.servers import TcpServer

    prompts = tmp_path / "prompts.txt"
    prompts.write_text("The birch canoe slid on the smooth planks.\nGlue the sheet to the "
                       "dark blue background.\nIt is easy to tell the depth of a well.\n")
    d = tmp_path / "session"
    cfg = SimConfig(seed=21, keep_truth=False, clock_drift_ppm=80.0)
    # equal configs give equal data: one simulator plays the audio, one serves the frames
    played = EmaSimulator(cfg).next_audio(40 * RATE).samples
    player = Player(played)
    stop, connected = threading.Event(), []
    looper = threading.Thread(target=_loop_back_when_the_recorder_listens,
                              args=(stop, connected), daemon=True)  # fmt: skip
    with TcpServer(EmaSimulator(cfg), port=0) as server:
        player.stream.start()
        looper.start()
        try:
            rc = main(["record", "--device", server.url, "--audio", "system", "--protocol",
                       str(prompts), "--subject", "JACK 01", "--out", str(d), "--auto",
                       "--auto-seconds", "1.5"])  # fmt: skip
        finally:
            stop.set()
            looper.join(timeout=5)
            player.stream.stop()
            player.stream.close()
    err = capsys.readouterr().err
    assert rc == 0, err
    assert connected, "the recorder's JACK input ports never appeared"

    manifest = json.loads((d / "session.json").read_text("utf-8"))
    jsonschema.validate(manifest, SCHEMA)
    assert manifest["subject_id"] == "JACK_01" and manifest["device"]["url"] == server.url
    assert manifest["audio"] == {"rate_hz": 48000.0, "channels": 2, "sync_channel": 1,
                                 "device": "system"}  # fmt: skip
    trials = manifest["trials"]
    assert [(t["kind"], t["status"]) for t in trials] == [("speech", "ok")] * 3
    for t in trials:
        # every file is there with the checksum the manifest gives
        assert sorted(f["path"] for f in t["files"]) == [
            f"trials/{t['name']}.{x}" for x in ("h5", "pos", "wav")]
        for f in t["files"]:
            assert (d / f["path"]).stat().st_size == f["bytes"]
            assert sha256_file(d / f["path"]) == f["sha256"]
        c = t["counts"]
        # 1.5 s plus the pre- and post-roll of frames, and as much audio, give or take
        # the start-up of the streams
        assert c["duration_s"] >= 1.5 and abs(c["audio_duration_s"] - c["duration_s"]) < 0.25
        # a sync model by the pulses or by host time, and the same again from the file
        assert t["sync"] is not None, t["sync_error"]
        q = t["sync"]["quality"]
        assert q["method"] in ("pulses", "pulse+host-time", "host-time"), q
        redone = read_trial_file(d / f"trials/{t['name']}.h5").synchronize()
        assert redone.quality.method == q["method"]
        assert redone.quality.offset_s == pytest.approx(q["offset_s"], abs=1e-6)
    with capsys.disabled():  # shown with pytest -s
        print("record over TCP + JACK: sync", [t["sync"]["quality"]["method"] for t in trials],
              "drift ppm", [round(t["sync"]["quality"]["drift_ppm"], 1) for t in trials],
              "overflows", [len(t["counts"]["audio_overflows"]) for t in trials])
    capsys.readouterr()
    # the session reads back with emacap info, one trial a line
    assert main(["info", "--json", str(d)]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert len(listed["trials"]) == 3
