"""The live recording pipeline: ``Recorder`` threads and queues into a session trial.

Subject: :class:`emacap.acquisition.recorder.Recorder` (device reader thread,
audio thread, one bounded queue, writer thread with its pre-roll ring) writing
one trial of a :class:`~emacap.acquisition.Session` (``ActiveTrial``: HDF5 SWMR,
gap filling, flushes every 0.25 s), 16 ch × 250 Hz + 48 kHz stereo. The data
are pre-rendered (a simulated trial written as ``.pos`` + ``.wav`` before the
clock starts) and fed by ``replay://`` with its audio (``ReplayAudio``), so
the simulator's own speed is not the limit.

1. *Real time* (``speed=1``): CPU seconds of the process per data second, as
   % of one core. Goal: ≤ 2 %.
2. *Highest rate*: ``speed=K`` for K = 25, 50, 100, 200, 400, 800; the highest K
   with no block dropped anywhere (queue, and the trial's whole seq span
   written) is the sustained multiple of real time. Goal: ≥ 100×.

Baseline, same run, same source and the same ``ActiveTrial``: one thread that
reads the device and the audio and writes them itself (no threads, queue or
ring). The replay source's own CPU (read the same way, nothing stored) is
measured too and taken off the real-time figure: the goal is the pipeline's
cost, not the file reader's. Prints wall, CPU, the ratio to the baseline and
the peak memory. The
trial's finalize (``stop``) is not timed (``bench_acquisition_storage`` has it).

Run: ``.venv/bin/python -m benchmarks bench_acquisition_pipeline`` (or
``python benchmarks/bench_acquisition_pipeline.py [--realtime-seconds S] [--seconds S]``).
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from emacap.acquisition import AudioSettings, Session
from emacap.acquisition.device_audio import ReplayAudio
from emacap.acquisition.recorder import Recorder
from emacap.devices import open_device

SPEEDS = (25, 50, 100, 200, 400, 800)


def _render(folder: Path, seconds: float) -> Path:
    from emacap.formats import write_recording
    from emacap.simulators import SimConfig, simulate_trial

    rec, _ = simulate_trial(SimConfig(seed=1), seconds)
    path = folder / "src.pos"
    write_recording(path, rec)
    return path


def _session(folder: Path, name: str, dev: Any) -> Any:
    from emacap.model import SensorLayout

    return Session.create(folder / name, subject="bench", rate_hz=dev.info.rate_hz,
                          layout=SensorLayout.generic(dev.info.n_channels),
                          audio=AudioSettings(48000.0, 2, 1))  # fmt: skip


def _pipeline(src: Path, folder: Path, name: str, speed: float) -> dict[str, Any]:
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


def _source(src: Path, folder: Path, name: str, speed: float) -> dict[str, Any]:
    """The replay alone, read the way the baseline reads it, nothing stored."""
    with open_device(f"replay://{src}?speed={speed}") as dev:
        w0, c0 = time.perf_counter(), time.process_time()
        while not (dev.ended and dev.replayer.audio_done):
            dev.read(timeout=0.005)
            while dev.read_audio(timeout=0) is not None:
                pass
        return {"wall": time.perf_counter() - w0, "cpu": time.process_time() - c0}


def _baseline(src: Path, folder: Path, name: str, speed: float) -> dict[str, Any]:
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


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_acquisition_pipeline", description=__doc__.split("\n")[0])
    ap.add_argument("--realtime-seconds", type=float, default=30.0,
                    help="data of the real-time runs (default 30)")
    ap.add_argument("--seconds", type=float, default=240.0,
                    help="data of the highest-rate runs (default 240)")
    args = ap.parse_args(argv)
    status = 0
    with tempfile.TemporaryDirectory(prefix="emacap-bench-") as tmp:
        folder = Path(tmp)
        t0 = time.perf_counter()
        rt_src = _render(folder / "rt", args.realtime_seconds) if (folder / "rt").mkdir() is None else None
        fast_src = _render(folder / "fast", args.seconds) if (folder / "fast").mkdir() is None else None
        assert rt_src is not None and fast_src is not None
        print(f"rendered {args.realtime_seconds:g} s and {args.seconds:g} s of 16 ch x 250 Hz "
              f"+ 48 kHz stereo in {time.perf_counter() - t0:.1f} s")
        ours = _pipeline(rt_src, folder, "rt-ours", 1.0)
        base = _baseline(rt_src, folder, "rt-base", 1.0)
        source = _source(rt_src, folder, "rt-source", 1.0)
        data_s = args.realtime_seconds
        pct, pct_src = 100 * ours["cpu"] / data_s, 100 * source["cpu"] / data_s
        print(f"real time: pipeline wall {ours['wall']:.2f} s, CPU {ours['cpu']:.3f} s "
              f"({ours['frames']} frames, dropped {ours['dropped']}); one-thread baseline "
              f"CPU {base['cpu']:.3f} s; CPU ratio {ours['cpu'] / base['cpu']:.2f}; the replay "
              f"source alone CPU {source['cpu']:.3f} s")
        print(f"  cost at real time: {pct:.2f} % of one core with the source, "
              f"{pct - pct_src:.2f} % without it (one-thread baseline "
              f"{100 * base['cpu'] / data_s - pct_src:.2f} % without it; goal <= 2 %)")
        status |= pct - pct_src > 2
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


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
