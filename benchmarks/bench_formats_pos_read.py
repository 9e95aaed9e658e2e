"""Open a 1-hour, 16-channel, 250 Hz ``.pos`` (≈403 MB): ``read_pos`` vs ``numpy.fromfile``.

Subject: ``read_pos(path)``, what every command that opens a ``.pos`` runs: the
header, the layout, the memory map and the plausibility check, which reads
every sample once. Floor, in the same process: ``numpy.fromfile`` of the same
file (all its bytes into a new array). Each is timed ``--repeat`` times,
alternating, on a warm page cache, wall and CPU (``time.process_time``), min and
median; first on the machine as it is ("quiet"), then beside a busy loop
(``python3 -c 'while 1: pass'``, unpinned, on the other core of two). Two files:
``bench_memory``'s trial (V003, ``medina2022`` layout, 0.1 % of each sensor's
samples NaN dropouts; cached in ``$TMPDIR/emacap-bench-memory``) and a clean copy
of it (its dropouts at 0 mm; cached in ``--cache``). Peak memory: one child
process per subject (``os.wait4`` peak RSS), beside a child that only imports.

Goal (issue 18): ``read_pos`` ≤ 1.1× ``numpy.fromfile`` in CPU time, min and
median, each file, quiet and busy. Exit status 1 if it is missed.

Run: ``.venv/bin/python -m benchmarks bench_formats_pos_read [--minutes M]
[--repeat R] [--cache DIR]``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np

from benchmarks import _runs
from benchmarks.bench_memory import write_trial
from emacap.formats.pos import PosWriter, read_pos

GOAL = 1.1
_MINUTE = 15_000  # samples at 250 Hz


def _trial(minutes: float) -> Path:
    """``bench_memory``'s cached trial (written once, where ``bench_memory`` keeps it)."""
    cache = Path(tempfile.gettempdir()) / "emacap-bench-memory"
    cache.mkdir(parents=True, exist_ok=True)
    path = cache / f"trial-{minutes:g}min.pos"
    if not path.exists():
        write_trial(path, minutes)
    return path


def _clean_copy(src: Path, dst: Path) -> Path:
    """``src`` with its NaN dropouts at 0 mm, the same header (written once)."""
    if dst.exists() and dst.stat().st_size == src.stat().st_size:
        return dst
    f = read_pos(src)
    rec = f.to_recording()
    tmp = dst.with_name(dst.name + ".part")
    with PosWriter(tmp, f.n_channels, f.rate_hz, f.header.version, layout=f.layout,
                   info=rec.info) as w:  # fmt: skip
        for s in range(0, f.n_samples, _MINUTE):
            w.write(np.nan_to_num(np.asarray(f.data[s : s + _MINUTE]), nan=0.0))
    tmp.replace(dst)
    return dst


def _timed(fn: Callable[[], object]) -> tuple[float, float]:
    w, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w, time.process_time() - c


def _spread(values: list[float]) -> str:
    return f"min {min(values):.3f} med {statistics.median(values):.3f}"


def _round(files: dict[str, Path], repeat: int) -> bool:
    """Time both subjects on each file ``repeat`` times, alternating; print; goal met?"""
    met = True
    for name, path in files.items():
        header = read_pos(path).header.header_size
        times: dict[str, list[tuple[float, float]]] = {"read_pos": [], "fromfile": []}
        for _ in range(repeat):
            times["read_pos"].append(_timed(partial(read_pos, path)))
            times["fromfile"].append(_timed(partial(np.fromfile, path, "<f4", offset=header)))
        cpu = {k: [t[1] for t in v] for k, v in times.items()}
        for k, v in times.items():
            print(f"  {name:9s} {k:9s} wall {_spread([t[0] for t in v])} s, "
                  f"cpu {_spread(cpu[k])} s")  # fmt: skip
        lo = min(cpu["read_pos"]) / min(cpu["fromfile"])
        mid = statistics.median(cpu["read_pos"]) / statistics.median(cpu["fromfile"])
        ok = lo <= GOAL and mid <= GOAL
        met &= ok
        print(f"  {name:9s} ratio cpu min {lo:.2f}x med {mid:.2f}x;  goal <= {GOAL}x: "
              f"{'met' if ok else 'MISSED'}")  # fmt: skip
    return met


#: Runs its arguments as a child and prints that child's peak RSS (MB) and CPU (s) as
#: JSON: a child spawned from this process would count this process's own peak in
#: its ``ru_maxrss`` (vfork shares the memory until exec), a grandchild spawned from
#: a small launcher does not.
_LAUNCH = (
    "import json, os, subprocess, sys; p = subprocess.Popen(sys.argv[1:]); "
    "u = os.wait4(p.pid, 0)[2]; "
    "print(json.dumps({'rss_mb': u.ru_maxrss / 1024, 'cpu_s': u.ru_utime + u.ru_stime}))"
)


def _peaks(path: Path) -> None:
    """Peak RSS of a process that opens ``path`` each way, beside one that only imports."""
    imports = "import numpy as np; from emacap.formats.pos import read_pos; "
    header = read_pos(path).header.header_size
    cmds = {
        "imports only": imports,
        "read_pos": imports + f"f = read_pos({str(path)!r})",
        "read_pos + touch": imports + f"f = read_pos({str(path)!r}); np.asarray(f.data).sum()",
        "fromfile": imports + f"a = np.fromfile({str(path)!r}, '<f4', offset={header})",
    }
    for name, code in cmds.items():
        run = _runs.measure([sys.executable, "-c", _LAUNCH, sys.executable, "-c", code])
        print(f"  {name:16s} peak RSS {run.report['rss_mb']:5.0f} MB, whole process "
              f"{run.report['cpu_s']:.2f} s CPU")  # fmt: skip


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_formats_pos_read", description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=60.0, help="file length (default 60)")
    ap.add_argument("--repeat", type=int, default=5, help="runs of each (default 5)")
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "emacap-bench-pos-read",
                    help="where the clean copy is kept")  # fmt: skip
    args = ap.parse_args(argv)
    args.cache.mkdir(parents=True, exist_ok=True)
    dropouts = _trial(args.minutes)
    files = {"clean": _clean_copy(dropouts, args.cache / dropouts.name), "dropouts": dropouts}
    size = dropouts.stat().st_size
    print(f"{dropouts.name}: {size / 1e6:.0f} MB, {read_pos(dropouts).n_samples} samples; "
          f"{args.repeat} runs each, alternating, warm page cache")  # fmt: skip
    for path in files.values():  # warm the page cache
        np.fromfile(path, np.uint8)
    met = True
    for label in ("quiet", "busy"):
        with _runs.busy_core() if label == "busy" else contextlib.nullcontext():
            print(f"{label} (load {os.getloadavg()[0]:.1f}"
                  f"{', one busy loop beside' if label == 'busy' else ''}):")  # fmt: skip
            met &= _round(files, args.repeat)
    print("peak RSS, a child process each, the file with dropouts:")
    _peaks(dropouts)
    print(f"goal read_pos <= {GOAL}x numpy.fromfile (cpu): {'met' if met else 'MISSED'}")
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
