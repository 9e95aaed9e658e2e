"""Head-correction accuracy against the simulator's ground truth.

``python -m benchmarks bench_calibration_accuracy`` (or ``python -m
benchmarks.bench_calibration_accuracy [--seconds 30] [--seeds 3]``) simulates, per
seed, a 10 s rest recording (no head motion) that gives the reference pose, and
a trial of ``--seconds`` with sensor noise σ = 0.1 mm and head motion of up to
±30° and ±30 mm, two ways:

* *simulator*: the simulator's own head motion (drift and nods, softly bounded
  by 30° and 30 mm, so it comes close to the bounds without reaching them);
* *sweep*: the same articulation carried through a head motion that swings out
  to exactly 30° (about a wandering axis through the incisors, 0.2 Hz) and
  30 mm (0.17 Hz), the issue's whole range.

Each trial goes through :func:`emacap.calibration.correct_recording` (5 Hz
references, 20 Hz articulators, and unfiltered) and the articulators are
compared with the truth mapped into the output frame (the device frame of the
rest pose). The floor is the same pipeline on a trial with the same noise but no
head motion: whatever error is left there is noise (and filtering), not
correction. Errors are the 3-D Euclidean distance, rms over articulators and
frames, leaving out the first and last 0.5 s (the zero-phase filters' edge
transients). Goal from the issue: ≤ 0.2 mm with head motion (filtered, both
motions). Exit status 1 if it is missed.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
from scipy.spatial.transform import Rotation

from emacap.calibration import FilterSettings, correct_recording, reference_pose
from emacap.model import Recording
from emacap.simulators.config import SimConfig
from emacap.simulators.engine import GroundTruth, simulate_trial

GOAL_MM = 0.2
EDGE_S = 0.5
MAX_DEG, MAX_MM, NOISE_MM = 30.0, 30.0, 0.1
MOTIONS = ("simulator", "sweep", "none")


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def head_sweep(n: int, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Head-frame motion (n, 3, 3) rotations and (n, 3) translations, mm, that
    reach exactly ±30° and ±30 mm."""
    t = 2 * np.pi * np.arange(n) / rate_hz
    axis = _unit(np.stack([np.sin(0.07 * t), np.cos(0.05 * t), np.sin(0.11 * t + 1)], 1))
    angle = MAX_DEG * np.sin(0.2 * t)
    rot = Rotation.from_rotvec(axis * angle[:, None], degrees=True).as_matrix()
    shift = _unit(np.stack([np.cos(0.09 * t), np.sin(0.06 * t + 2), np.cos(0.13 * t)], 1))
    return rot, MAX_MM * shift * np.sin(0.17 * t + 0.5)[:, None]


def _swept_trial(
    rec: Recording, truth: GroundTruth, r0: np.ndarray, t0: np.ndarray, seed: int
) -> Recording:
    """``rec``'s articulation at rest pose (r0, t0) moved by :func:`head_sweep`, plus noise."""
    rm, tm = head_sweep(len(truth), rec.rate_hz)
    rot = r0[None] @ rm  # as the simulator: R = R0 Rm, t = t0 + tm (rotation about the incisors)
    dev = np.einsum("nab,nkb->nka", rot, truth.positions_head.astype(np.float64))
    dev += (t0 + tm)[:, None]
    dev += np.random.default_rng([seed, 77]).normal(0.0, NOISE_MM, dev.shape)
    frames = rec.frames.copy()
    frames.positions[:] = np.where(np.isnan(frames.positions), np.nan, dev)
    return dataclasses.replace(rec, frames=frames)


