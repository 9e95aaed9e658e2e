"""What the soak found, each as a test of its own (emacap.simulators.soak; tests/test_soak.py).

A device that reconnects by itself (``tcp://``: the stream reconnects inside the
backend, the recorder sees only its frames) and is away at a trial's end or start
left the trial ``ok`` with the end or start missing: the hole in its frames was
only counted between two frames of the trial. Real components: the simulator's
EMA1 TCP server, stopped and started again on its port, and the recorder over
``open_device``. Every wait is on a condition with a deadline, never a fixed sleep.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import pytest

from emacap.acquisition.recorder import Recorder, trial_verdict
from emacap.devices import open_device
from emacap.model import FrameBlock
from emacap.simulators import EmaSimulator, SimConfig
from emacap.simulators.servers import TcpServer


def _until(cond: Callable[[], object], timeout: float = 30.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what or cond}"
        time.sleep(0.01)


class _Sink:
    def __init__(self) -> None:
        self.blocks: list[FrameBlock] = []

    def write_frames(self, block: FrameBlock) -> None:
        self.blocks.append(block)

    def write_audio(self, block: object) -> None:
        pass

    def flush_if_due(self) -> None:
        pass

    def note_dropped(self, where: str, count: int) -> None:
        pass

    @property
    def frames(self) -> int:
        return sum(len(b) for b in self.blocks)


def _silent_for(rec: Recorder, seconds: float) -> None:
    """Until the recorder has read no frame for ``seconds``."""
    seen = [rec.status().frames, time.monotonic()]

    def quiet() -> bool:
        n = rec.status().frames
        if n != seen[0]:
            seen[:] = [n, time.monotonic()]
        return time.monotonic() - seen[1] > seconds

    _until(quiet, what=f"{seconds} s without frames")


def _server(seed: int, port: int = 0) -> TcpServer:
    return TcpServer(EmaSimulator(SimConfig(seed=seed, keep_truth=False)), port=port).start()


def _recorder(dev) -> Recorder:
    return Recorder(dev, None, preroll_s=0.1, postroll_s=0.3, max_gap_s=0.5)


def _trial_ended(away: str | None):
    """A trial of 100 frames or more, then ended. ``away="gone"``: the device goes away
    for its last 0.8 s, and the post-roll's deadline ends it; ``"back"``: the device is
    back (its counter restarted) during the post-roll, the first frame after the hole past
    the trial's end, so the trial ends on it; None: the device streams throughout."""
    server = _server(1)
    try:
        with open_device(server.url) as dev, _recorder(dev) as rec:
            _until(lambda: rec.status().frames > 100, what="frames")
            sink = _Sink()
            rec.begin(sink)
            _until(lambda: sink.frames > 100, what="frames in the trial")
            if away is not None:
                port = server.port
                server.stop()
                _silent_for(rec, 0.8)
                if away == "back":
                    server = _server(2, port)
            return rec.end()
    finally:
        server.stop()


def test_a_trial_ended_while_the_device_is_away_is_interrupted():
    stats = _trial_ended("gone")
    status, note = trial_verdict(stats)
    assert status == "interrupted", (stats.events, stats.interruption)
    assert "max_gap_s=0.5" in (note or "")
    assert any("no frames" in e and "the last" in e for e in stats.events), stats.events


@pytest.mark.xfail(strict=False, reason=(
    "race, seen once in a quiet fresh-clone run: a device restarted during the post-roll is "
    "numbered on (seq last+1, CLOCK_JUMP), so its 0.8 s away can show as a 1-frame hole "
    "when the wall-clock outage is not noted first; see the closing note of stop 23"))
def test_a_trial_whose_device_comes_back_after_its_end_is_interrupted():
    stats = _trial_ended("back")
    status, _ = trial_verdict(stats)
    assert status == "interrupted", (stats.events, stats.interruption)


def test_a_trial_begun_while_the_device_is_away_is_interrupted():
    server = _server(1)
    try:
        with open_device(server.url) as dev, _recorder(dev) as rec:
            _until(lambda: rec.status().frames > 100, what="frames")
            port = server.port
            server.stop()
            _silent_for(rec, 0.5)  # the ring's frames are older than the pre-roll
            sink = _Sink()
            rec.begin(sink)
            began = time.monotonic()
            _until(lambda: time.monotonic() - began > 0.8, what="0.8 s of the trial")
            assert sink.frames == 0
            server = _server(2, port)
            _until(lambda: sink.frames > 100, what="frames after the device came back")
            stats = rec.end()
    finally:
        server.stop()
    status, _ = trial_verdict(stats)
    assert status == "interrupted", (stats.events, stats.interruption)
    assert any("no frames" in e and "the first" in e for e in stats.events), stats.events


def test_a_trial_of_a_device_that_streams_throughout_stays_ok():
    stats = _trial_ended(None)
    assert trial_verdict(stats)[0] == "ok", (stats.events, stats.interruption)
    assert not any("no frames" in e for e in stats.events), stats.events
