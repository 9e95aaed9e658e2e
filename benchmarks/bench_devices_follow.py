"""Latency of ``follow://`` from a sample's write to its delivery, at 250 Hz.

``python -m benchmarks bench_devices_follow`` — a writer process appends one
16-channel ``.pos`` sample every 4 ms (as Carstens' recorder writes a trial) and
notes ``time.monotonic_ns()`` after each write; the reader in this process
takes each sample's ``host_time_ns`` (stamped when ``read`` got it) minus that
(CLOCK_MONOTONIC is shared by all processes). The baseline, measured in the same
run with the same poll interval, is the plainest follower there is: ``fstat``,
read the new whole samples, else sleep ``poll``. Polling makes the latency about
half the poll interval on average and at most all of it, so the ratio to the
baseline is what says what ``follow://`` itself adds.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from emacap.devices.follow import FollowDevice
from emacap.formats.pos import build_header

RATE_HZ = 250.0
CHANNELS = 16
SECONDS = 4.0
WARMUP_S = 0.25  # process start and the first polls are not steady state
POLLS_S = (0.02, 0.005)  # the default, and a tighter one

_WRITER = """
import sys, time
import numpy as np
path, n, rate, times_out, ch = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), sys.argv[4], int(sys.argv[5])
sample = np.random.default_rng(1).normal(0, 30, (ch, 7)).astype("<f4").tobytes()
times = np.zeros(n, np.int64)
with open(path, "ab", buffering=0) as f:
    t0 = time.monotonic_ns()
    for k in range(n):
        time.sleep(max(0.0, (t0 + (k + 1) * 1e9 / rate - time.monotonic_ns()) / 1e9))
        f.write(sample)
        times[k] = time.monotonic_ns()
np.save(times_out, times)
"""


def _run(folder: Path, name: str, read: object) -> tuple[np.ndarray, float]:
    """Latencies (ms) of every sample after the warm-up, and the reader's CPU time as a
    fraction of one core, with ``read(path, header_bytes, n)`` as the reader: it returns
    (sample index, delivery ns) arrays."""
    path = folder / f"{name}.pos"
    header = build_header("V002", {"NumberOfChannels": str(CHANNELS),
                                   "SamplingFrequencyHz": "250"})
    path.write_bytes(header)
    n = int(SECONDS * RATE_HZ)
    times_out = folder / f"{name}.npy"
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(path), str(n), str(RATE_HZ),
                             str(times_out), str(CHANNELS)])
    cpu0, wall0 = time.process_time(), time.monotonic()
    try:
        seq, at_ns = read(path, len(header), n)  # type: ignore[operator]
    finally:
        proc.wait(60)
    cpu = (time.process_time() - cpu0) / (time.monotonic() - wall0)
    written = np.load(times_out)
    keep = seq >= int(WARMUP_S * RATE_HZ)
    return (at_ns[keep] - written[seq[keep]]) / 1e6, cpu


def _follow(poll: float) -> object:
    def read(path: Path, _header: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        seq, at = [], []
        with FollowDevice(f"follow://{path}?poll={poll}") as dev:  # imported: no import timed
            got = 0
            while got < n:
                block = dev.read(timeout=1.0)
                if block is None:
                    continue
                seq.append(block.seq)
                at.append(block.host_time_ns)
                got += len(block)
        return np.concatenate(seq), np.concatenate(at)

    return read


def _plain(poll: float) -> object:
    sample_bytes = CHANNELS * 7 * 4

    def read(path: Path, header: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        seq, at = [], []
        got = 0
        with open(path, "rb", buffering=0) as f:
            while got < n:
                k = (os.fstat(f.fileno()).st_size - header) // sample_bytes - got
                if k <= 0:
                    time.sleep(poll)
                    continue
                f.seek(header + got * sample_bytes)
                f.read(k * sample_bytes)
                now = time.monotonic_ns()
                seq.append(np.arange(got, got + k))
                at.append(np.full(k, now, np.int64))
                got += k
        return np.concatenate(seq), np.concatenate(at)

    return read


def _line(label: str, run: tuple[np.ndarray, float]) -> tuple[float, float]:
    ms, cpu = run
    p50, p99 = np.percentile(ms, [50, 99])
    print(f"{label:<34} n={ms.size:5d}  p50 {p50:6.2f} ms  p99 {p99:6.2f} ms  "
          f"max {ms.max():6.2f} ms  CPU {cpu * 100:4.1f}% of a core")
    return float(p50), float(p99)


def main(argv: list[str]) -> int:
    print(f"{CHANNELS} channels at {RATE_HZ:g} Hz, one sample per write, {SECONDS:g} s per run")
    with tempfile.TemporaryDirectory(prefix="emacap-follow-") as tmp:
        folder = Path(tmp)
        for poll in POLLS_S:
            b50, b99 = _line(f"baseline fstat+read, poll {poll * 1e3:g} ms",
                             _run(folder, f"plain{poll}", _plain(poll)))
            f50, f99 = _line(f"follow://, poll={poll:g}", _run(folder, f"follow{poll}",
                                                              _follow(poll)))
            print(f"{'':<34} ratio to baseline: p50 {f50 / b50:.2f}, p99 {f99 / b99:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
