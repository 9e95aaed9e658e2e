"""The live taps' cost: the QA monitor and the LSL outlet on 16 ch x 250 Hz + 48 kHz stereo.

Subject: a simulated trial (sync-only audio) cut into 20 ms blocks (5 frames,
960 stereo samples), put into :class:`~emacap.acquisition.monitor.QaMonitor`
and :class:`~emacap.acquisition.lsl_outlet.LslOutletTap` (both streams, no
consumer), as fast as they go, then ``close()`` (which waits for the worker).

- CPU seconds of the process per data second: the cost at real time, as % of
  one core (blocks arrive at the same size live; the worker does the same work).
- Data seconds per wall second: how far above real time a tap keeps up.
- The pipeline's side: mean wall time of one ``put_*`` call, µs.

Baseline, same run: a :class:`~emacap.acquisition.taps.Tap` that does nothing
(the queue and the thread alone). Best of ``--repeat`` runs each.

Run: ``.venv/bin/python -m benchmarks bench_acquisition_taps`` (or
``python benchmarks/bench_acquisition_taps.py [--seconds S] [--repeat N]``).
"""

from __future__ import annotations

import argparse
import sys
import time
import uuid
from collections.abc import Callable

from emacap.acquisition.lsl_outlet import LslOutletTap
from emacap.acquisition.monitor import QaMonitor
from emacap.acquisition.taps import Tap
from emacap.model import AudioBlock, FrameBlock
from emacap.simulators import SimConfig, simulate_trial

FRAMES, SAMPLES = 5, 960


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_acquisition_taps")
    ap.add_argument("--seconds", type=float, default=60.0, help="data per run, s")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    rec, _ = simulate_trial(SimConfig(seed=1, audio_speech=False), args.seconds)
    assert rec.audio is not None
    n_blocks = len(rec.frames) // FRAMES
    blocks: list[tuple[FrameBlock, AudioBlock]] = [
        (rec.frames[k * FRAMES:(k + 1) * FRAMES],
         AudioBlock(k * SAMPLES, rec.audio[k * SAMPLES:(k + 1) * SAMPLES], rec.audio_rate_hz))
        for k in range(n_blocks)]
    data_s = n_blocks * FRAMES / rec.rate_hz
    big = 4 * n_blocks  # every block fits: the worker's cost, not drops, is measured

    def run(make: Callable[[], Tap]) -> tuple[float, float, float]:
        best = (float("inf"), float("inf"), float("inf"))
        for _ in range(args.repeat):
            tap = make()
            c0, w0 = time.process_time(), time.perf_counter()
            for f, a in blocks:
                tap.put_frames(f)
                tap.put_audio(a)
            put_us = (time.perf_counter() - w0) / (2 * n_blocks) * 1e6
            tap.close(timeout=None)
            cpu, wall = time.process_time() - c0, time.perf_counter() - w0
            assert tap.errors == 0 and not tap.dropped.any, (tap.last_error, tap.dropped)
            best = min(best, (cpu, wall, put_us))
        return best

    rows = {
        "null tap (baseline)": run(lambda: Tap("null", big)),
        "QaMonitor": run(lambda: QaMonitor(rec.layout, rec.rate_hz, max_blocks=big)),
        "LslOutletTap": run(lambda: LslOutletTap(f"bench-{uuid.uuid4().hex[:6]}", rec.layout,
                                                 rec.rate_hz, audio_channels=2, max_blocks=big)),
    }
    base_cpu = rows["null tap (baseline)"][0]
    print(f"{data_s:.0f} s of data, {n_blocks} x (5 frames + 960 samples), best of {args.repeat}")
    for name, (cpu, wall, put_us) in rows.items():
        print(f"  {name:<20} {100 * cpu / data_s:5.2f}% of one core at real time "
              f"({cpu:.3f} s CPU, {cpu / base_cpu:5.1f}x the baseline), "
              f"{data_s / wall:7.0f}x real time, put {put_us:.2f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
