"""Read a 1-hour, 16-channel, 250 Hz ``.pos`` (≈403 MB) into the data model.

Subject: ``read_pos(path).frames()`` (memory map + FrameBlock views), then
``np.nanmean`` over all positions so every page of the file is touched.
Baseline: ``numpy.fromfile`` of the same bytes, reshaped, and the same
reduction. Best of ``--repeat`` runs each, alternating, on the same warm page
cache. Goal: ratio ≤ 1.2.

Run: ``.venv/bin/python -m benchmarks bench_formats_pos_read`` (or
``python benchmarks/bench_formats_pos_read.py [--minutes M] [--repeat R]``).
The file is generated in a temporary folder and deleted afterwards.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from emacap.formats.pos import PosWriter, read_pos

CHANNELS = 16
RATE_HZ = 250.0


def _generate(path: Path, n_samples: int) -> None:
    """Smooth random-walk positions, one minute at a time (never the whole file in RAM)."""
    rng = np.random.default_rng(0)
    chunk = int(60 * RATE_HZ)
    with PosWriter(path, CHANNELS, RATE_HZ) as w:
        for start in range(0, n_samples, chunk):
            n = min(chunk, n_samples - start)
            block = rng.normal(0, 0.2, (n, CHANNELS, 7)).astype(np.float32)
            block[:, :, :3] = np.cumsum(block[:, :, :3], axis=0) + 20.0
            block[rng.random((n, CHANNELS)) < 0.001, :3] = np.nan  # some dropout
            w.write(block)


def _ours(path: Path) -> float:
    fb = read_pos(path).frames()
    return float(np.nanmean(fb.positions))


def _baseline(path: Path, header_size: int, n_samples: int) -> float:
    a = np.fromfile(path, dtype="<f4", offset=header_size).reshape(n_samples, CHANNELS, 7)
    return float(np.nanmean(a[:, :, :3]))


def _timed(fn: Callable[[], float]) -> tuple[float, float]:
    t0 = time.perf_counter()
    value = fn()
    return time.perf_counter() - t0, value


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_formats_pos_read", description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=60.0, help="file length (default 60)")
    ap.add_argument("--repeat", type=int, default=3, help="best of R runs (default 3)")
    args = ap.parse_args(argv)
    n = int(args.minutes * 60 * RATE_HZ)
    with tempfile.TemporaryDirectory(prefix="emacap-bench-") as tmp:
        path = Path(tmp) / "0001.pos"
        t0 = time.perf_counter()
        _generate(path, n)
        size = path.stat().st_size
        print(
            f"generated {path.name}: {size / 1e6:.0f} MB, {n} samples in {time.perf_counter() - t0:.1f} s"
        )
        hdr = read_pos(path).header.header_size
        ours_t, ours_v = [], 0.0
        base_t, base_v = [], 0.0
        for _ in range(args.repeat):  # alternate, so both see the same cache state
            t, ours_v = _timed(lambda: _ours(path))
            ours_t.append(t)
            t, base_v = _timed(lambda: _baseline(path, hdr, n))
            base_t.append(t)
        if ours_v != base_v:
            print(f"MISMATCH: read_pos gives {ours_v}, numpy.fromfile {base_v}")
            return 1
        ours, base = min(ours_t), min(base_t)
        ratio = ours / base
        print(f"read_pos().frames() + nanmean: {ours:.3f} s ({size / ours / 1e6:.0f} MB/s)")
        print(f"numpy.fromfile     + nanmean: {base:.3f} s ({size / base / 1e6:.0f} MB/s)")
        print(f"ratio {ratio:.2f} (goal <= 1.2): {'ok' if ratio <= 1.2 else 'SLOWER THAN GOAL'}")
    return 0 if ratio <= 1.2 else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
