"""The live recording pipeline as ``emacap record`` runs it, beside the device's own cost.

Subject (what ``record --auto`` runs on ``sim://``): the simulator as a device
(16 ch × 250 Hz, paced in real time) with its own 48 kHz stereo audio
(``SimAudio``), into :class:`~emacap.acquisition.recorder.Recorder` (device
reader and audio threads, the bounded queue, the writer with its pre-roll
ring) with the QA monitor (:class:`~emacap.acquisition.monitor.QaMonitor`, a
tap with its own thread), writing one trial of a session
(``ActiveTrial``: HDF5 SWMR, gap filling, flushes every 0.25 s), then
stopping it (finalize: read back, sync, QA, the ``.pos`` + ``.wav`` copies,
sha256), as :func:`~emacap.acquisition.recorder.record_trial` does.

Three runs, each a child process of its own (unpinned), for ``--seconds`` of
device time (default 60):

* ``device``: the same simulator and audio read the way the recorder reads
  them (a reader thread with the recorder's 20 ms batching, an audio thread)
  by a null consumer: the device's own cost, the baseline;
* ``store``: the recorder into the session trial with no tap: the cost of
  receiving and storing the frames (the floor of the pipeline);
* ``record``: the recorder with the QA monitor into the session trial: what
  users run.

For each: CPU seconds per device second while recording, as % of one core
(the trial's live part; the finalize's CPU is given apart), wall time, peak
RSS (``os.wait4``), and the CPU of each thread (``/proc/self/task``). The
pipeline's cost is ``record`` minus ``device`` (goal ≤ 2 % of one core); the
floor is ``store`` minus ``device``. All three run once quiet and once beside
a busy loop (``python3 -c 'while 1: pass'``) on the other core.
``--before DIR`` runs the same three from another checkout's ``emacap``
(e.g. ``git archive`` of an older commit) in the same rounds, interleaved.
``--batch-s S`` gives the recorder (and the null consumer) another
``batch_s`` than ``record``'s 20 ms: how often the reader reads a slow device
and the writer writes.

``--sweep`` adds the highest-rate check: ``replay://`` of a pre-rendered trial
with its audio at K times real time (K = 25 … 800) through the recorder into
a session trial, beside one thread that reads and writes the same trial itself;
the highest K with nothing dropped is the sustained multiple of real time
(goal ≥ 100×).

Run: ``.venv/bin/python -m benchmarks bench_acquisition_pipeline [--seconds S] [--batch-s S]
[--repeat N] [--before DIR] [--sweep]``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a file (a worker): the repository's benchmarks, last,
    sys.path.append(str(Path(__file__).resolve().parents[1]))  # so --before's emacap is first

from benchmarks._runs import Run, rounds, spread

SPEEDS = (25, 50, 100, 200, 400, 800)
MODES = ("device", "store", "record")
GOAL_PCT = 2.0  #: the pipeline with its QA monitor, % of one core, the device's own cost apart
WARMUP_S = 2.0  #: the recorder runs this long before the trial begins (its pre-roll fills)
BATCH_S, POLL_S = 0.02, 0.05  #: how the recorder reads (Recorder's batch_s and poll_s defaults)


# --- the real-time runs: one worker process each ------------------------------
def _thread_cpu() -> dict[str, float]:
    """CPU seconds of each thread of this process so far, by thread name (Linux ``/proc``)."""
    names = {t.native_id: t.name for t in threading.enumerate()}
    tick = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            stat = Path(f"/proc/self/task/{tid}/stat").read_text()
        except OSError:  # the thread ended meanwhile
            continue
        fields = stat[stat.rindex(")") + 2:].split()  # utime, stime: fields 14, 15
        name = names.get(int(tid), "other")
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


def _null_consumer(dev: Any, audio: Any, stop: threading.Event,
                   batch_s: float) -> list[threading.Thread]:
    """Read ``dev`` and ``audio`` as the recorder's reader and audio threads do; keep nothing."""
    batch = batch_s * dev.info.rate_hz

    def frames() -> None:
        while not stop.is_set():
            t = time.monotonic()
            block = dev.read(timeout=POLL_S)
            if block is not None and len(block) < batch:
                stop.wait(batch_s - (time.monotonic() - t))

    def sound() -> None:
        audio.start()
        while not stop.is_set():
            audio.read(timeout=POLL_S)

    threads = [threading.Thread(target=frames, name="emacap-read_device", daemon=True),
               threading.Thread(target=sound, name="emacap-read_audio", daemon=True)]
    for t in threads:
        t.start()
    return threads


