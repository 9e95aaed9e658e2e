"""Peak memory of the file commands on a 1-hour, 16-channel, 250 Hz ``.pos`` (403 MB).

``python -m benchmarks bench_memory`` (or ``python -m benchmarks.bench_memory
[--minutes 60] [--cache DIR] [--only convert-tsv,qa]``) writes, once, a V003
``.pos`` of ``--minutes`` minutes in the ``medina2022`` layout (articulators on
a smooth random walk, the three references rigid with σ 0.05 mm noise, 0.1 % of
each sensor's samples lost as single NaN dropouts) into ``--cache`` (default
``$TMPDIR/emacap-bench-memory``; it is reused while its size is right), then runs
each command as a child process of its own and reads that child's peak resident
set (``os.wait4``'s ``ru_maxrss``, the memory-mapped file's pages included):

* ``convert`` to ``.tsv`` (NDI Wave export), ``.est`` (ASCII), ``.mat``, ``.pos``;
* ``view --screenshot`` (offscreen; the loading of the replay view and one paint);
* ``qa``, ``info``, ``headcorrect`` (the trial its own reference).

Baseline in the same run: the floor, a child that imports numpy, memory-maps
the file and reads every byte of it (``numpy.memmap(...).sum()``): what any
tool that looks at the whole file resides at. Each command's peak is printed
as a ratio to the file size and beside the floor.

Goal (the reliability issue): peak RSS ≤ 1.5 × the file + 300 MB for every
command. Exit status 1 if one misses it or fails.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

RATE_HZ = 250.0
CHANNELS = 16
DROPOUT = 0.001
GOAL_FACTOR = 1.5
GOAL_EXTRA_MB = 300.0
#: the medina2022 layout's references (UI, LMA, RMA) in channels 11-13 (0-based 10-12)
REFS = (10, 11, 12)
POSE = np.array([[2.0, 0.0, 6.0], [-88.0, 55.0, 12.0], [-88.0, -55.0, 12.0]], np.float32)


def write_trial(path: Path, minutes: float, seed: int = 0) -> int:
    """Write the benchmark's trial, a minute at a time; return its frame count."""
    from emacap.formats.pos import PosWriter
    from emacap.sensors import SensorLayout

    layout = SensorLayout.builtin("medina2022")
    n_total = int(round(minutes * 60 * RATE_HZ))
    rng = np.random.default_rng(seed)
    chunk = int(60 * RATE_HZ)
    last = np.zeros((CHANNELS, 3), np.float32)
    tmp = path.with_name(path.name + ".part")
    with PosWriter(tmp, CHANNELS, RATE_HZ, "V003", layout=layout) as w:
        for start in range(0, n_total, chunk):
            n = min(chunk, n_total - start)
            block = rng.normal(0, 0.05, (n, CHANNELS, 7)).astype(np.float32)
            walk = np.cumsum(block[:, :, :3] * 4, axis=0) + last
            np.clip(walk, -60, 60, out=walk)
            last = walk[-1].copy()
            block[:, :, :3] = walk + np.array([-40.0, 0.0, -10.0], np.float32)
            refs = list(REFS)  # rigid: the pose and the noise only
            block[:, refs, :3] = POSE + rng.normal(0, 0.05, (n, len(REFS), 3)).astype(np.float32)
            block[:, :, 3:5] *= 100  # angles, degrees
            block[:, :, 5] = 20 + np.abs(block[:, :, 5])  # rms
            block[:, :, 6] = 0
            lost = rng.random((n, CHANNELS)) < DROPOUT
            if start == 0:
                lost[0] = False
            if start + n == n_total:
                lost[-1] = False
            block[lost, :3] = np.nan
            w.write(block)
    tmp.replace(path)
    return n_total


