"""Simulating a 10-minute trial (250 Hz, 16 channels, 48 kHz stereo audio).

Baseline, measured in the same run: drawing as many Gaussian numbers with
numpy as the trial has output values (positions, angles, rms, audio samples),
the least any generator of that much random-looking data must do. Prints the
time of frames and audio separately, the ratio to the baseline, and how many
times faster than real time the simulator runs.

``python -m benchmarks bench_simulators_trial [--seconds S]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from emacap.simulators import EmaSimulator, SimConfig


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_simulators_trial")
    ap.add_argument("--seconds", type=float, default=600.0)
    a = ap.parse_args(argv)
    cfg = SimConfig(seed=1, clock_drift_ppm=100.0, sync_noise=0.01)
    n_frames = round(a.seconds * cfg.rate_hz)
    n_audio = round(a.seconds * cfg.audio_rate_hz)

    sim = EmaSimulator(cfg)
    t0 = time.perf_counter()
    frames = sim.next_frames(n_frames)
    t1 = time.perf_counter()
    audio = sim.next_audio(n_audio)
    t2 = time.perf_counter()
    values = frames.positions.size + frames.angles.size + frames.rms.size + audio.samples.size

    t3 = time.perf_counter()
    rng = np.random.default_rng(0)
    step = 10_000_000
    for start in range(0, values, step):
        rng.standard_normal(min(step, values - start), dtype=np.float32)
    baseline = time.perf_counter() - t3

    total = t2 - t0
    print(
        f"trial {a.seconds:g} s: frames {t1 - t0:.2f} s, audio {t2 - t1:.2f} s, total {total:.2f} s"
    )
    print(f"baseline (numpy normal, {values / 1e6:.0f} M values): {baseline:.2f} s")
    print(f"ratio simulator / baseline: {total / baseline:.1f}x")
    print(f"faster than real time: {a.seconds / total:.0f}x")
    quiet = EmaSimulator(cfg.replace(audio_speech=False))
    t4 = time.perf_counter()
    quiet.next_frames(n_frames)
    quiet.next_audio(n_audio)
    t5 = time.perf_counter()
    print(f"with audio_speech=False (sync channel only): {t5 - t4:.2f} s")
    return 0