def _meter(obj: Any, meter: list[float], names: tuple[str, ...] = ("read",)) -> None:
    """Add the CPU time of the thread calling ``obj``'s methods ``names`` inside them to
    ``meter[0]`` (one thread per meter): the device's own cost (rendering, pacing), or
    the storage's, measured in the run itself."""
    for name in names:
        method = getattr(obj, name)

        def metered(*args: Any, _method: Any = method, **kw: Any) -> Any:
            t = time.thread_time()
            try:
                return _method(*args, **kw)
            finally:
                meter[0] += time.thread_time() - t

        setattr(obj, name, metered)


def _window(dev: Any, seconds: float, wait: Any, meters: dict[str, list[float]]) -> dict[str, Any]:
    """Let the pipeline run ``seconds`` (``wait(seconds)``): CPU, wall, threads, device time,
    and the CPU inside the metered calls (``meters``: the device's and the audio's reads,
    the storage's writes)."""
    frames0, th0 = dev.frames_made, _thread_cpu()
    m0 = {k: m[0] for k, m in meters.items()}
    w0, c0 = time.perf_counter(), time.process_time()
    wait(seconds)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    th = _thread_cpu()
    device_s = (dev.frames_made - frames0) / dev.info.rate_hz
    inside = {k: m[0] - m0[k] for k, m in meters.items()}
    return {"wall_s": wall, "cpu_s": cpu, "device_s": device_s,
            "device_cpu_s": inside["device"] + inside["audio"],
            "storage_cpu_s": inside.get("storage", 0.0),
            "threads": {k: v - th0.get(k, 0.0) for k, v in th.items()}}


def _worker(mode: str, seconds: float, batch_s: float = BATCH_S) -> dict[str, Any]:
    """One real-time run of ``mode`` (see the module docstring) on ``sim://``."""
    from emacap.acquisition import AudioSettings, Session
    from emacap.acquisition.device_audio import device_audio
    from emacap.acquisition.monitor import QaMonitor
    from emacap.acquisition.recorder import Recorder
    from emacap.devices import open_device

    with open_device("sim://") as dev, tempfile.TemporaryDirectory(prefix="emacap-bench-") as tmp:
        layout, rate, audio = dev.info.layout(), dev.info.rate_hz, device_audio(dev)
        assert audio is not None
        meters = {"device": [0.0], "audio": [0.0]}  # one per thread: no lock needed
        _meter(dev, meters["device"])
        _meter(audio, meters["audio"])
        if mode == "device":
            stop = threading.Event()
            threads = _null_consumer(dev, audio, stop, batch_s)
            time.sleep(WARMUP_S)
            out = _window(dev, seconds, time.sleep, meters)
            stop.set()
            for t in threads:
                t.join()
            return out
        settings = AudioSettings(audio.rate_hz, audio.channels, 1, "sim")
        session = Session.create(Path(tmp) / "s", subject="bench", rate_hz=rate, layout=layout,
                                 audio=settings)  # fmt: skip
        monitor = QaMonitor(layout, rate, sync_channel=1) if mode == "record" else None
        taps = [monitor] if monitor else []
        with session, Recorder(dev, audio, taps=taps, batch_s=batch_s) as rec:
            time.sleep(WARMUP_S)  # as between two prompts
            trial = session.start_trial("bench")
            meters["storage"] = [0.0]  # the writer thread's calls of the trial
            _meter(trial, meters["storage"], ("write_frames", "write_audio", "flush_if_due"))
            rec.begin(trial)
            out = _window(dev, seconds, rec.wait, meters)
            stats = rec.end()
            c0 = time.process_time()
            record = trial.stop()
            out["finalize_cpu_s"] = time.process_time() - c0
            out.update(frames=stats.frames, dropped=sum(stats.dropped.values()),
                       files=sorted(f["path"] for f in record.files))
        if monitor is not None:
            out.update(monitor_frames=monitor.snapshot().frames, warnings=len(monitor.warnings()),
                       monitor_dropped=monitor.dropped.frame_blocks + monitor.dropped.audio_blocks)
        return out


def _pct(run: Run, key: str = "cpu_s") -> float:
    return 100.0 * run.report[key] / run.report["device_s"]


def _own(run: Run) -> float:
    """The run's CPU less the device's own (inside its reads), % of a core."""
    return _pct(run) - _pct(run, "device_cpu_s")


