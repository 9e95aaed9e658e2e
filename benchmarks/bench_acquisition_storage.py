"""The storage path of a recording: ``TrialWriter`` on 16 ch x 250 Hz + 48 kHz stereo.

Subject: pre-rendered 20 ms blocks (5 frames of 16 channels, 960 stereo
samples) fed to :class:`emacap.acquisition.storage.TrialWriter` (HDF5 SWMR,
gap filling, flushes), then :func:`~emacap.acquisition.storage.finalize_trial`
(read back, sync, QA, ``.pos``/``.wav`` copies, sha256) reported on its own.

1. *Real time*: the writer's clock is the data's own time, so it flushes every
   0.25 s of data as it would live; CPU seconds per data second is the cost at
   real time, as % of one core. Goal: ≤ 2 %.
2. *Highest rate*: the same blocks as fast as they go, with the wall clock;
   data seconds per wall second is the sustained multiple of real time
   (nothing is dropped: the writer never discards). Goal: ≥ 100x.

Baseline, same run: the same bytes appended to two plain files with one
``write`` per block and a ``flush`` at the same 0.25 s cadence (what any
writer must at least do). Prints each run's wall, CPU, the ratio to the
baseline, and the process's peak memory.

Run: ``.venv/bin/python -m benchmarks bench_acquisition_storage`` (or
``python benchmarks/bench_acquisition_storage.py [--seconds S]``).
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from emacap.acquisition.storage import TrialWriter, finalize_trial
from emacap.model import AudioBlock, FrameBlock, SensorLayout
from emacap.recording_info import RecordingInfo

CHANNELS = 16
RATE_HZ = 250.0
AUDIO_HZ = 48000.0
BLOCK_S = 0.02
FRAMES = int(RATE_HZ * BLOCK_S)
SAMPLES = int(AUDIO_HZ * BLOCK_S)


def _render(seconds: float) -> tuple[list[FrameBlock], list[AudioBlock]]:
    rng = np.random.default_rng(0)
    n_blocks = int(seconds / BLOCK_S)
    n = n_blocks * FRAMES
    seq = np.arange(n, dtype=np.int64)
    pos = (np.cumsum(rng.normal(0, 0.05, (n, CHANNELS, 3)), axis=0) + 20).astype(np.float32)
    frames = FrameBlock(seq, seq * 4_000_000, 10**12 + seq * 4_000_000, pos,
                        rng.normal(0, 30, (n, CHANNELS, 2)), rng.random((n, CHANNELS)) * 10,
                        np.where(seq % 250 == 0, 1, 0))  # fmt: skip
    t = np.arange(n_blocks * SAMPLES) / AUDIO_HZ
    sync = ((t % 1.0) < 0.001).astype(np.float32) * 0.8
    audio = np.stack([0.1 * np.sin(2 * np.pi * 220 * t), sync], axis=1).astype(np.float32)
    fblocks = [frames[k * FRAMES : (k + 1) * FRAMES] for k in range(n_blocks)]
    ablocks = [
        AudioBlock(k * SAMPLES, audio[k * SAMPLES : (k + 1) * SAMPLES], AUDIO_HZ,
                   host_time_ns=10**12 + int((k + 1) * BLOCK_S * 1e9))  # fmt: skip
        for k in range(n_blocks)
    ]
    return fblocks, ablocks


class DataClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _ours(path: Path, fb: list[FrameBlock], ab: list[AudioBlock], clock: Callable[[], float] | None) -> None:
    layout = SensorLayout.generic(CHANNELS)
    kw = {"clock": clock} if clock is not None else {}
    w = TrialWriter(path, layout, rate_hz=RATE_HZ, audio_rate_hz=AUDIO_HZ,
                    info=RecordingInfo(sync_channel=1), **kw)  # fmt: skip
    for f, a in zip(fb, ab, strict=True):
        w.write_frames(f)
        w.write_audio(a)
        if isinstance(clock, DataClock):
            clock.t += BLOCK_S
    w.close()


def _baseline(path: Path, fb: list[FrameBlock], ab: list[AudioBlock], clock: Callable[[], float] | None) -> None:
    every = int(round(0.25 / BLOCK_S))
    with open(path.with_suffix(".ema"), "wb") as fe, open(path.with_suffix(".aud"), "wb") as fa:
        for k, (f, a) in enumerate(zip(fb, ab, strict=True)):
            fe.write(f.to_pos_array().tobytes())
            fe.write(f.seq.tobytes() + f.host_time_ns.tobytes() + f.flags.tobytes())
            fa.write(a.samples.tobytes())
            if k % every == every - 1:
                fe.flush()
                fa.flush()


def _run(fn: Callable[..., None], folder: Path, name: str, fb: list[FrameBlock], ab: list[AudioBlock],
         realtime: bool) -> tuple[float, float]:  # fmt: skip
    path = folder / f"{name}.h5"
    path.unlink(missing_ok=True)
    w0, c0 = time.perf_counter(), time.process_time()
    fn(path, fb, ab, DataClock() if realtime else None)
    return time.perf_counter() - w0, time.process_time() - c0


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_acquisition_storage", description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=120.0, help="data per run (default 120)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    fb, ab = _render(args.seconds)
    data_s = len(fb) * BLOCK_S
    print(f"rendered {data_s:.0f} s: {len(fb)} blocks of {FRAMES} frames x {CHANNELS} ch "
          f"+ {SAMPLES} x 2 samples in {time.perf_counter() - t0:.1f} s")  # fmt: skip
    status = 0
    with tempfile.TemporaryDirectory(prefix="emacap-bench-") as tmp:
        folder = Path(tmp)
        for realtime in (True, False):
            label = "real time (flush per 0.25 s of data)" if realtime else "highest rate"
            ow, oc = _run(_ours, folder, "ours", fb, ab, realtime)
            bw, bc = _run(_baseline, folder, "base", fb, ab, realtime)
            print(f"{label}: TrialWriter wall {ow:.3f} s, CPU {oc:.3f} s; plain files wall "
                  f"{bw:.3f} s, CPU {bc:.3f} s; CPU ratio {oc / bc:.2f}")  # fmt: skip
            if realtime:
                pct = 100 * oc / data_s
                print(f"  cost at real time: {pct:.2f} % of one core (goal <= 2 %)")
                status |= pct > 2
            else:
                x = data_s / ow
                print(f"  sustained: {x:.0f}x real time (goal >= 100x)")
                status |= x < 100
        w0, c0 = time.perf_counter(), time.process_time()
        fin = finalize_trial(folder / "ours.h5")
        fw, fc = time.perf_counter() - w0, time.process_time() - c0
        print(f"finalize (read back, sync {fin.sync and fin.sync['quality']['method']}, QA, "
              f".pos/.wav, sha256): wall {fw:.2f} s, CPU {fc:.2f} s for {data_s:.0f} s of data "
              f"({fc / data_s * 60:.2f} s CPU per minute)")  # fmt: skip
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak memory {peak:.0f} MB (with the {data_s:.0f} s of pre-rendered blocks)")
    return int(status)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
