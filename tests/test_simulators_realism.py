"""Simulated articulation against a real recording (Haskins IEEE F01, mview .mat).

Per sensor: p5–p95 range of x and z, and p95 speed, of the simulator's
noise-free head-frame trajectories at 100 Hz versus the real head-corrected
data. Each must be within a factor of 2; docs/simulator.md has the table.
"""

from __future__ import annotations

import pytest

from emacap.simulators.realism import compare_with_mview, format_table

FACTOR = 2.0


@pytest.mark.parametrize("seed", [0, 1])
def test_ranges_and_speeds_match_real_speech(data_dir, seed: int) -> None:
    rows = compare_with_mview(data_dir / "mview" / "F01_B01_S01_R01_N.mat", 60.0, seed)
    assert [r[1] for r in rows] == ["TD", "TB", "TT", "UL", "LL", "LC", "LI", "LJ"]
    table = format_table(rows)
    for name, _, real, sim in rows:
        for what in ("range_x", "range_z", "speed_p95"):
            ratio = getattr(sim, what) / getattr(real, what)
            assert 1 / FACTOR <= ratio <= FACTOR, f"{name} {what} ratio {ratio:.2f}\n{table}"
