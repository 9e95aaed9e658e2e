"""The recorder survives its device: outages, restarts, reader errors, follow:// faults.

Real components: the simulator's EMA1 TCP server (stopped and started again on its
port), the simulated NDI Wave (a disconnect with an outage and a counter restart),
follow:// on a .pos file written while it is followed, real sessions (HDF5 trial
files) and ``emacap capture`` in a subprocess. Every wait is on a condition with a
deadline, never a fixed sleep.
"""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from emacap.acquisition.control import TrialControl
from emacap.acquisition.recorder import Recorder, record_trial
from emacap.acquisition.session import Session
from emacap.acquisition.storage import read_trial_file
from emacap.devices import open_device
from emacap.devices.base import Device, DeviceInfo
from emacap.formats.pos import read_pos, write_pos
from emacap.model import FrameBlock, FrameFlag, SensorLayout
from emacap.simulators import EmaSimulator, SimConfig
from emacap.simulators.rtc3d_server import Rtc3dFaults, Rtc3dServer
from emacap.simulators.servers import TcpServer

GAP, JUMP = FrameFlag.GAP_BEFORE, FrameFlag.CLOCK_JUMP


def _until(cond: Callable[[], object], timeout: float = 30.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what or cond}"
        time.sleep(0.01)


class Sink:
    """A trial sink keeping the blocks it gets."""

    def __init__(self) -> None:
        self.blocks: list[FrameBlock] = []
        self.steps: list[tuple[str, dict]] = []

    def write_frames(self, block):
        self.blocks.append(block)

    def write_audio(self, block):
        pass

    def flush_if_due(self):
        pass

    def note_dropped(self, where, count):
        pass

    def note_step(self, name, params):
        self.steps.append((name, params))

    @property
    def frames(self) -> FrameBlock:
        return FrameBlock.concat(self.blocks)


def _session(tmp: Path, dev) -> Session:
    return Session.create(tmp / "s", subject="S01", rate_hz=dev.info.rate_hz,
                          layout=SensorLayout.generic(dev.info.n_channels))


def test_a_device_that_goes_away_is_reopened_and_a_trial_begun_meanwhile_holds_no_older_frame():
    sim = EmaSimulator(SimConfig(seed=1, keep_truth=False))
    server = TcpServer(sim, port=0).start()
    url = server.url + "?reconnect_timeout=0.3&stall_timeout=0.3"
    try:
        with open_device(url) as dev, Recorder(dev, None, preroll_s=0.1, postroll_s=0.0,
                                               frame_timeout_s=0.5, max_gap_s=0.05) as rec:
            _until(lambda: rec.status().frames > 100, what="frames")
            port = server.port
            server.stop()
            lost_ns = time.monotonic_ns()
            _until(lambda: rec.status().outage, what="the outage on the status line")
            line = rec.status().line()
            assert "DEVICE LOST" in line and "reconnecting" in line, line
            sink = Sink()
            rec.begin(sink)  # the ring holds frames from before the outage: not this trial's
            began = time.monotonic()
            # the trial's own part of the outage must outlast max_gap_s whatever the load:
            # the device stays away until it has (a condition, not a pace)
            _until(lambda: time.monotonic() - began > 0.2 and rec.status().outage,
                   what="0.2 s of the trial without the device")
            server = TcpServer(EmaSimulator(SimConfig(seed=2, keep_truth=False)),
                               port=port).start()
            _until(lambda: not rec.status().outage, what="the device back")
            back = rec.status().frames
            _until(lambda: rec.status().frames > back + 50, what="frames after the reconnect")
            stats = rec.end()
            assert rec.failure is None and rec.reopens >= 1
            assert rec.status().reconnects >= 1
    finally:
        server.stop()
    got = sink.frames
    assert len(got) >= 20
    assert (got.host_time_ns > lost_ns).all()  # no frame from before the device went away
    assert any("device was lost when the trial began" in e for e in stats.events), stats.events
    assert any("device back" in e for e in stats.events), stats.events
    # the trial began during the outage: its start is missing, longer than max_gap_s
    assert stats.outage_s > 0.05
    assert stats.interruption is not None and "outage" in stats.interruption


def _wave_trial(tmp: Path, max_gap_s: float):
    """A trial over the simulated Wave that drops the link for 0.8 s after 60 frames and
    comes back with its frame counter restarted from 0."""
    faults = Rtc3dFaults(disconnect_after=60, outage_s=0.8, counter_restart_after=60)
    with Rtc3dServer.from_simulator(seed=3, rate_hz=100, faults=faults) as srv, \
            open_device(srv.url) as dev, _session(tmp, dev) as session, \
            Recorder(dev, None, preroll_s=0.0, postroll_s=0.0, max_gap_s=max_gap_s) as rec:
        control = TrialControl(session, rec, ["a prompt"])
        control.start()
        _until(lambda: dev.stats.counter_restarts == 1 and rec.status().frames > 100,
               what="the restart and frames after it")
        control.stop("ok")
        record = control.last
        return record, read_trial_file(session.directory / record.h5)