def _row(label: str, runs: list[Run]) -> tuple[float, float]:
    pct, own = spread([_pct(r) for r in runs]), spread([_own(r) for r in runs])
    dev = spread([_pct(r, "device_cpu_s") for r in runs])
    wall = spread([r.report["wall_s"] for r in runs])
    rss = spread([r.rss_mb for r in runs])
    threads: dict[str, list[float]] = {}
    for r in runs:
        for k, v in r.report["threads"].items():
            threads.setdefault(k, []).append(100.0 * v / r.report["device_s"])
    parts = ", ".join(f"{k.removeprefix('emacap-')} {spread(v)[1]:.2f}"
                      for k, v in sorted(threads.items()) if spread(v)[1] >= 0.05)
    extra = ""
    if "finalize_cpu_s" in runs[0].report:
        fin = spread([r.report["finalize_cpu_s"] for r in runs])
        extra = (f"; finalize CPU {fin[1]:.2f} s; frames {runs[0].report['frames']}, "
                 f"dropped {runs[0].report['dropped']}")
    if "monitor_frames" in runs[0].report:
        r0 = runs[0].report
        extra += (f"; monitor saw {r0['monitor_frames']} frames, dropped "
                  f"{r0['monitor_dropped']} blocks, {r0['warnings']} warnings")
    store = spread([_pct(r, "storage_cpu_s") for r in runs])
    print(f"  {label:<15} CPU min {pct[0]:5.2f} % med {pct[1]:5.2f} % of a core, of which the "
          f"device's reads {dev[1]:.2f} %, the rest min {own[0]:.2f} % med {own[1]:.2f} % "
          f"(the trial's writes {store[1]:.2f} % of it); "
          f"wall {wall[1]:5.1f} s for {runs[0].report['device_s']:.1f} s of device time; "
          f"peak RSS {rss[1]:4.0f} MB{extra}")
    print(f"  {'':<15} threads (% of a core, median): {parts}")
    return own


def _realtime(args: argparse.Namespace) -> int:
    trees: dict[str, str | None] = {"": None}
    if args.before:
        trees[" (before)"] = str(Path(args.before).resolve())
    cmds: dict[str, list[str]] = {}
    for tag, tree in trees.items():
        for mode in MODES:
            cmds[mode + tag] = [sys.executable, str(Path(__file__).resolve()), "--worker", mode,
                                "--seconds", str(args.seconds), "--batch-s", str(args.batch_s),
                                *(["--tree", tree] if tree else [])]  # fmt: skip
    print(f"sim:// 16 ch x 250 Hz + 48 kHz stereo, Recorder(batch_s={args.batch_s:g}), "
          f"{args.seconds:g} s of device time per run, "
          f"{args.repeat} run(s) each, interleaved, each in its own process, unpinned")
    status = 0
    for label, runs in rounds(cmds, args.repeat):
        for tag in trees:
            own = {m: _row(m + tag, runs[m + tag]) for m in MODES}
            pipeline, floor = own["record"], own["store"]
            print(f"  => pipeline{tag} (record less the device's reads) min {pipeline[0]:.2f} % "
                  f"med {pipeline[1]:.2f} % of a core (goal <= {GOAL_PCT:g} %); floor (store "
                  f"less the device's reads) {floor[0]:.2f} / {floor[1]:.2f} %; the monitor "
                  f"(record - store) {pipeline[1] - floor[1]:.2f} %; pipeline / floor "
                  f"{pipeline[1] / floor[1]:.2f}x (median); a null consumer of the device "
                  f"{own['device'][1]:.2f} % beside its reads")
            if label == "quiet" and not tag and pipeline[1] > GOAL_PCT:
                status = 1
    return status


def _render(folder: Path, seconds: float) -> Path:
    from emacap.formats import write_recording
    from emacap.simulators import SimConfig, simulate_trial

    rec, _ = simulate_trial(SimConfig(seed=1), seconds)
    path = folder / "src.pos"
    write_recording(path, rec)
    return path


def _session(folder: Path, name: str, dev: Any) -> Any:
    from emacap.acquisition import AudioSettings, Session
    from emacap.model import SensorLayout

    return Session.create(folder / name, subject="bench", rate_hz=dev.info.rate_hz,
                          layout=SensorLayout.generic(dev.info.n_channels),
                          audio=AudioSettings(48000.0, 2, 1))  # fmt: skip