def peak_rss(cmd: list[str], cwd: Path) -> tuple[float, int, str]:
    """Run ``cmd`` as a child; return its peak RSS (bytes), exit status and stderr's tail."""
    env = {**os.environ, "QT_QPA_PLATFORM": "offscreen"}
    with tempfile.TemporaryFile() as err:
        p = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=err, env=env)
        _, status, usage = os.wait4(p.pid, 0)
        p.returncode = os.waitstatus_to_exitcode(status)
        err.seek(0)
        tail = err.read().decode(errors="replace").strip().splitlines()[-1:]
    return usage.ru_maxrss * 1024.0, p.returncode, " ".join(tail)


def floor_command(path: Path) -> list[str]:
    """A child that maps the file and reads all of it: the floor every command stands on."""
    code = (
        "import sys, numpy as np; "
        "m = np.memmap(sys.argv[1], dtype=np.uint8, mode='r'); "
        "print(int(m.sum(dtype=np.uint64)))"
    )
    return [sys.executable, "-c", code, str(path)]


def commands(path: Path, out: Path) -> dict[str, list[str]]:
    """Each command measured, by name."""
    emacap = [sys.executable, "-m", "emacap"]
    refs = ["--refs", ",".join(str(r + 1) for r in REFS)]
    return {
        "convert-tsv": [*emacap, "convert", str(path), str(out / "o.tsv"), "--force"],
        "convert-est": [*emacap, "convert", str(path), str(out / "o.est"), "--force"],
        "convert-mat": [*emacap, "convert", str(path), str(out / "o.mat"), "--force"],
        "convert-pos": [*emacap, "convert", str(path), str(out / "o.pos"), "--force"],
        "info": [*emacap, "info", str(path)],
        "qa": [*emacap, "qa", str(path)],
        "view": [*emacap, "view", str(path), "--screenshot", str(out / "v.png")],
        "headcorrect": [*emacap, "headcorrect", str(path), *refs, "--reference", str(path),
                        "-o", str(out / "h.pos"), "--force"],  # fmt: skip
    }


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_memory", description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=60.0, help="trial length (default 60)")
    ap.add_argument("--cache", type=Path,
                    default=Path(tempfile.gettempdir()) / "emacap-bench-memory",
                    help="folder for the generated trial (kept between runs)")  # fmt: skip
    ap.add_argument("--only", default="", help="comma-separated command names to run")
    args = ap.parse_args(argv)
    args.cache.mkdir(parents=True, exist_ok=True)
    path = args.cache / f"trial-{args.minutes:g}min.pos"
    if not path.exists():
        t0 = time.perf_counter()
        n = write_trial(path, args.minutes)
        print(f"generated {path}: {n} frames in {time.perf_counter() - t0:.1f} s")
    size = path.stat().st_size
    mb = 1e6
    goal = GOAL_FACTOR * size + GOAL_EXTRA_MB * mb
    root = Path(__file__).resolve().parent.parent
    print(f"file {size / mb:.0f} MB; goal: peak RSS <= {GOAL_FACTOR} x file + "
          f"{GOAL_EXTRA_MB:g} MB = {goal / mb:.0f} MB")  # fmt: skip
    floor, code, _ = peak_rss(floor_command(path), root)
    print(f"{'floor (mmap + read)':<22} {floor / mb:7.0f} MB  {floor / size:5.2f} x file")
    status = 0 if code == 0 else 1
    only = {s for s in args.only.split(",") if s}
    with tempfile.TemporaryDirectory(prefix="emacap-bench-memory-") as tmp:
        for name, cmd in commands(path, Path(tmp)).items():
            if only and name not in only:
                continue
            t0 = time.perf_counter()
            rss, code, tail = peak_rss(cmd, root)
            wall = time.perf_counter() - t0
            ok = code == 0 and rss <= goal
            status |= 0 if ok else 1
            verdict = "ok" if ok else (f"FAILED (exit {code}: {tail})" if code else "OVER GOAL")
            print(f"{name:<22} {rss / mb:7.0f} MB  {rss / size:5.2f} x file  "
                  f"floor + {(rss - floor) / mb:5.0f} MB  {wall:6.1f} s  {verdict}",
                  flush=True)  # fmt: skip
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