def test_a_wave_restarted_inside_a_trial_leaves_nan_rows_a_flag_a_note_and_interrupts_it(tmp_path):
    record, data = _wave_trial(tmp_path, max_gap_s=0.5)
    assert record.status == "interrupted"
    assert any("longer than max_gap_s=0.5" in n for n in record.notes), record.notes
    assert any("restart" in n for n in record.notes), record.notes
    assert any("NaN rows" in n for n in record.notes), record.notes
    seq, flags = data.frames.seq, data.frames.flags
    assert (np.diff(seq) == 1).all()  # every hole is a row
    jump = np.flatnonzero(flags & JUMP)
    assert len(jump) == 1 and flags[jump[0]] & GAP
    assert len(data.gaps) >= 1 and data.gaps[:, 1].max() >= 40  # 0.8 s at 100 Hz, about
    nan_rows = np.isnan(data.frames.positions).all(axis=(1, 2))
    assert nan_rows[jump[0] - int(data.gaps[:, 1].max()): jump[0]].all()
    steps = {s.name: s.params for s in data.info.provenance.steps}
    assert steps["device_gaps"]["longest_frames"] == int(data.gaps[:, 1].max())


def test_a_hole_within_max_gap_keeps_the_trial_ok_with_its_note(tmp_path):
    record, data = _wave_trial(tmp_path, max_gap_s=5.0)
    assert record.status == "ok", record.notes
    assert any("NaN rows" in n for n in record.notes), record.notes
    assert len(data.gaps) >= 1


class _Broken(Device):
    """A backend that streams 250 Hz for 50 blocks, then fails with a bug of its own."""

    def _open(self):
        self._info = DeviceInfo(model="broken", n_channels=2, rate_hz=250.0, url=self.url)
        self._n = 0

    def _close(self):
        pass

    def _read_internal(self, timeout):
        time.sleep(0.004)
        self._n += 1
        if self._n > 50:
            raise RuntimeError("the vendor library crashed")
        z = np.zeros((1, 2, 3), np.float32)
        return FrameBlock(seq=np.array([self._n]), device_time_ns=np.array([self._n * 4_000_000]),
                          host_time_ns=np.zeros(1, np.int64), positions=z,
                          angles=np.zeros((1, 2, 2), np.float32), rms=np.zeros((1, 2), np.float32),
                          flags=np.zeros(1, np.uint16))


def test_a_reader_error_ends_the_trial_interrupted_with_the_error_stored(tmp_path):
    with _Broken("broken://") as dev, _session(tmp_path, dev) as session, \
            Recorder(dev, None, preroll_s=0.0, postroll_s=0.0) as rec:
        record = record_trial(session, rec, "a six second prompt", seconds=60)
        assert "the vendor library crashed" in rec.status().line()
    assert record.status == "interrupted"
    assert any("RuntimeError: the vendor library crashed" in n for n in record.notes), record.notes
    on_disk = Session.open(session.directory)
    try:
        assert on_disk.trials[0].status == "interrupted"
    finally:
        on_disk.close()


def _plausible(n: int, seed: int = 0, ch: int = 3) -> np.ndarray:
    """``.pos`` samples an articulograph could give: mm, degrees, rms >= 0."""
    data = np.random.default_rng(seed).normal(0, 30, (n, ch, 7)).astype(np.float32)
    data[:, :, 3:5] = np.clip(data[:, :, 3:5], -170, 170)
    data[:, :, 5] = np.abs(data[:, :, 5]) / 10
    return data


def _pos(path: Path, n: int, seed: int = 0, ch: int = 3) -> np.ndarray:
    data = _plausible(n, seed, ch)
    write_pos(path, data, 250)
    return data


def test_follow_frames_n_stops_at_n_when_the_next_file_appears(tmp_path):
    from emacap.acquisition.recorder import PosWavSink
    from emacap.formats.pos import PosWriter

    folder = tmp_path / "trials"
    folder.mkdir()
    _pos(folder / "0001.pos", 100)
    out = tmp_path / "out.pos"
    with open_device(f"follow://{folder}") as dev, PosWriter(out, 3, 250) as pos:
        _pos(folder / "0002.pos", 100, seed=1)  # the next trial appears while followed
        sink = PosWavSink(pos)
        rec = Recorder(dev, None, preroll_s=0.0, postroll_s=0.0)
        rec.begin(sink, frames=150)
        with rec:
            assert rec.wait(30.0), "the trial did not stop at 150 frames"
            stats = rec.end(postroll=False)
    assert stats.span == 150 and sink.samples == 150
    assert read_pos(out).n_samples == 150


def test_capture_of_a_follow_file_with_an_implausible_sample_keeps_it_as_nan_and_honours_timeout(
        tmp_path):
    src = tmp_path / "0001.pos"
    data = _plausible(400, seed=5)
    data[200, 1, 0] = 1e9  # mm: no articulograph's value
    write_pos(src, data, 250)
    out = tmp_path / "cap.pos"
    # the file holds 1.6 s; 6 s are asked: no frames for 1 s ends it, after what it got
    proc = subprocess.run([sys.executable, "-m", "emacap", "capture", "--device",
                           f"follow://{src}", "--seconds", "6", "--timeout", "1",
                           "--out", str(out)],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 1, proc.stderr
    errors = [ln for ln in proc.stderr.splitlines() if ln.startswith("emacap capture:")
              and "warning" not in ln]
    assert len(errors) == 1 and "no frames for 1 s" in errors[0], proc.stderr
    assert "Traceback" not in proc.stderr
    got = read_pos(out).data
    assert got.shape[0] == 400
    assert np.isnan(got[200, 1, :3]).all()
    assert np.array_equal(got[199], data[199]) and np.array_equal(got[201], data[201])
    assert "implausible 1" in proc.stdout
