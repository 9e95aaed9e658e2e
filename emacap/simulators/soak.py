"""A soak test of the whole recording chain, with every fault the simulator injects.

:func:`run_soak` serves the software articulograph over TCP (:class:`TcpServer`,
faster than real time by ``speed``) with sensor dropouts, a reference coming
loose, byte corruption, dropped frames, scheduled disconnects, clock drift and a
clock jump; restarts the device once (its frame counter starts again at 0);
records a protocol from it in a recorder *process* (the library's
``claim_session``, :class:`~emacap.acquisition.recorder.Recorder` and
``record_trial``, as ``emacap record --auto`` does) with the simulator's own
audio and audio overflows; starts a second recorder on the same session
mid-session; SIGKILLs the recorder mid-trial and resumes the session in a new
one. It then reads the session back and ties every frame the device sent to
what the session stored:

* frames sent against frames stored, each lost frame tied to an injected fault
  (a dropped frame, a disconnect or the restart, wire corruption, the SIGKILL,
  a counted queue drop) or listed as unexplained;
* each trial's status against its faults;
* sync error against the simulator's ground truth (``GroundTruth.audio_position``),
  in audio samples, for every trial synchronized by ``pulses``;
* head-correction error against the ground truth head frame;
* QA flags against the injected dropouts and loose sensor (recall, precision);
* the recorder's resident memory over time.

:class:`SoakReport.problems` is what broke; ``benchmarks/soak.py`` runs the long
form, ``tests/test_soak.py`` the short one. The frames on the wire are matched
to the simulator's by content (every float32 arrives exactly), so the check does
not depend on how the recorder numbers frames after a restart.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..model import AudioBlock, ChannelRole, FrameBlock
from .config import ClockJump, FaultConfig, LooseSensor, SimConfig
from .engine import EmaSimulator
from .servers import Ema1Responder, TcpServer

__all__ = ["SoakPlan", "SoakReport", "run_soak"]


@dataclass
class SoakPlan:
    """What one soak run does. Times are device seconds unless named ``wall``."""

    seed: int = 11
    trials: int = 8
    trial_s: float = 3.0  #: device seconds a trial records (then the 0.3 s post-roll)
    speed: float = 1.0  #: device time / wall time
    drift_ppm: float = 80.0
    dropout_rate: float = 2e-5
    dropped_frame_rate: float = 5e-4
    corrupt_byte_rate: float = 2e-6
    disconnect_every_s: float = 7.0  #: device seconds between scheduled drops
    loose_trial: int = 2  #: 1-based trial in which a reference comes loose
    jump_trial: int = 3  #: … in which the device clock jumps
    second_recorder_trial: int = 2  #: … during which a second recorder is started
    kill_trial: int = 4  #: … in which the recorder is SIGKILLed (then resumed)
    restart_trial: int = 6  #: … in which the device restarts
    overflow_every_s: float = 5.0  #: device seconds between audio overflows
    restart_pause_s: float = 2.0  #: device seconds the restarting device is away
    max_sync_error_samples: float = 0.5

    def sim_config(self, lead_s: float) -> SimConfig:
        """The served simulator; ``lead_s`` is when the first trial starts (device s)."""
        layout = SimConfig().layout
        refs = [c.name for c in layout if c.role is ChannelRole.REFERENCE]
        per = self.trial_s + 0.6
        faults = FaultConfig(
            dropout_rate=self.dropout_rate, dropped_frame_rate=self.dropped_frame_rate,
            corrupt_byte_rate=self.corrupt_byte_rate, disconnect_every_s=None,
            loose_sensor=LooseSensor(refs[-1], lead_s + (self.loose_trial - 1) * per + 1.0, 4.0),
            clock_jump=ClockJump(lead_s + (self.jump_trial - 1) * per + 1.5, 7.3))
        return SimConfig(seed=self.seed, keep_truth=False, clock_drift_ppm=self.drift_ppm,
                         audio_speech=False, faults=faults)  # fmt: skip


# --- the device: a TCP server with a scaled clock, a restart and its outages ------------
class _ScaledResponder(Ema1Responder):
    """An EMA1 responder whose device clock runs ``speed`` times the wall clock: it paces
    a view of the source at ``speed`` times its rate and tells the host the real rate."""

    def __init__(self, source: _Source, speed: float, serial: str) -> None:
        super().__init__(_Paced(source, speed), serial=serial)  # type: ignore[arg-type]
        self.real_rate_hz = source.rate_hz

    def info(self) -> dict[str, Any]:
        return {**super().info(), "rate_hz": float(self.real_rate_hz)}


class _Paced:
    """The source as the responder paces it: ``speed`` times its frame rate."""

    def __init__(self, source: _Source, speed: float) -> None:
        self.source, self.layout, self.config = source, source.layout, source.config
        self.rate_hz = source.rate_hz * speed

    def next_frames(self, n: int) -> FrameBlock:
        return self.source.next_frames(n)


class _Source:
    """The one simulator behind every server of a run: counts what it hands out, and
    numbers it from the last restart (a restarted device's counter starts at 0)."""

    def __init__(self, cfg: SimConfig) -> None:
        self.sim = EmaSimulator(cfg)
        self.config, self.layout, self.rate_hz = cfg, self.sim.layout, self.sim.rate_hz
        self.given = 0  #: frames (delivered, not dropped) handed out so far
        self.base_seq = 0  #: seq of the restart: what this device numbers 0
        self.lock = threading.Lock()

    def next_frames(self, n: int) -> FrameBlock:
        with self.lock:
            b = self.sim.next_frames(n)
            self.given += n
            if self.base_seq:
                b.seq = b.seq - self.base_seq
                b.device_time_ns = b.device_time_ns - round(self.base_seq * 1e9 / self.rate_hz)
            return b

    def skip_to(self, seq: int) -> None:
        """Leave out the frames of a device that is away, up to ``seq``; restart there."""
        with self.lock:
            while True:
                b = self.sim.next_frames(1)
                self.given += 1
                if int(b.seq[-1]) >= seq - 1:
                    break
            self.base_seq = seq


class _Device(TcpServer):
    """:class:`TcpServer` on the scaled clock, noting the seq spans no host was served."""

    def __init__(self, source: _Source, plan: SoakPlan, port: int = 0, t0_ns: int = 0,
                 first_seq: int = 0) -> None:  # fmt: skip
        super().__init__(source, port=port)  # type: ignore[arg-type]
        self.responder = _ScaledResponder(source, plan.speed, f"SIM-{plan.seed:04d}")
        self.t0_ns, self.first_seq, self.plan = t0_ns, first_seq, plan
        self.disconnect_every_s = plan.disconnect_every_s / plan.speed
        self.served: list[tuple[int, int]] = []  #: (first, last) source seq per connection

    def start(self) -> _Device:
        self._bind()
        self.responder.prefetch()
        self.responder.start_rendering()
        # the device clock: frame k (of the source) at t0 + k / rate / speed
        self.responder.start_ns = self.t0_ns + round(self.first_seq * 1e9 /
                                                     self.responder.sim.rate_hz)
        self._thread = threading.Thread(target=self._run, name="SoakDevice", daemon=True)
        self._thread.start()
        return self

    def _serve(self, link: Any) -> bool:
        first = self.first_seq + self.responder.made
        try:
            return super()._serve(link)
        finally:
            self.served.append((first, self.first_seq + self.responder.made - 1))


# --- the recorder's audio: the simulator's, on the device's scaled clock -----------------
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
            time.sleep(0.002)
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


def _record_main(argv: list[str]) -> int:
    """The recorder process: ``emacap record --auto`` through the library, with PacedAudio."""
    from ..acquisition import AudioSettings, Protocol
    from ..acquisition.monitor import QaMonitor
    from ..acquisition.recorder import Recorder, record_trial
    from ..acquisition.session import claim_session
    from ..devices import open_device
    from ..errors import EmaError

    p = argparse.ArgumentParser(prog="soak-recorder")
    for name in ("url", "out", "protocol", "config", "t0-ns", "speed", "trial-s", "overflow",
                 "memory-log"):
        p.add_argument(f"--{name}", required=True)
    a = p.parse_args(argv)
    cfg = SimConfig.from_dict(json.loads(a.config))
    protocol = Protocol.from_file(a.protocol)
    speed = float(a.speed)
    mem = open(a.memory_log, "a", buffering=1)  # noqa: SIM115 - lives as long as the process
    stop = threading.Event()

    def sample_memory() -> None:
        while not stop.wait(0.5):
            mem.write(f"{time.monotonic():.3f} {_rss_mb(os.getpid()):.1f}\n")

    threading.Thread(target=sample_memory, daemon=True).start()
    try:
        with claim_session(a.out, subject="SOAK", protocol=protocol) as claim, \
                open_device(a.url, timeout=10) as dev:
            layout = dev.info.layout()
            audio = PacedAudio(cfg, int(a.t0_ns), speed, int(a.overflow))
            settings = AudioSettings(audio.rate_hz, 2, 1, "soak")
            session = claim.open() if claim.exists else claim.create(
                layout=layout, rate_hz=dev.info.rate_hz, audio=settings,
                device={"url": a.url, "model": dev.info.model, "serial": dev.info.serial})
            with session:
                monitor = QaMonitor(layout, dev.info.rate_hz, sync_channel=1)
                with Recorder(dev, audio, taps=[monitor], frame_timeout_s=10.0) as rec:
                    for planned in session.todo(protocol.plan()):
                        r = record_trial(session, rec, planned, seconds=float(a.trial_s) / speed)
                        print(json.dumps({"trial": r.id, "status": r.status}), flush=True)
                        if rec.failure is not None or rec.ended:
                            return 1
    except EmaError as e:
        print(f"soak-recorder: {e}", file=sys.stderr)
        return 1
    except Exception as e:  # a bug, not a fault: one line, named, for the report
        print(f"soak-recorder: unexpected {type(e).__name__}: {e}", file=sys.stderr)
        return 3
    finally:
        stop.set()
    return 0


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


# --- the run --------------------------------------------------------------------------
@dataclass
class TrialCheck:
    """One trial of the session against what was injected during it."""

    id: int
    status: str
    expected_status: str
    faults: list[str]
    frames_sent: int
    frames_stored: int
    lost: dict[str, int] = field(default_factory=dict)  #: lost frames by the fault that explains them
    sync_method: str | None = None
    sync_max_error_samples: float | None = None
    head_error_mm: float | None = None
    qa_flags: list[str] = field(default_factory=list)


@dataclass
class SoakReport:
    plan: dict[str, Any]
    wall_s: float
    trials: list[TrialCheck]
    second_recorder: dict[str, Any]
    memory_mb: list[tuple[float, float]]
    qa_recall: float
    qa_precision: float
    problems: list[str]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def summary(self) -> str:
        sent = sum(t.frames_sent for t in self.trials)
        stored = sum(t.frames_stored for t in self.trials)
        lost: dict[str, int] = {}
        for t in self.trials:
            for k, v in t.lost.items():
                lost[k] = lost.get(k, 0) + v
        sync = [t.sync_max_error_samples for t in self.trials if t.sync_max_error_samples is not None]
        head = [t.head_error_mm for t in self.trials if t.head_error_mm is not None]
        mem = [m for _, m in self.memory_mb]
        lines = [f"soak: {len(self.trials)} trials in {self.wall_s:.0f} s wall "
                 f"(speed {self.plan['speed']:g}x); frames sent {sent}, stored {stored}, lost "
                 + (", ".join(f"{k} {v}" for k, v in sorted(lost.items())) or "none"),
                 f"  sync max error (pulses trials): {max(sync):.4f} samples" if sync else
                 "  sync: no trial synchronized by pulses",
                 f"  head correction error: max {max(head):.3f} mm" if head else "",
                 f"  QA flags: recall {self.qa_recall:.2f}, precision {self.qa_precision:.2f}",
                 f"  recorder memory: {min(mem):.0f}..{max(mem):.0f} MB over {len(mem)} samples"
                 if mem else "  recorder memory: not sampled"]
        lines += [f"  trial {t.id}: {t.status} (expected {t.expected_status}); faults "
                  f"{', '.join(t.faults) or 'none'}; lost {t.lost or 0}; sync {t.sync_method}"
                  for t in self.trials]
        lines += [f"  PROBLEM: {p}" for p in self.problems]
        return "\n".join(x for x in lines if x)


def run_soak(plan: SoakPlan, out: str | os.PathLike[str]) -> SoakReport:
    """Run ``plan`` into the folder ``out`` (a session ``out/session`` and logs)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    session_dir, memlog = out / "session", out / "recorder-memory.txt"
    prompts = out / "prompts.txt"
    prompts.write_text("".join(f"soak sentence {i + 1}.\n" for i in range(plan.trials)))
    lead_s = 1.0
    cfg = plan.sim_config(lead_s)
    source = _Source(cfg)
    t0 = time.monotonic_ns()
    started = time.monotonic()
    rate = cfg.rate_hz
    dev = _Device(source, plan, t0_ns=t0).start()
    servers = [dev]
    events: list[tuple[str, int, int]] = []  # (fault, first source seq, last source seq)
    port = dev.port

    def now_seq() -> int:
        return int((time.monotonic_ns() - t0) * plan.speed * rate / 1e9)

    def recorder() -> subprocess.Popen[str]:
        args = ["--url", f"tcp://127.0.0.1:{port}", "--out", str(session_dir),
                "--protocol", str(prompts), "--config", json.dumps(cfg.to_dict()),
                "--t0-ns", str(t0), "--speed", str(plan.speed), "--trial-s", str(plan.trial_s),
                "--overflow", str(round(plan.overflow_every_s * cfg.audio_rate_hz)),
                "--memory-log", str(memlog)]  # fmt: skip
        return subprocess.Popen([sys.executable, "-m", "emacap.simulators.soak", "record", *args],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def wait_recording(trial: int) -> None:
        """Until trial ``trial`` (or a later one) is recording: the session's manifest."""
        limit = time.monotonic() + 120 + 4 * trial * (plan.trial_s + 1.0) / plan.speed
        while time.monotonic() < limit and rec.poll() is None:
            try:
                m = json.loads((session_dir / "session.json").read_text("utf-8"))
            except (OSError, ValueError):
                m = {"trials": []}
            if any(t["id"] >= trial and t["status"] == "recording" for t in m["trials"]):
                return
            time.sleep(0.02)

    second: dict[str, Any] = {}
    budget = 60 + 4 * plan.trials * (plan.trial_s + 1.0) / plan.speed
    try:
        rec = recorder()
        # a second recorder on the same session, during trial 2
        wait_recording(plan.second_recorder_trial)
        time.sleep(0.5 * plan.trial_s / plan.speed)
        two = recorder()
        try:
            o, e = two.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            two.kill()
            o, e = two.communicate()
        second = {"returncode": two.returncode, "stderr": e.strip(), "stdout": o.strip()}
        # SIGKILL mid-trial, then resume
        wait_recording(plan.kill_trial)
        time.sleep(0.6 * plan.trial_s / plan.speed)
        kill_at = now_seq()
        rec.kill()
        rec.wait(30)
        events.append(("SIGKILL", kill_at - round(0.5 * rate), kill_at + round(5 * rate)))
        rec = recorder()
        # the device restarts during its trial
        wait_recording(plan.restart_trial)
        time.sleep(0.5 * plan.trial_s / plan.speed)
        dev.stop()
        gone = source.given
        back = now_seq() + round(plan.restart_pause_s * rate)
        while now_seq() < back:
            time.sleep(0.01)
        events.append(("restart", gone - round(1.5 * rate), back + round(0.5 * rate)))
        source.skip_to(back)
        dev = _Device(source, plan, port=port, t0_ns=t0, first_seq=back)
        dev.start()
        servers.append(dev)
        deadline = time.monotonic() + budget
        rc = None
        while rc is None and time.monotonic() < deadline:
            try:
                rc = rec.wait(timeout=1.0)
            except subprocess.TimeoutExpired:
                pass
        if rc is None:
            rec.kill()
            rec.wait()
    finally:
        for s in servers:
            s.stop()
    served = [span for s in servers for span in s.served]
    wall = time.monotonic() - started
    return _analyze(plan, cfg, session_dir, served, events, source, second, memlog, wall)


def _analyze(plan: SoakPlan, cfg: SimConfig, session_dir: Path, served: list[tuple[int, int]],
             events: list[tuple[str, int, int]], source: _Source, second: dict[str, Any],
             memlog: Path, wall: float) -> SoakReport:  # fmt: skip
    from ..acquisition.storage import read_trial_file
    from ..clock_model import ClockModel

    problems: list[str] = []
    truth_sim = EmaSimulator(cfg.replace(keep_truth=True))
    ref = truth_sim.next_frames(source.given)
    truth = truth_sim.truth
    keys = {_key(ref.positions[i]): i for i in range(len(ref))}
    made = int(ref.seq[-1]) + 1 if len(ref) else 0
    # outages: the seq spans between served connections
    outages = []
    prev = -1
    for first, last in sorted(served):
        if first > prev + 1:
            outages.append((prev + 1, first - 1))
        prev = max(prev, last)
    outages.append((prev + 1, made))
    fault_events = list(truth.events)
    manifest = json.loads((session_dir / "session.json").read_text("utf-8"))
    checks: list[TrialCheck] = []
    tp = fp = fn = 0
    for t in manifest["trials"]:
        h5 = session_dir / "trials" / f"{t['name']}.h5"
        if not h5.is_file():
            problems.append(f"trial {t['id']}: no trial file ({t['status']})")
            continue
        data = read_trial_file(h5)
        fb = data.frames
        valid = ~np.isnan(fb.positions).all(axis=(1, 2))
        idx = np.array([keys.get(_key(fb.positions[i]), -1) for i in np.flatnonzero(valid)])
        unknown = int((idx < 0).sum())
        if unknown:
            problems.append(f"trial {t['id']}: {unknown} stored frames the device never sent")
        idx = idx[idx >= 0]
        if not len(idx):
            problems.append(f"trial {t['id']}: no frame of the device stored")
            continue
        src = ref.seq[idx]
        lo, hi = int(src.min()), int(src.max())
        in_span = (ref.seq >= lo) & (ref.seq <= hi)
        sent = int(in_span.sum())
        stored_set = set(src.tolist())
        lost: dict[str, int] = {}
        missing_delivered = [int(s) for s in ref.seq[in_span] if int(s) not in stored_set]
        dropped_at_source = (hi - lo + 1) - sent
        if dropped_at_source:
            lost["dropped frame (device)"] = dropped_at_source
        kinds = []
        for s in missing_delivered:
            why = _why(s, outages, events, missing_delivered, cfg, t)
            lost[why] = lost.get(why, 0) + 1
        faults = _faults_in(lo, hi, outages, events, fault_events, cfg, ref)
        kinds = sorted({f.split(":")[0] for f in faults})
        if "unexplained" in lost:
            problems.append(f"trial {t['id']}: {lost['unexplained']} frames lost that no fault "
                            "explains")
        expected = _expected_status(t, faults, plan, cfg)
        if t["status"] != expected:
            problems.append(f"trial {t['id']}: status {t['status']}, expected {expected} for "
                            f"faults {', '.join(faults) or 'none'}")
        check = TrialCheck(t["id"], t["status"], expected, faults, sent + dropped_at_source,
                           len(idx), lost)
        # sync against the ground truth
        sync = (t.get("sync") or {})
        method = (sync.get("quality") or {}).get("method")
        check.sync_method = method
        if sync.get("model") and data.audio_blocks:
            model = ClockModel.from_dict(sync["model"])
            stored_seq = fb.seq[valid][: len(src)] if unknown == 0 else None
            if stored_seq is not None:
                pos = np.asarray(model.position(stored_seq), np.float64)
                first = data.audio_blocks[0].first_sample
                err = np.abs(pos + first - truth.audio_position[idx])
                check.sync_max_error_samples = float(np.nanmax(err))
                if method == "pulses" and check.sync_max_error_samples > plan.max_sync_error_samples:
                    problems.append(f"trial {t['id']}: sync error {check.sync_max_error_samples:.3f} "
                                    f"samples > {plan.max_sync_error_samples} (flagged pulses)")
        if unknown == 0:
            check.head_error_mm = _head_error(data, truth, idx)
        # QA flags against what was injected
        qa = t.get("qa") or {}
        flags = sorted({_qa_kind(i) for i in qa.get("issues", [])} |
                       ({"loose"} if qa.get("loose_sensor") else set()))  # fmt: skip
        check.qa_flags = flags
        injected = {k for k in kinds if k in ("loose", "dropout")}
        tp += len(injected & set(flags))
        fn += len(injected - set(flags))
        fp += len(set(flags) & {"loose", "dropout"} - injected)
        checks.append(check)
    if not second or second.get("returncode") == 0:
        problems.append(f"second recorder: was not refused ({second})")
    elif len(second.get("stderr", "").splitlines()) != 1:
        problems.append(f"second recorder: refusal not one line: {second.get('stderr')!r}")
    memory = _memory(memlog)
    if len(memory) >= 8:
        m = np.array([v for _, v in memory])
        q = len(m) // 4
        growth = float(np.median(m[-q:]) - np.median(m[q:2 * q]))
        if growth > 50:
            problems.append(f"recorder memory grew {growth:.0f} MB over the run")
    recall = tp / (tp + fn) if tp + fn else 1.0
    precision = tp / (tp + fp) if tp + fp else 1.0
    return SoakReport(asdict(plan), wall, checks, second, memory, recall, precision, problems)


def _key(p: np.ndarray) -> int:
    return hash(np.ascontiguousarray(p, np.float32).tobytes())


def _why(s: int, outages: list[tuple[int, int]], events: list[tuple[str, int, int]],
         missing: list[int], cfg: SimConfig, trial: dict[str, Any]) -> str:  # fmt: skip
    slack = round(0.1 * cfg.rate_hz)
    for a, b in outages:
        if a - slack <= s <= b + slack:
            return "disconnect"
    for name, a, b in events:
        if a <= s <= b:
            return name
    if cfg.faults.corrupt_byte_rate:
        return "wire corruption"
    if (trial.get("counts") or {}).get("dropped"):
        return "queue drop (counted)"
    return "unexplained"


def _faults_in(lo: int, hi: int, outages: list[tuple[int, int]], events: list[tuple[str, int, int]],
               fault_events: list[Any], cfg: SimConfig, ref: FrameBlock) -> list[str]:  # fmt: skip
    out = [f"disconnect:{a}..{b}" for a, b in outages if a <= hi and b >= lo]
    out += [f"{n}:{a}..{b}" for n, a, b in events if a <= hi and b >= lo]
    for e in fault_events:
        d = e.to_dict()
        seq = int(d.get("seq", d.get("start_seq", -1)))
        if lo <= seq <= hi:
            kind = str(d.get("kind", "fault"))
            kind = "loose" if "loose" in kind else "dropout" if "dropout" in kind else kind
            out.append(f"{kind}:{seq}")
    return out


def _expected_status(t: dict[str, Any], faults: list[str], plan: SoakPlan, cfg: SimConfig) -> str:
    kinds = {f.split(":")[0] for f in faults}
    if "SIGKILL" in kinds and t["status"] in ("recovered", "interrupted"):
        return t["status"]
    if "SIGKILL" in kinds:
        return "recovered"
    longest = 0
    for f in faults:
        if f.startswith(("disconnect:", "restart:")):
            a, b = (int(x) for x in f.split(":")[1].split(".."))
            longest = max(longest, b - a + 1)
    if longest / cfg.rate_hz > 0.5:  # the recorder's max_gap_s
        return "interrupted"
    return "ok"


def _qa_kind(issue: Any) -> str:
    text = json.dumps(issue).lower()
    if "loose" in text or "rigid" in text:
        return "loose"
    if "lost" in text or "valid" in text or "dropout" in text or "nan" in text:
        return "dropout"
    return "other"


def _head_error(data: Any, truth: Any, idx: np.ndarray) -> float | None:
    """Max distance (mm) of the head-corrected articulators from the truth, after taking
    out the one rigid transform between the two head frames (a trial's own reference)."""
    try:
        from ..calibration.session import calibrate_session
        from ..model import Recording

        rec = Recording(layout=data.layout, frames=data.frames, rate_hz=data.rate_hz,
                        info=data.info)
        # the trial is its own calibration (as emacap.api.head_correct without a session's)
        hc = calibrate_session(rec, list(rec.layout.references), duration_s=1.0).correct(rec)
    except Exception:
        return None
    valid = ~np.isnan(data.frames.positions).all(axis=(1, 2))
    got = hc.frames.positions[valid][: len(idx)].astype(np.float64)
    want = truth.positions_head[idx].astype(np.float64)
    arts = [i for i, c in enumerate(data.layout) if c.role is ChannelRole.ARTICULATOR]
    g, w = got[:, arts].reshape(-1, 3), want[:, arts].reshape(-1, 3)
    ok = np.isfinite(g).all(axis=1) & np.isfinite(w).all(axis=1)
    if ok.sum() < 10:
        return None
    w, g = w[ok], g[ok]
    wc, gc = w.mean(axis=0), g.mean(axis=0)
    u, _, vt = np.linalg.svd((w - wc).T @ (g - gc))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return float(np.max(np.linalg.norm((w - wc) @ r.T + gc - g, axis=1)))


def _memory(path: Path) -> list[tuple[float, float]]:
    if not path.is_file():
        return []
    rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
    return [(float(a), float(b)) for a, b in rows]


if __name__ == "__main__":
    if sys.argv[1:2] == ["record"]:
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        sys.exit(_record_main(sys.argv[2:]))
    sys.exit(f"usage: python -m emacap.simulators.soak record ...: the soak's recorder "
             f"process ({sys.argv[1:2]})")
