"""The soak's recorder process: ``emacap record --auto`` through the library.

``python -m emacap.simulators.soak record ...`` claims the session
(``claim_session``: the lock before the device), opens the device, and records
the protocol's trials still to do with :func:`~emacap.acquisition.recorder.record_trial`
and the simulator's own audio (:class:`PacedAudio`). It writes two logs the harness
reads: the recorder's resident memory every 0.5 s, and each trial's ``begin`` and
``end`` (when :meth:`Recorder.begin` and :meth:`Recorder.end` were called,
monotonic ns, the clock the device is paced on) and ``stopped`` (its status), one
JSON object a line. It starts (imports: a second or more on a loaded machine),
logs ``ready``, and waits for its ``--go`` file (JSON: the device's ``url``, the
simulator ``config``, the device clock's ``t0_ns``, and optionally ``start_at_ns``
for the first trial) before it claims the session, so the harness has it claim
the session, and begin its first trial, when it chooses.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path
from typing import IO, Any

from ...acquisition.recorder import Recorder, TrialSink, TrialStats
from ...model import AudioBlock
from ..config import SimConfig
from ..engine import EmaSimulator

__all__ = ["PacedAudio", "record_main", "rss_mb"]


class PacedAudio:
    """The served simulator's speech and sync pulses, sample ``n`` due at
    ``t0 + n / rate / speed`` (so it lines up with the device's frames); one block
    in ``overflow_every`` samples is lost and the next flagged as an overflow."""

    channels = 2

    def __init__(self, cfg: SimConfig, t0_ns: int, speed: float, overflow_every: int,
                 blocksize: int = 480) -> None:  # fmt: skip
        self.sim = EmaSimulator(cfg)
        self.rate_hz = float(self.sim.audio_rate_hz)
        self.t0_ns, self.speed, self.blocksize = t0_ns, speed, blocksize
        self.overflow_every = overflow_every
        self._made = 0
        self._running = False

    def _due(self) -> int:
        return int((time.monotonic_ns() - self.t0_ns) * self.speed * self.rate_hz / 1e9)

    def start(self) -> PacedAudio:
        skip = self._due() // self.blocksize * self.blocksize  # a resumed recorder joins late
        while self._made < skip:
            self._made += len(self.sim.next_audio(min(skip - self._made, 48000)))
        self._running = True
        return self

    def stop(self) -> None:
        self._running = False

    def read(self, timeout: float | None = None) -> AudioBlock | None:
        deadline = time.monotonic() + (0.5 if timeout is None else timeout)
        while self._running and self._due() - self._made < self.blocksize:
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.002)  # the audio clock's tick: a sound card's callback period
        if not self._running:
            return None
        block = self.sim.next_audio(self.blocksize)
        self._made += self.blocksize
        k = block.first_sample // self.overflow_every
        if k and block.first_sample % self.overflow_every < self.blocksize:  # lost: the next tells
            block = self.sim.next_audio(self.blocksize)
            self._made += self.blocksize
            block.overflow = True
        block.host_time_ns = time.monotonic_ns()
        return block


class _LoggedRecorder(Recorder):
    """A :class:`Recorder` that logs when each trial is begun and ended."""

    def __init__(self, *args: Any, log: IO[str], **kw: Any) -> None:
        super().__init__(*args, **kw)
        self._log = log
        self._id: int | None = None

    def _note(self, event: str, **kw: Any) -> None:
        _event(self._log, event, trial=self._id, **kw)

    def begin(self, sink: TrialSink, *, frames: int | None = None) -> None:
        record = getattr(sink, "record", None)
        self._id = None if record is None else int(record.id)
        prompt = None if record is None else record.prompt.prompt_id
        super().begin(sink, frames=frames)
        self._note("begin", prompt=prompt)

    def end(self, *, postroll: bool = True, timeout: float | None = None) -> TrialStats:
        self._note("end")
        return super().end(postroll=postroll, timeout=timeout)


def _event(log: IO[str], event: str, **kw: Any) -> None:
    """One line of the trial log, stamped with this process and the monotonic clock."""
    log.write(json.dumps({"event": event, "pid": os.getpid(), "t_ns": time.monotonic_ns(),
                          "trial": None, **kw}) + "\n")  # fmt: skip


def _arguments(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="soak-recorder")
    for name in ("go", "out", "protocol", "speed", "trial-s", "overflow", "memory-log",
                 "trial-log", "max-gap-s", "postroll-s"):  # fmt: skip
        p.add_argument(f"--{name}", required=True)
    p.add_argument("--no-warm-up", action="store_true", help="(a recorder to be refused)")
    return p.parse_args(argv)


def record_main(argv: list[str]) -> int:
    """The recorder process (``python -m emacap.simulators.soak record``); its exit code."""
    from ...errors import EmaError

    a = _arguments(argv)
    # loaded before "ready": what a claim needs (a second recorder is refused at once),
    # and with the warm-up what a first trial needs
    from ... import devices  # noqa: F401
    from ...acquisition import monitor, session  # noqa: F401

    if not a.no_warm_up:
        _warm_up()
    log = open(a.trial_log, "a", buffering=1)  # noqa: SIM115 - lives as long as the process
    _event(log, "ready")
    if not _wait_for(Path(a.go), 600.0):
        print(f"soak-recorder: {a.go} did not appear within 600 s", file=sys.stderr)
        return 1
    go = json.loads(Path(a.go).read_text("utf-8"))
    mem = open(a.memory_log, "a", buffering=1)  # noqa: SIM115 - as long as the process
    stop = threading.Event()

    def sample_memory() -> None:
        while not stop.wait(0.5):
            mem.write(f"{time.monotonic():.3f} {rss_mb(os.getpid()):.1f}\n")

    threading.Thread(target=sample_memory, daemon=True).start()
    try:
        return _record(a, go, log)
    except EmaError as e:
        print(f"soak-recorder: {e}", file=sys.stderr)
        return 1
    except Exception as e:  # a bug, not a fault: one line, named, for the report
        print(f"soak-recorder: unexpected {type(e).__name__}: {e}", file=sys.stderr)
        return 3
    finally:
        stop.set()


def _record(a: argparse.Namespace, go: dict[str, Any], log: IO[str]) -> int:
    """Claim the session, open the device, record the trials still to do (as ``record
    --auto``): 0, or 1 if the device failed or ended."""
    from ...acquisition import AudioSettings, Protocol
    from ...acquisition.monitor import QaMonitor
    from ...acquisition.recorder import record_trial
    from ...acquisition.session import claim_session
    from ...devices import open_device

    protocol, speed = Protocol.from_file(a.protocol), float(a.speed)
    with (
        claim_session(a.out, subject="SOAK", protocol=protocol) as claim,
        open_device(go["url"], timeout=10) as dev,
    ):
        layout = dev.info.layout()
        audio = PacedAudio(SimConfig.from_dict(go["config"]), int(go["t0_ns"]), speed,
                           int(a.overflow))  # fmt: skip
        device = {"url": go["url"], "model": dev.info.model, "serial": dev.info.serial}
        session = claim.open() if claim.exists else claim.create(
            layout=layout, rate_hz=dev.info.rate_hz, device=device,
            audio=AudioSettings(audio.rate_hz, 2, 1, "soak"))  # fmt: skip
        monitor = QaMonitor(layout, dev.info.rate_hz, sync_channel=1)
        with session, _LoggedRecorder(dev, audio, taps=[monitor], frame_timeout_s=10.0, log=log,
                                      max_gap_s=float(a.max_gap_s),
                                      postroll_s=float(a.postroll_s)) as rec:  # fmt: skip
            _event(log, "armed")
            if go.get("start_at_ns"):
                _wait_for_time(go["start_at_ns"] / 1e9)
            for planned in session.todo(protocol.plan()):
                if go.get("stop_at_ns") and time.monotonic_ns() >= go["stop_at_ns"]:
                    break  # the session's planned length is reached
                r = record_trial(session, rec, planned, seconds=float(a.trial_s) / speed)
                _event(log, "stopped", trial=r.id, status=r.status)
                if rec.failure is not None or rec.ended:
                    return 1
    return 0


def _warm_up() -> None:
    """A throwaway session with one empty trial: what a first trial loads and makes the
    first time (HDF5, sync, QA; seconds on a loaded machine) is done before ``ready``,
    so the first trial begins when the harness planned it and its faults."""
    import tempfile

    from ...acquisition import AudioSettings, Protocol
    from ...acquisition.session import Session
    from ...errors import EmaError
    from ...sensors import SensorLayout

    with tempfile.TemporaryDirectory(prefix="soak-warm-") as d:
        (Path(d) / "p.txt").write_text("warm up.\n")
        s = Session.create(
            Path(d) / "s",
            subject="WARM",
            rate_hz=250.0,
            layout=SensorLayout.generic(2),
            audio=AudioSettings(48000.0, 2, 1, "x"),
        )
        with s:
            try:
                s.start_trial(
                    next(iter(s.todo(Protocol.from_file(Path(d) / "p.txt").plan())))
                ).stop("ok")
            except EmaError:
                pass  # an empty trial may be refused; what it loaded is loaded


def _wait_for(path: Path, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)  # polls a file the harness makes: the go signal
    return True


def _wait_for_time(at_s: float) -> None:
    """Until monotonic ``at_s``: when the harness planned the first trial (its faults are
    placed by it)."""
    time.sleep(max(0.0, at_s - time.monotonic()))


def rss_mb(pid: int) -> float:
    """The resident memory of process ``pid``, MB (NaN if it cannot be read)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")
