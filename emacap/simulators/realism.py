"""How close the simulated articulation is to a real recording.

Compares, per sensor, the p5–p95 range of x (anterior) and z (up) and the
95th percentile of speed of the simulator's noise-free head-frame trajectories
(at 100 Hz, like the real data) with a head-corrected real recording, pairing
sensors by the simulator's aliases (mview TR = TD, ML = LC, JAW = LI, JAWL = LJ).

Run ``python -m emacap.simulators.realism [FILE.mat] [--seconds S] [--seed K]``
to print the table recorded in ``docs/simulator.md``.
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import dataclass

import numpy as np

from .articulation import canonical_sensor
from .config import SimConfig
from .motion import MotionStream

__all__ = ["SensorStats", "trajectory_stats", "compare_with_mview", "format_table", "main"]

STAT_RATE_HZ = 100.0


@dataclass(frozen=True)
class SensorStats:
    """Range (p5–p95, mm) of x and z, and p95 speed (mm/s) of one sensor trajectory."""

    range_x: float
    range_z: float
    speed_p95: float


def trajectory_stats(xyz: np.ndarray, rate_hz: float) -> SensorStats:
    """Statistics of a (n, 3) mm trajectory sampled at ``rate_hz`` (NaN rows ignored)."""
    ok = np.isfinite(xyz).all(axis=1)
    r = np.percentile(xyz[ok], 95, axis=0) - np.percentile(xyz[ok], 5, axis=0)
    speed = np.linalg.norm(np.diff(xyz, axis=0), axis=1) * rate_hz
    return SensorStats(float(r[0]), float(r[2]), float(np.nanpercentile(speed, 95)))


def simulated_trajectories(names: list[str], seconds: float, seed: int) -> np.ndarray:
    """Noise-free head-frame trajectories (n, len(names), 3) mm at 100 Hz."""
    from .articulation import sensor_geometry

    stream = MotionStream(SimConfig(seed=seed, head_motion=False))
    t = np.arange(0.0, seconds, 1.0 / STAT_RATE_HZ)
    return sensor_geometry(stream.sample(t), names).positions


def compare_with_mview(
    path: str | os.PathLike[str], seconds: float = 120.0, seed: int = 0
) -> list[tuple[str, str, SensorStats, SensorStats]]:
    """(real name, simulator name, real stats, simulated stats) for every pairable sensor."""
    from ..formats.mview import read_mview

    rec = read_mview(path)
    pairs = []
    for i, name in enumerate(rec.layout.names):
        sim_name = canonical_sensor(name)
        if sim_name is not None:
            pairs.append((i, name, sim_name))
    sim = simulated_trajectories([p[2] for p in pairs], seconds, seed)
    rows = []
    for j, (i, name, sim_name) in enumerate(pairs):
        real = trajectory_stats(rec.frames.positions[:, i].astype(np.float64), rec.rate_hz)
        rows.append((name, sim_name, real, trajectory_stats(sim[:, j], STAT_RATE_HZ)))
    return rows


def format_table(rows: list[tuple[str, str, SensorStats, SensorStats]]) -> str:
    """A Markdown table: real / simulated and their ratio for each statistic."""
    lines = [
        "| sensor (real = sim) | x range mm real / sim | z range mm real / sim "
        "| p95 speed mm/s real / sim | ratios x, z, speed |",
        "|---|---|---|---|---|",
    ]
    for name, sim_name, r, s in rows:
        lines.append(
            f"| {name} = {sim_name} | {r.range_x:.1f} / {s.range_x:.1f} "
            f"| {r.range_z:.1f} / {s.range_z:.1f} | {r.speed_p95:.0f} / {s.speed_p95:.0f} "
            f"| {s.range_x / r.range_x:.2f}, {s.range_z / r.range_z:.2f}, "
            f"{s.speed_p95 / r.speed_p95:.2f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m emacap.simulators.realism")
    ap.add_argument(
        "mat", nargs="?", default="tests/data/mview/F01_B01_S01_R01_N.mat", help="mview file"
    )
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    print(format_table(compare_with_mview(a.mat, a.seconds, a.seed)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