def _pipeline(src: Path, folder: Path, name: str, speed: float) -> dict[str, Any]:
    from emacap.acquisition.device_audio import ReplayAudio
    from emacap.acquisition.recorder import Recorder
    from emacap.devices import open_device

    with open_device(f"replay://{src}?speed={speed}") as dev, _session(folder, name, dev) as s:
        trial = s.start_trial("bench")
        rec = Recorder(dev, ReplayAudio(dev), preroll_s=0.0, postroll_s=0.0)
        n = len(dev.replayer.frames)
        rec.begin(trial, frames=n)
        w0, c0 = time.perf_counter(), time.process_time()
        with rec:
            rec.wait()
            # the audio thread may still hold the last blocks: wait for it to be played
            while not dev.replayer.audio_done:
                time.sleep(0.01)
            time.sleep(0.1)
            stats = rec.end(postroll=False)
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        trial.stop()
        return {"wall": wall, "cpu": cpu, "frames": stats.frames, "span": stats.span, "n": n,
                "dropped": sum(stats.dropped.values()), "peak": dict(rec.peak)}


def _baseline(src: Path, folder: Path, name: str, speed: float) -> dict[str, Any]:
    from emacap.devices import open_device

    with open_device(f"replay://{src}?speed={speed}") as dev, _session(folder, name, dev) as s:
        trial = s.start_trial("bench")
        frames = 0
        w0, c0 = time.perf_counter(), time.process_time()
        while not (dev.ended and dev.replayer.audio_done):
            block = dev.read(timeout=0.005)
            if block is not None:
                trial.write_frames(block)
                frames += len(block)
            while (a := dev.read_audio(timeout=0)) is not None:
                trial.write_audio(a)
            trial.flush_if_due()
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        trial.stop()
        return {"wall": wall, "cpu": cpu, "frames": frames}


def _sweep(args: argparse.Namespace) -> int:
    """The highest rate: ``replay://`` at K times real time (see the module docstring)."""
    status = 0
    with tempfile.TemporaryDirectory(prefix="emacap-bench-") as tmp:
        folder = Path(tmp)
        t0 = time.perf_counter()
        (folder / "fast").mkdir()
        fast_src = _render(folder / "fast", args.sweep_seconds)
        print(f"rendered {args.sweep_seconds:g} s of 16 ch x 250 Hz + 48 kHz stereo in "
              f"{time.perf_counter() - t0:.1f} s")
        best = 0
        for k in SPEEDS:
            r = _pipeline(fast_src, folder, f"x{k}", float(k))
            b = _baseline(fast_src, folder, f"b{k}", float(k))
            clean = r["dropped"] == 0 and r["frames"] == r["span"] == r["n"]
            print(f"  speed {k}x: pipeline wall {r['wall']:.2f} s CPU {r['cpu']:.2f} s, "
                  f"{r['frames']}/{r['n']} frames, dropped {r['dropped']}, peak queue "
                  f"{r['peak']['queue_blocks']} blocks; baseline wall {b['wall']:.2f} s "
                  f"CPU {b['cpu']:.2f} s; CPU ratio {r['cpu'] / b['cpu']:.2f}"
                  + ("" if clean else "  <- drops"))
            if not clean:
                break
            best = k
        print(f"  sustained without a drop: {best}x real time (goal >= 100x)")
        status |= best < 100
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak memory {peak:.0f} MB (with the replayed recordings in memory)")
    return int(status)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_acquisition_pipeline", description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0,
                    help="device time of each real-time run (default 60)")
    ap.add_argument("--repeat", type=int, default=1, help="real-time runs of each (default 1)")
    ap.add_argument("--before", metavar="DIR",
                    help="also run them with the emacap package of the checkout DIR")
    ap.add_argument("--sweep", action="store_true", help="also the highest-rate sweep (replay://)")
    ap.add_argument("--sweep-seconds", type=float, default=240.0,
                    help="data of the highest-rate runs (default 240)")
    ap.add_argument("--batch-s", type=float, default=BATCH_S,
                    help=f"the recorder's batch_s (default {BATCH_S:g}, as record runs it)")
    ap.add_argument("--worker", choices=MODES, help=argparse.SUPPRESS)
    ap.add_argument("--tree", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        if args.tree:
            sys.path.insert(0, args.tree)
        print(json.dumps(_worker(args.worker, args.seconds, args.batch_s)))
        return 0
    status = _realtime(args)
    if args.sweep:
        status |= _sweep(args)
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
