"""The soak's run: the device, the recorder processes and the faults, in their order.

Every fault that must land inside a trial waits on the recorder's trial log (the
``begin`` of the trial, written when :meth:`Recorder.begin` was called) and, for
the SIGKILL, on the trial's file growing, then on a deadline within the trial;
no fault waits a fixed time.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ..config import SimConfig
from .plan import SoakDevice, SoakPlan, SoakSource

__all__ = ["RunRecord", "analyze_saved", "run_soak"]


@dataclass
class RunRecord:
    """What the run did, for :func:`emacap.simulators.soak.report.analyze`."""

    t0_ns: int
    start_at_ns: int = 0  #: when the first trial was to begin
    served: list[tuple[int, int]] = field(default_factory=list)  #: simulator seq spans streamed
    #: injected outages by name: (name, first simulator seq, last) of the span around it
    marks: list[tuple[str, int, int]] = field(default_factory=list)
    kill: dict[str, Any] = field(default_factory=dict)
    second_recorder: dict[str, Any] = field(default_factory=dict)
    recorders: list[dict[str, Any]] = field(default_factory=list)  #: each one's exit
    wall_s: float = 0.0
    cpu_s: float = 0.0


#: Wall seconds from the device's start to the first trial's: the first recorder claims
#: the session, opens the device and creates the session meanwhile.
_LEAD_WALL_S = 3.0


class _Run:
    def __init__(self, plan: SoakPlan, out: Path) -> None:
        self.plan, self.out = plan, out
        self.session = out / "session"
        self.memlog, self.trial_log = out / "recorder-memory.txt", out / "trials.jsonl"
        self.prompts = out / "prompts.txt"
        self.prompts.write_text("".join(f"soak sentence {i + 1}.\n" for i in range(plan.trials)))
        self.started: list[subprocess.Popen[str]] = []
        self.devices: list[SoakDevice] = []

    def start_device(self) -> None:
        """The device from now (``t0``), the first trial planned ``_LEAD_WALL_S`` later."""
        self.t0 = time.monotonic_ns()
        self.start_at_ns = self.t0 + round(_LEAD_WALL_S * 1e9)
        self.cfg = self.plan.sim_config(first_trial_s=_LEAD_WALL_S * self.plan.speed)
        self.rate = self.cfg.rate_hz
        self.source = SoakSource(self.cfg)
        self.dev = SoakDevice(self.source, self.plan, t0_ns=self.t0).start()
        self.devices = [self.dev]
        self.port = self.dev.port
        self.record = RunRecord(self.t0, self.start_at_ns)

    def go(self, path: Path, first: bool = False) -> None:
        """Let the recorder waiting on ``path`` claim the session (written atomically)."""
        msg = {
            "url": f"tcp://127.0.0.1:{self.port}",
            "config": self.cfg.to_dict(),
            "t0_ns": self.t0,
            "start_at_ns": self.start_at_ns if first else None,
            "stop_at_ns": None
            if self.plan.session_s is None
            else self.t0 + round(self.plan.session_s / self.plan.speed * 1e9),
        }
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(msg), "utf-8")
        os.replace(tmp, path)

    def wait_ready(self, proc: subprocess.Popen[str]) -> None:
        """Until ``proc`` has started (imported all it needs) or ended."""
        while proc.poll() is None and not any(
            e["event"] == "ready" and e["pid"] == proc.pid for e in self.events()
        ):
            self._wait(proc, time.monotonic() + 0.01)

    def now_seq(self) -> int:
        """The simulator seq being sent now."""
        return int((time.monotonic_ns() - self.t0) * self.plan.speed * self.rate / 1e9)

    def wall_of(self, seq: int) -> float:
        """When simulator frame ``seq`` is due, monotonic s."""
        return (self.t0 + seq * 1e9 / self.rate / self.plan.speed) / 1e9

    def recorder(self, go: Path, warm_up: bool = True) -> subprocess.Popen[str]:
        """A recorder process: it starts, then claims the session once ``go`` exists
        (``warm_up``: after loading what a first trial loads)."""
        p = self.plan
        n = len(self.started)
        args = ["--go", str(go), "--out", str(self.session), "--protocol", str(self.prompts),
                "--speed", str(p.speed), "--trial-s", str(p.trial_s),
                "--overflow", str(round(p.overflow_every_s * SimConfig().audio_rate_hz)),
                "--memory-log", str(self.memlog), "--trial-log", str(self.trial_log),
                "--max-gap-s", str(p.max_gap_s), "--postroll-s", str(p.postroll_s),
                *([] if warm_up else ["--no-warm-up"])]  # fmt: skip
        # output to files: a pipe nobody reads while it runs would fill and stop it
        with (
            open(self.out / f"recorder-{n}.out", "w") as o,
            open(self.out / f"recorder-{n}.err", "w") as e,
        ):
            proc = subprocess.Popen(
                [sys.executable, "-m", "emacap.simulators.soak", "record", *args],
                stdout=o,
                stderr=e,
                text=True,
            )
        self.started.append(proc)
        return proc

    def output(self, proc: subprocess.Popen[str]) -> tuple[str, str]:
        n = self.started.index(proc)
        return tuple(  # type: ignore[return-value]
            (self.out / f"recorder-{n}.{x}").read_text("utf-8", "replace").strip()
            for x in ("out", "err")
        )

    def events(self) -> list[dict[str, Any]]:
        return read_trial_log(self.trial_log)

    def _wait(self, proc: subprocess.Popen[str], until_s: float) -> bool:
        """Until monotonic ``until_s`` or ``proc`` ends; whether it is still running."""
        try:
            proc.wait(timeout=max(0.0, until_s - time.monotonic()))
        except subprocess.TimeoutExpired:
            return True
        return False

    def open_trial(self, proc: subprocess.Popen[str], first: int) -> dict[str, Any] | None:
        """The ``begin`` of the first trial numbered ``first`` or later that ``proc`` is
        recording (begun, not yet ended); None if ``proc`` ended or the deadline passed."""
        limit = time.monotonic() + 120 + 8 * self.plan.trial_wall_s() * max(1, first)
        while time.monotonic() < limit:
            evs = self.events()
            ended = {(e["pid"], e["trial"]) for e in evs if e["event"] == "end"}
            for e in evs:
                if (
                    e["event"] == "begin"
                    and e["pid"] == proc.pid
                    and (e["trial"] or 0) >= first
                    and (e["pid"], e["trial"]) not in ended
                ):
                    return e
            if not self._wait(proc, time.monotonic() + 0.01):
                return None
        return None

    def at_fraction(self, proc: subprocess.Popen[str], begin: dict[str, Any], f: float) -> bool:
        """Until ``f`` of the trial begun at ``begin`` has been recorded; whether ``proc`` runs."""
        return self._wait(proc, begin["t_ns"] / 1e9 + f * self.plan.trial_wall_s())

    def still_open(self, begin: dict[str, Any]) -> bool:
        return not any(e["event"] == "end" and e["pid"] == begin["pid"] and
                       e["trial"] == begin["trial"] for e in self.events())  # fmt: skip

    def second_recorder(self, rec: subprocess.Popen[str], two: subprocess.Popen[str],
                        go: Path) -> None:  # fmt: skip
        """A second recorder (started, waiting for ``go``) claims the session while the
        first records a trial."""
        begin = self.open_trial(rec, self.plan.second_recorder_trial)
        if begin is None:
            self.go(go)
            self.record.second_recorder = {"error": "the first recorder recorded no trial"}
            return
        self.at_fraction(rec, begin, 0.3)
        opened = self.still_open(begin)
        self.go(go)
        err = self.out / f"recorder-{self.started.index(two)}.err"
        while two.poll() is None and not _size(err) > 0:  # its refusal, or its end
            self._wait(two, time.monotonic() + 0.01)
        refused_open = opened and self.still_open(begin)
        try:
            two.wait(timeout=120)
        except subprocess.TimeoutExpired:
            two.kill()
            two.wait()
        o, e = self.output(two)
        self.record.second_recorder = {
            "returncode": two.returncode,
            "stderr": e,
            "stdout": o,
            "during_trial": begin["trial"],
            "trial_open": refused_open,
        }

    def kill_in_trial(self, rec: subprocess.Popen[str]) -> None:
        """SIGKILL the recorder inside a trial: once the trial is begun and its file has
        grown twice after it was made (two flushes: frames are on the disk), before it
        ends (else the next trial)."""
        first = self.plan.kill_trial
        while True:
            begin = self.open_trial(rec, first)
            if begin is None:
                self.record.kill = {"error": "the recorder ended before a trial to kill it in"}
                return
            h5 = self.session / "trials" / f"{begin['trial']:04d}.h5"
            deadline = begin["t_ns"] / 1e9 + 0.8 * self.plan.trial_wall_s()
            sizes: list[int] = []
            while len(sizes) < 3 and time.monotonic() < deadline:
                size = _size(h5)
                if size > 0 and (not sizes or size != sizes[-1]):
                    sizes.append(size)
                if not self._wait(rec, time.monotonic() + 0.005):
                    break
            self.at_fraction(rec, begin, 0.4)
            if len(sizes) >= 3 and self.still_open(begin) and rec.poll() is None:
                seq = self.now_seq()
                rec.kill()
                rec.wait(30)
                self.record.kill = {
                    "trial": begin["trial"],
                    "prompt": begin.get("prompt"),
                    "seq": seq,
                    "file_bytes": _size(h5),
                    "open": self.still_open(begin),
                }
                self.record.marks.append(("SIGKILL", seq - round(self.rate * self.plan.speed), seq))
                return
            first = begin["trial"] + 1

    def restart_device(self, rec: subprocess.Popen[str]) -> None:
        """The device restarts inside a trial: away ``restart_pause_wall_s``, then its
        counter starts again at 0."""
        begin = self.open_trial(rec, self.plan.restart_trial)
        if begin is None:
            return
        self.at_fraction(rec, begin, 0.2)
        self.dev.stop()
        gone = max((b for _, b in self.dev.served), default=self.now_seq()) + 1
        back = max(
            self.now_seq() + round(self.plan.restart_pause_wall_s * self.rate * self.plan.speed),
            self.source.next_seq,
        )
        self._wait(rec, self.wall_of(back))
        self.source.restart_at(back)
        self.dev = SoakDevice(
            self.source, self.plan, port=self.port, t0_ns=self.t0, first_seq=back
        ).start()
        self.devices.append(self.dev)
        self.record.marks.append(("restart", gone, back))

    def finish(self, rec: subprocess.Popen[str]) -> None:
        budget = 60 + 4 * self.plan.trials * (self.plan.trial_wall_s() + 1.0)
        try:
            rec.wait(timeout=budget)
        except subprocess.TimeoutExpired:
            rec.kill()
            rec.wait()
        self.note_exit(rec)

    def note_exit(self, rec: subprocess.Popen[str]) -> None:
        rec.wait()
        o, e = self.output(rec)
        self.record.recorders.append(
            {"pid": rec.pid, "returncode": rec.returncode, "stderr": e[-2000:], "stdout": o}
        )

    def stop(self) -> None:
        if not self.devices:
            return
        for d in self.devices:
            d.stop()
        self.record.served = [span for d in self.devices for span in d.served]


def run_soak(plan: SoakPlan, out: str | os.PathLike[str]) -> Any:
    """Run ``plan`` into the folder ``out`` (a session ``out/session`` and logs); its
    :class:`~emacap.simulators.soak.report.SoakReport`."""
    from .report import analyze

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    started, cpu0 = time.monotonic(), _cpu_s()
    run = _Run(plan, out)
    gos = [out / f"go-{name}" for name in ("first", "second", "resume")]
    for go in gos:
        go.unlink(missing_ok=True)
    # all three start now, so none is late for its moment: each waits for its go file
    rec, two, resume = run.recorder(gos[0]), run.recorder(gos[1], False), run.recorder(gos[2])
    try:
        run.wait_ready(rec)
        run.start_device()
        run.go(gos[0], first=True)
        run.second_recorder(rec, two, gos[1])
        run.kill_in_trial(rec)
        run.go(gos[2])
        if rec.poll() is not None:
            run.note_exit(rec)
        run.restart_device(resume)
        run.finish(resume)
    finally:
        for p in run.started:
            if p.poll() is None:
                p.kill()
                p.wait()
        run.stop()
    run.record.wall_s, run.record.cpu_s = time.monotonic() - started, _cpu_s() - cpu0
    saved = {"plan": asdict(plan), "config": run.cfg.to_dict(), "record": asdict(run.record),
             "given": run.source.given}  # fmt: skip
    (out / "run.json").write_text(json.dumps(saved), "utf-8")
    return analyze(
        plan, run.cfg, run.session, run.record, run.events(), run.memlog, run.source.given
    )


def analyze_saved(out: str | os.PathLike[str]) -> Any:
    """The report of the run in the folder ``out`` again, from its ``run.json``."""
    from .report import analyze

    out = Path(out)
    saved = json.loads((out / "run.json").read_text("utf-8"))
    record = RunRecord(**saved["record"])
    record.served = [(a, b) for a, b in record.served]
    record.marks = [(n, a, b) for n, a, b in record.marks]
    return analyze(SoakPlan(**saved["plan"]), SimConfig.from_dict(saved["config"]),
                   out / "session", record, read_trial_log(out / "trials.jsonl"),
                   out / "recorder-memory.txt", saved["given"])  # fmt: skip


def read_trial_log(path: Path) -> list[dict[str, Any]]:
    """The recorder processes' trial log (a line cut by a SIGKILL is left out)."""
    try:
        text = path.read_text("utf-8")
    except OSError:
        return []
    out = []
    for line in text.splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            continue
    return out


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return -1


def _cpu_s() -> float:
    """CPU time of this process and its finished children (the recorders), s."""
    me, kids = (
        resource.getrusage(resource.RUSAGE_SELF),
        resource.getrusage(resource.RUSAGE_CHILDREN),
    )
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime
