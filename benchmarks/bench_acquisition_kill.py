"""Worst-case loss after SIGKILL of a recorder, over many kills at random moments.

Subject: a recorder process writes one trial of 16 ch x 250 Hz + 48 kHz stereo
through :class:`emacap.acquisition.Session` at real pace (a 20 ms block, then a
20 ms sleep), printing each block's last frame once its write returned. It is
killed with SIGKILL at a uniformly random moment, then
:func:`emacap.acquisition.recover_session` finishes the trial. The loss is the
last frame the recorder reported minus the frames recovered, in seconds.
Baseline, same run: the flush interval (0.25 s), the loss a flush-per-interval
writer is designed to stay under plus one block. Goal: worst ≤ 0.5 s.

Run: ``.venv/bin/python -m benchmarks bench_acquisition_kill`` (or
``python benchmarks/bench_acquisition_kill.py [--kills N] [--max-s S]``).
"""

from __future__ import annotations

import argparse
import os
import resource
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from emacap.acquisition import recover_session

ROOT = Path(__file__).resolve().parent.parent
RATE_HZ = 250.0
FLUSH_S = 0.25

RECORDER = """
import sys, time
from benchmarks.bench_acquisition_storage import BLOCK_S, CHANNELS, FRAMES, _render
from emacap.acquisition import Session
from emacap.model import SensorLayout
fb, ab = _render(float(sys.argv[2]))
s = Session.create(sys.argv[1], subject="S01", layout=SensorLayout.generic(CHANNELS))
t = s.start_trial("a prompt")
print("start", flush=True)
for k, (f, a) in enumerate(zip(fb, ab)):
    t.write_frames(f)
    t.write_audio(a)
    print(FRAMES * (k + 1), flush=True)
    time.sleep(BLOCK_S)
"""


def _one_kill(folder: Path, at_s: float, seconds: float) -> tuple[float, float]:
    """(loss in s, recovery wall s) of one recorder killed ``at_s`` into its trial."""
    proc = subprocess.Popen([sys.executable, "-c", RECORDER, str(folder), str(seconds)],
                            stdout=subprocess.PIPE, text=True, cwd=ROOT)  # fmt: skip
    assert proc.stdout is not None
    while proc.stdout.readline().strip() != "start":
        pass
    time.sleep(at_s)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)
    reported = [int(x) for x in proc.stdout.read().split()]
    last = reported[-1] if reported else 0
    t0 = time.perf_counter()
    (got,) = recover_session(folder)
    return (last - got.frames) / RATE_HZ, time.perf_counter() - t0


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_acquisition_kill", description=__doc__.split("\n")[0])
    ap.add_argument("--kills", type=int, default=20, help="kills (default 20)")
    ap.add_argument("--max-s", type=float, default=3.0, help="latest kill moment, s (default 3)")
    ap.add_argument("--seed", type=int, default=None, help="seed of the kill moments")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    moments = rng.uniform(0.1, args.max_s, args.kills)
    w0, c0 = time.perf_counter(), time.process_time()
    losses, recover_s = [], []
    with tempfile.TemporaryDirectory(prefix="emacap-bench-") as tmp:
        for i, at in enumerate(moments):
            loss, rs = _one_kill(Path(tmp) / f"s{i:02d}", float(at), args.max_s + 2.0)
            losses.append(loss)
            recover_s.append(rs)
    worst = max(losses)
    print(f"{args.kills} kills at 0.1-{args.max_s:g} s: loss worst {worst:.3f} s, median "
          f"{float(np.median(losses)):.3f} s, best {min(losses):.3f} s "
          f"(flush interval {FLUSH_S} s; worst / interval {worst / FLUSH_S:.2f}); "
          f"recover {float(np.median(recover_s)):.2f} s median")  # fmt: skip
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"whole run: wall {time.perf_counter() - w0:.1f} s, CPU {time.process_time() - c0:.1f} s "
          f"(this process; recorders apart), peak {peak:.0f} MB")  # fmt: skip
    print(f"goal: worst <= 0.5 s: {'met' if worst <= 0.5 else 'NOT met'}")
    return int(worst > 0.5)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
