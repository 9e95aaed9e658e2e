"""Child-process measurements shared by benchmarks that compare a subject to a floor.

Each run is a child process of its own (unpinned), timed from spawn to exit;
``os.wait4`` gives its CPU time (user + system) and peak resident set. A run
can also report its own inner timing as one JSON line on stdout. ``busy_core``
keeps one busy loop running beside the runs (on a 2-core machine: the other
core), so each benchmark can be measured quiet and loaded.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any


@dataclass
class Run:
    """One child process: wall and CPU seconds, peak RSS (MB), and what it printed."""

    wall_s: float
    cpu_s: float
    rss_mb: float
    report: dict[str, Any] = field(default_factory=dict)


def measure(cmd: Sequence[str], env: dict[str, str] | None = None) -> Run:
    """Run ``cmd`` to its end (raise if it fails): wall time, its CPU time and peak RSS
    (``os.wait4``); its last stdout line, if JSON, is its report."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(list(cmd), stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    # The outputs here are small (a JSON line, a short report): read them, then reap.
    assert proc.stdout is not None and proc.stderr is not None
    out = proc.stdout.read()
    err = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    proc.stdout.close()
    proc.stderr.close()
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {err.decode()[-500:]}")
    report: dict[str, Any] = {}
    lines = out.decode().strip().splitlines()
    if lines:
        with contextlib.suppress(ValueError):
            report = json.loads(lines[-1])
    return Run(wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024, report)


@contextlib.contextmanager
def busy_core() -> Iterator[int]:
    """One ``python3 -c 'while 1: pass'`` child for the duration; yields its pid."""
    proc = subprocess.Popen([sys.executable, "-c", "while 1: pass"])
    try:
        yield proc.pid
    finally:
        os.kill(proc.pid, signal.SIGTERM)
        proc.wait()


def spread(values: Sequence[float]) -> tuple[float, float]:
    """(min, median)."""
    return min(values), statistics.median(values)


def rounds(
    cmds: dict[str, list[str]], repeat: int, env: dict[str, str] | None = None
) -> Iterator[tuple[str, dict[str, list[Run]]]]:
    """``("quiet", runs)`` then ``("busy", runs)``: every command ``repeat`` times,
    interleaved, first alone, then beside :func:`busy_core`; the heading is printed."""
    for label in ("quiet", "busy"):
        runs: dict[str, list[Run]] = {k: [] for k in cmds}
        with busy_core() if label == "busy" else contextlib.nullcontext():
            for _ in range(repeat):
                for k, cmd in cmds.items():
                    runs[k].append(measure(cmd, env))
        print(f"{label}{' (one busy loop beside)' if label == 'busy' else ''}:")
        yield label, runs


def ratio_line(subject: tuple[float, float], floor: tuple[float, float], goal: str,
               met: bool) -> str:
    """The closing line: the (min, median) ratios and whether ``goal`` is met."""
    return (f"  ratio to floor: min {subject[0] / floor[0]:.2f}x  median "
            f"{subject[1] / floor[1]:.2f}x;  goal {goal}: {'met' if met else 'MISSED'}")