def _errors(
    seed: int, seconds: float, motion: str, filters: FilterSettings
) -> tuple[np.ndarray, float, float]:
    """3-D errors (mm) of one corrected trial's articulators, and the largest head
    rotation (degrees) and translation (mm) away from rest in it."""
    rest_rec, rest_truth = simulate_trial(
        SimConfig(seed=seed, head_motion=False, noise_mm=NOISE_MM), 10.0
    )
    refs = rest_rec.layout.references
    pose = reference_pose(rest_rec.frames, refs, rest_rec.rate_hz)
    cfg = SimConfig(
        seed=seed + 1000,
        head_motion=motion == "simulator",
        head_max_deg=MAX_DEG,
        head_max_mm=MAX_MM,
        noise_mm=NOISE_MM,
    )
    rec, truth = simulate_trial(cfg, seconds)
    # Same subject, same sensor placement: the head-frame references must agree.
    assert np.allclose(truth.positions_head[0, refs], rest_truth.positions_head[0, refs], atol=1e-4)
    # The simulator's seed also sets the rest pose, so the truth goes into the rest
    # recording's device frame: head → device of the rest pose.
    r0, t0 = rest_truth.head_rotation[0], rest_truth.head_translation[0]
    if motion == "sweep":
        rec = _swept_trial(rec, truth, r0, t0, seed)
        rm, tm = head_sweep(len(truth), rec.rate_hz)
        deg = float(np.degrees(Rotation.from_matrix(rm).magnitude()).max())
        mm = float(np.linalg.norm(tm, axis=1).max())
    else:
        rel = np.einsum("ba,nbc->nac", truth.rest_rotation, truth.head_rotation)  # R_rest^T R(t)
        cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)
        deg = float(np.degrees(np.arccos(cos)).max())
        mm = float(np.linalg.norm(truth.head_translation - truth.rest_translation, axis=1).max())
    out = correct_recording(rec, refs, pose, filters=filters)
    arts = rec.layout.articulators
    expected = truth.positions_head[:, arts].astype(np.float64) @ r0.T + t0
    edge = int(EDGE_S * rec.rate_hz)
    err = np.linalg.norm(out.frames.positions[edge:-edge, arts] - expected[edge:-edge], axis=2)
    return err[np.isfinite(err)], deg, mm


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2)))


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_calibration_accuracy")
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    rows = []
    settings = (("filtered (5/20 Hz)", FilterSettings()), ("unfiltered", FilterSettings.none()))
    for label, filters in settings:
        runs = {
            m: [_errors(s, args.seconds, m, filters) for s in range(args.seeds)] for m in MOTIONS
        }
        floor = _rms(np.concatenate([r[0] for r in runs["none"]]))
        for m in MOTIONS[:2]:
            err = np.concatenate([r[0] for r in runs[m]])
            deg, mm = max(r[1] for r in runs[m]), max(r[2] for r in runs[m])
            rows.append((label, f"{m} ({deg:.1f}°, {mm:.1f} mm)", err, floor))
    print(
        f"head motion up to ±{MAX_DEG:g}°/±{MAX_MM:g} mm (largest reached in brackets), "
        f"noise σ {NOISE_MM} mm, {args.seeds} seeds × {args.seconds:g} s; "
        f"articulator 3-D error, {EDGE_S} s edges left out"
    )
    print(
        f"  {'pipeline':<20} {'head motion':<28} {'rms mm':>8} {'p99 mm':>8} "
        f"{'floor rms':>10} {'ratio':>6}"
    )
    for label, motion, err, floor in rows:
        rms = _rms(err)
        print(
            f"  {label:<20} {motion:<28} {rms:>8.4f} {np.percentile(err, 99):>8.4f} "
            f"{floor:>10.4f} {rms / floor:>6.3f}"
        )
    worst = max(_rms(err) for label, _, err, _ in rows if label == settings[0][0])
    print(
        f"  goal: filtered rms <= {GOAL_MM} mm with head motion: worst {worst:.4f} mm   "
        f"({time.perf_counter() - t_start:.1f} s)"
    )
    return 0 if worst <= GOAL_MM else 1


if __name__ == "__main__":
    import sys

    sys.exit(main(sys.argv[1:]))
