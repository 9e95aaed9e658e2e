"""Head-correction accuracy against the simulator's ground truth.

``python -m benchmarks bench_calibration_accuracy`` (or ``python -m
benchmarks.bench_calibration_accuracy [--seconds 30] [--seeds 3]``) simulates, per
seed, a 10 s rest recording (no head motion) that gives the reference pose, and
a trial of ``--seconds`` with head motion of up to ±30° and ±30 mm and sensor
noise σ = 0.1 mm. The trial goes through :func:`emacap.calibration.correct_recording`
(5 Hz references, 20 Hz articulators) and the articulators are compared with
the truth mapped into the output frame (the device frame of the rest pose).

The floor is the same pipeline on a trial with the same noise but no head
motion: whatever error is left there is noise (and filtering), not correction.
Errors are the 3-D Euclidean distance, rms over articulators and frames,
leaving out the first and last 0.5 s (the zero-phase filters' edge transients).
Goal from the issue: ≤ 0.2 mm with head motion. Exit status 1 if it is missed.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from emacap.calibration import FilterSettings, correct_recording, reference_pose
from emacap.simulators.config import SimConfig
from emacap.simulators.engine import simulate_trial

GOAL_MM = 0.2
EDGE_S = 0.5


def _errors(
    seed: int, seconds: float, moving: bool, filters: FilterSettings
) -> tuple[np.ndarray, float, float]:
    """3-D errors (mm, frames × articulators) of one corrected trial, and the
    largest head rotation (degrees) and translation (mm) away from rest in it."""
    rest_rec, rest_truth = simulate_trial(
        SimConfig(seed=seed, head_motion=False, noise_mm=0.1), 10.0
    )
    refs = rest_rec.layout.references
    pose = reference_pose(rest_rec.frames, refs, rest_rec.rate_hz)
    cfg = SimConfig(
        seed=seed + 1000, head_motion=moving, head_max_deg=30.0, head_max_mm=30.0, noise_mm=0.1
    )
    rec, truth = simulate_trial(cfg, seconds)
    # Same subject, same sensor placement: the head-frame references must agree.
    assert np.allclose(truth.positions_head[0, refs], rest_truth.positions_head[0, refs], atol=1e-4)
    # The simulator's seed also sets the rest pose, so re-place this trial's head
    # into the rest recording's device frame: head → device of the rest pose.
    out = correct_recording(rec, refs, pose, filters=filters)
    r0, t0 = rest_truth.head_rotation[0], rest_truth.head_translation[0]
    arts = rec.layout.articulators
    expected = truth.positions_head[:, arts].astype(np.float64) @ r0.T + t0
    edge = int(EDGE_S * rec.rate_hz)
    err = np.linalg.norm(out.frames.positions[edge:-edge, arts] - expected[edge:-edge], axis=2)
    rel = np.einsum("ba,nbc->nac", truth.rest_rotation, truth.head_rotation)  # R_rest^T R(t)
    angle = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    shift = np.linalg.norm(truth.head_translation - truth.rest_translation, axis=1)
    return err[np.isfinite(err)], float(angle.max()), float(shift.max())


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2)))


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_calibration_accuracy")
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    rows = []
    deg = mm = 0.0
    settings = (("filtered (5/20 Hz)", FilterSettings()), ("unfiltered", FilterSettings.none()))
    for label, filters in settings:
        runs = [_errors(s, args.seconds, True, filters) for s in range(args.seeds)]
        moving = np.concatenate([r[0] for r in runs])
        deg, mm = max(r[1] for r in runs), max(r[2] for r in runs)
        still = np.concatenate(
            [_errors(s, args.seconds, False, filters)[0] for s in range(args.seeds)]
        )
        rows.append((label, _rms(moving), float(np.percentile(moving, 99)), _rms(still)))
    print(
        f"head motion up to ±30°/±30 mm (reached {deg:.1f}°, {mm:.1f} mm), noise σ 0.1 mm, "
        f"{args.seeds} seeds × {args.seconds:g} s; articulator 3-D error, {EDGE_S} s edges left out"
    )
    print(f"  {'pipeline':<20} {'rms mm':>8} {'p99 mm':>8} {'floor rms':>10} {'ratio':>6}")
    for label, rms, p99, floor in rows:
        print(f"  {label:<20} {rms:>8.4f} {p99:>8.4f} {floor:>10.4f} {rms / floor:>6.3f}")
    print(f"  goal: filtered rms <= {GOAL_MM} mm   ({time.perf_counter() - t0:.1f} s)")
    return 0 if rows[0][1] <= GOAL_MM else 1


if __name__ == "__main__":
    import sys

    sys.exit(main(sys.argv[1:]))
