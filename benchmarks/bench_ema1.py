"""EMA1 decode fed in 4 KiB chunks, against a ``zlib.crc32`` loop over the same feeds.

``python -m benchmarks bench_ema1`` (or ``python -m benchmarks.bench_ema1 [--frames
N] [--chunk BYTES] [--channels N] [--repeat R]``) encodes ``--frames`` frames of 16
channels (472 bytes each), cuts the stream into ``--chunk`` byte feeds (as a
socket's ``recv(4096)`` brings them: nearly every feed ends inside a frame) and
times, each in a child process of its own, unpinned:

* the subject: :class:`emacap.protocols.ema1.Ema1Decoder` fed every chunk;
* the floor: ``zlib.crc32`` of every chunk (the checksum alone, no decoding).

Each pair runs ``--repeat`` times, interleaved, once quiet and once beside a
busy loop (one ``python3 -c 'while 1: pass'`` child, on the other core of a
2-core machine). It prints min and median of the loop's wall and CPU time, the
child's peak RSS, frames/s and the ratio to the floor.

Goals (the performance issue): >= 1.5 M frames/s and <= 1.5x the floor, on
the quiet run's minimum. Exit status 1 if one is missed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from benchmarks._runs import Run, ratio_line, rounds, spread

GOAL_FPS = 1.5e6
GOAL_RATIO = 1.5


def _worker(kind: str, frames: int, channels: int, chunk: int) -> None:
    """Build the stream, time the loop, print ``{"wall_s", "cpu_s", "frames"}``."""
    import zlib

    import numpy as np

    from emacap.model import FrameBlock
    from emacap.protocols.ema1 import Ema1Decoder, encode_frames

    rng = np.random.default_rng(0)
    data = rng.normal(0, 30, (frames, channels, 7)).astype(np.float32)
    raw = encode_frames(FrameBlock.from_pos_array(data, 250.0))
    feeds = [raw[i : i + chunk] for i in range(0, len(raw), chunk)]
    n = 0
    w, c = time.perf_counter(), time.process_time()
    if kind == "decode":
        feed = Ema1Decoder().feed
        for f in feeds:
            n += feed(f).n_frames
    else:
        crc = zlib.crc32
        for f in feeds:
            crc(f)
        n = frames
    w, c = time.perf_counter() - w, time.process_time() - c
    print(json.dumps({"wall_s": w, "cpu_s": c, "frames": n, "feeds": len(feeds)}))


def _row(label: str, runs: list[Run], frames: int) -> tuple[float, float]:
    wall = spread([r.report["wall_s"] for r in runs])
    cpu = spread([r.report["cpu_s"] for r in runs])
    rss = spread([r.rss_mb for r in runs])
    feeds = runs[0].report["feeds"]
    print(f"  {label:<8} wall min {wall[0] * 1e3:7.1f} ms  med {wall[1] * 1e3:7.1f} ms"
          f"  ({wall[0] / feeds * 1e6:5.2f} µs/feed, {frames / wall[0] / 1e6:5.2f} M frames/s)"
          f"  CPU min {cpu[0] * 1e3:7.1f} ms  med {cpu[1] * 1e3:7.1f} ms"
          f"  peak RSS {rss[1]:6.1f} MB")
    return wall


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_ema1")
    ap.add_argument("--frames", type=int, default=50_000)
    ap.add_argument("--channels", type=int, default=16)
    ap.add_argument("--chunk", type=int, default=4096)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--worker", choices=["decode", "floor"], help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        _worker(a.worker, a.frames, a.channels, a.chunk)
        return 0
    cmd = [sys.executable, "-m", "benchmarks.bench_ema1", "--frames", str(a.frames),
           "--channels", str(a.channels), "--chunk", str(a.chunk), "--worker"]
    print(f"{a.frames} frames x {a.channels} channels in {a.chunk}-byte feeds, "
          f"{a.repeat} runs each, interleaved, each in its own process")
    status = 0
    for label, runs in rounds({"floor": [*cmd, "floor"], "decode": [*cmd, "decode"]}, a.repeat):
        assert all(r.report["frames"] == a.frames for r in runs["decode"])
        floor = _row("floor", runs["floor"], a.frames)
        dec = _row("decode", runs["decode"], a.frames)
        met = a.frames / dec[0] >= GOAL_FPS and dec[0] / floor[0] <= GOAL_RATIO
        print(ratio_line(dec, floor, f">= {GOAL_FPS / 1e6:g} M frames/s and <= {GOAL_RATIO:g}x",
                         met))
        if label == "quiet" and not met:
            status = 1
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
