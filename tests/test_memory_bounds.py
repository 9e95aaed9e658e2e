"""Peak memory of ``emacap convert IN.pos OUT.tsv`` and ``emacap qa IN.pos`` stays bounded.

Each command runs as a real child process; its peak resident set comes from
``os.wait4``'s ``ru_maxrss``. The same command on a one-second file of the same
layout is the baseline (the interpreter, the imports); a longer file may add its
memory-mapped pages (1 × the file) and a little more, never copies of it: the
TSV writer once held every row's text (26 × the file) and QA two float64 head-frame
arrays (1.7 × the file). Memory, not time, is asserted.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import emacap
from emacap.formats.pos import PosWriter
from emacap.sensors import SensorLayout

#: What a file may add to the baseline: its mapped pages and slack, × its size, plus MB.
SLACK_FACTOR = 1.6
SLACK_MB = 24.0
_ROOT = Path(emacap.__file__).resolve().parent.parent


def _trial(path: Path, seconds: float, rate_hz: float) -> Path:
    """A medina2022 trial: sensors still but for noise, 0.1 % dropouts, UI/LMA/RMA apart."""
    layout = SensorLayout.builtin("medina2022")
    rng = np.random.default_rng(1)
    n = int(seconds * rate_hz)
    place = rng.uniform(-50, 50, (16, 3)).astype(np.float32)
    place[10:13] = [[5.0, 0.0, 5.0], [-85.0, 50.0, 10.0], [-85.0, -50.0, 10.0]]
    with PosWriter(path, 16, rate_hz, "V003", layout=layout) as w:
        for a in range(0, n, 10_000):
            m = min(10_000, n - a)
            block = np.zeros((m, 16, 7), np.float32)
            block[:, :, :3] = place + rng.normal(0, 0.05, (m, 16, 3))
            block[:, :, 5] = 10
            block[1:-1][rng.random((m - 2, 16)) < 0.001, :3] = np.nan
            w.write(block)
    return path


def _peak_mb(*args: str) -> float:
    """Peak RSS of ``emacap ARGS`` as a child, MB; the command must succeed."""
    env = {**os.environ, "PYTHONPATH": str(_ROOT)}
    p = subprocess.Popen([sys.executable, "-m", "emacap", *args], env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    assert p.stderr is not None
    err = p.stderr.read()
    _, status, usage = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    assert p.returncode == 0, err.decode()
    return usage.ru_maxrss / 1024.0


def _bound_mb(baseline_mb: float, path: Path) -> float:
    return baseline_mb + SLACK_FACTOR * path.stat().st_size / 2**20 + SLACK_MB


@pytest.mark.parametrize(
    ("command", "seconds", "rate_hz"),
    [
        # the TSV writer formats every value in Python: a small file (5.4 MB) is enough,
        # since the old writer's text was 26 x the file
        ("convert-tsv", 120.0, 100.0),
        # QA is fast: 5 minutes at 250 Hz (34 MB); its old copies were 1.7 x the file
        ("qa", 300.0, 250.0),
    ],
)
def test_peak_memory_is_the_file_and_a_bounded_block(
    tmp_path: Path, command: str, seconds: float, rate_hz: float
) -> None:
    def run(path: Path) -> float:
        if command == "qa":
            return _peak_mb("qa", str(path))
        return _peak_mb("convert", str(path), str(path.with_suffix(".tsv")))

    baseline = run(_trial(tmp_path / "short.pos", 1.0, rate_hz))
    big = _trial(tmp_path / "long.pos", seconds, rate_hz)
    peak = run(big)
    bound = _bound_mb(baseline, big)
    assert peak <= bound, (
        f"{command}: peak {peak:.0f} MB on a {big.stat().st_size / 2**20:.1f} MB file; "
        f"baseline {baseline:.0f} MB, bound {bound:.0f} MB"
    )
