"""Simulated articulation against a real recording (Haskins IEEE F01, mview .mat).

Per sensor: p5–p95 range of x and z, and p95 speed, of the simulator's
noise-free head-frame trajectories at 100 Hz versus the real head-corrected
data. Each must be within a factor of 2; docs/simulator.md has the table.
"""

from __future__ import annotations

import numpy as np
import pytest

from emacap.simulators.articulation import P, PhoneSequencer
from emacap.simulators.config import SimConfig
from emacap.simulators.motion import MotionStream
from emacap.simulators.realism import compare_with_mview, format_table

FACTOR = 2.0


@pytest.mark.parametrize("seed", [0, 1])
def test_ranges_and_speeds_match_real_speech(data_dir, seed: int) -> None:
    rows = compare_with_mview(data_dir / "mview" / "F01_B01_S01_R01_N.mat", 60.0, seed)
    assert [r[1] for r in rows] == ["TD", "TB", "TT", "UL", "LL", "LCL", "LI", "LJ"]  # mview ML: the left corner
    table = format_table(rows)
    for name, _, real, sim in rows:
        for what in ("range_x", "range_z", "speed_p95"):
            ratio = getattr(sim, what) / getattr(real, what)
            assert 1 / FACTOR <= ratio <= FACTOR, f"{name} {what} ratio {ratio:.2f}\n{table}"


def _segments(stream: MotionStream, seed: int, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """Start/end times (m, 2) s and targets (m, P.N) of the phones ``stream`` plays.

    A second sequencer on the same seed replays the stream's own phone sequence.
    """
    seq = PhoneSequencer(np.random.default_rng([seed, 1]))
    ends: list[float] = []
    rows: list[np.ndarray] = []
    while not ends or ends[-1] < seconds:
        durations, targets = seq.next_utterance()
        ends += list((ends[-1] if ends else stream.t_origin) + np.cumsum(durations))
        rows += list(targets)
    end = np.array(ends)
    return np.stack([np.r_[stream.t_origin, end[:-1]], end], axis=1), np.array(rows)


@pytest.mark.parametrize("seed", [0, 3])
def test_tongue_coarticulates_across_bilabials(seed: int) -> None:
    """Öhman-style VCV coarticulation: /p b m/ leave the tongue free, so during the
    lip closure the tongue dorsum is already travelling from the previous phone's
    target toward the next one's: part of the way, not none and not all of it."""
    stream = MotionStream(SimConfig(seed=seed))
    times, rows = _segments(stream, seed, 120.0)
    lips = rows[:, P.LLZ] > 7  # bilabial closure targets (vowels: |llz| < 3)
    i = np.flatnonzero(lips[1:-1] & ~lips[:-2] & ~lips[2:]) + 1
    i = i[times[i + 1, 1] < 119.0]
    before, after = rows[i - 1, P.TDX], rows[i + 1, P.TDX]
    moving = np.abs(after - before) > 3.0  # mm: a real front/back change across the closure
    assert moving.sum() >= 15
    at_release = stream.sample(times[i, 1] - 0.005)[:, P.TDX]
    covered = (at_release - before) / (after - before)
    assert 0.2 < np.median(covered[moving]) < 0.8
    # Without coarticulation the tongue would sit still (~0) or jump ahead (~1).
    assert np.mean((covered[moving] > 0.05) & (covered[moving] < 0.95)) > 0.7


def _octave_levels(x: np.ndarray, rate_hz: float) -> np.ndarray:
    """Long-term average spectrum in octave bands from 125 Hz to 16 kHz, dB re the loudest."""
    from scipy.signal import welch

    f, p = welch(x, rate_hz, nperseg=2048)
    lows = 125.0 * 2.0 ** np.arange(7)
    db = np.array([10 * np.log10(p[(f >= lo) & (f < 2 * lo)].mean()) for lo in lows])
    return db - db.max()


@pytest.mark.parametrize("seed", [0, 1])
def test_speech_spectrum_matches_real_speech(data_dir, seed: int) -> None:
    """The simulated speech's long-term spectrum against F01's recorded audio (44.1 kHz)."""
    from emacap.formats.mview import read_mview
    from emacap.simulators import EmaSimulator

    real = read_mview(data_dir / "mview" / "F01_B01_S01_R01_N.mat")
    assert real.audio is not None and real.audio_rate_hz
    ref = _octave_levels(real.audio[:, 0].astype(np.float64), real.audio_rate_hz)
    sim = EmaSimulator(SimConfig(seed=seed)).next_audio(20 * 48000).samples[:, 0]
    got = _octave_levels(sim.astype(np.float64), 48000.0)
    assert np.abs(got - ref).max() < 8.0, np.round(got - ref, 1)
