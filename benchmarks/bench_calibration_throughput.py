"""Head-correction throughput, 16 channels, one core.

``python -m benchmarks bench_calibration_throughput`` (or ``python -m
benchmarks.bench_calibration_throughput [--frames 300000]``) builds a block of
16-channel frames whose three reference sensors move rigidly (the accuracy
benchmark's head sweep: rotations up to 30°, translations up to 30 mm) with
σ = 0.1 mm noise, and times (best of five, two for the slow rows):

* :func:`emacap.calibration.head_correct` on positions only
  (``rotate_angles=False``) and with the coil orientations rotated too (the
  default, and what ``emacap headcorrect`` does);
* the whole per-trial pipeline, :func:`emacap.calibration.correct_recording`
  (5 Hz reference and 20 Hz articulator filters, angles rotated), for scale
  (it must correct every frame: the head motion is smooth, as a real one);
* the same fit with numpy's batched SVD (:func:`emacap.calibration.kabsch_svd`)
  plus the same application to all channels;
* the naive baseline: a Python loop over frames with one ``np.linalg.svd`` each
  (timed on a slice, it is slow).

It prints frames/s, the ratio to the naive loop, and the time a 2.5-hour corpus
(2.25 M frames at 250 Hz) would take. Goal from the issue: ≥ 500 000 frames/s,
checked on the default path (coil angles rotated). Before timing, the fast path
is checked against the naive loop (positions) and against float64 numpy
trigonometry on kabsch_svd rotations (coil axes, as the angle between the
directions).

Then, as the CLI runs it (``--pipeline-frames``, default 500 000 frames, 0.1 %
single dropouts in every sensor, the CLI's filters: 5 Hz references, 20 Hz
articulators, 50 ms gap fill, into an occlusal frame): the streamed correction
(:func:`emacap.calibration.correction.plan_correction` and its blocks) in child
processes of their own, unpinned, with OpenBLAS's default threads and with one
(``OPENBLAS_NUM_THREADS=1``), interleaved, ``--repeat`` times each, first on a
quiet machine, then beside a busy loop (``python3 -c 'while 1: pass'``) on the
other core. Each child reports the correction's own wall and CPU time (best of
two) and, as the floor in the same child, a numpy copy of the positions and
angles; ``os.wait4`` gives its peak RSS. Goals (issue 18): ≥ 1 M frames/s of
CPU time; beside the busy loop, default threads no slower (wall) than one
thread. Exit status 1 if a goal is missed or a check fails.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

import numpy as np

from emacap.calibration import ReferencePose, correct_recording, head_correct, kabsch_svd
from emacap.model import FrameBlock, Recording, SensorLayout

from ._runs import rounds, spread
from .bench_calibration_accuracy import head_sweep

GOAL_FPS = 500_000
GOAL_PIPELINE_FPS = 1_000_000
#: "No slower": the default-threads run's median wall within this of one thread's.
SAME_SPEED = 1.10
BITEPLATE = np.array([[10.0, 0.0, -8.0], [-20.0, 22.0, -6.0], [-20.0, -22.0, -6.0]])
CORPUS_FRAMES = 2_250_000
REFS = [10, 11, 12]
POSE = np.array([[2.0, 0.0, 6.0], [-88.0, 55.0, 12.0], [-88.0, -55.0, 12.0]])


def _frames(n: int, dropout: float = 0.0) -> FrameBlock:
    """16 channels; the references move rigidly with a smooth head motion (a
    noisy filtered pipeline needs one) of up to 30° and 30 mm; ``dropout`` of
    each sensor's samples lost as single NaN frames."""
    rng = np.random.default_rng(0)
    rot, trans = head_sweep(n, 250.0)
    data = np.empty((n, 16, 7), np.float32)
    data[:] = rng.normal(0, 30, (1, 16, 7))
    data[:, REFS, :3] = np.einsum("nab,kb->nka", rot, POSE) + trans[:, None]
    data[:, :, :3] += rng.normal(0, 0.1, (n, 16, 3)).astype(np.float32)
    if dropout:
        lost = rng.random((n, 16)) < dropout
        lost[[0, -1]] = False
        data[lost, :3] = np.nan
    return FrameBlock.from_pos_array(data, 250.0)


def _pipeline_child(n: int) -> None:
    """In a child: the streamed correction of ``n`` frames as the CLI runs it, and
    the numpy-copy floor; one JSON line."""
    import json

    from emacap.calibration import FilterSettings, occlusal_frame
    from emacap.calibration.correction import plan_correction

    rec = Recording(SensorLayout.generic(16), _frames(n, 0.001), 250.0)
    pose = ReferencePose(POSE, tuple(REFS))
    occl = occlusal_frame(*BITEPLATE, ui=POSE[0])
    fs = FilterSettings(20.0, 5.0, max_gap_s=0.05)  # the CLI's defaults

    def subject() -> None:
        plan = plan_correction(rec, REFS, pose, occlusal=occl, filters=fs)
        assert plan.calibration["head_invalid_frames"] == 0
        for _ in plan.blocks():
            pass

    def floor() -> None:
        np.array(rec.frames.positions), np.array(rec.frames.angles)

    out = {}
    for name, fn in (("subject", subject), ("floor", floor)):
        wall = cpu = float("inf")
        for _ in range(2):
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            wall = min(wall, time.perf_counter() - t0)
            cpu = min(cpu, time.process_time() - c0)
        out[name] = {"wall": wall, "cpu": cpu}
    print(json.dumps(out))


def _pipeline(n: int, repeat: int) -> bool:
    """The child rounds, quiet then busy; True if the goals are met."""
    import sys

    child = [sys.executable, "-m", "benchmarks.bench_calibration_throughput", "--child", str(n)]
    cmds = {"default BLAS threads": child,
            "one BLAS thread": ["env", "OPENBLAS_NUM_THREADS=1", *child]}  # fmt: skip
    print(f"streamed correction as the CLI runs it: {n} frames, 0.1 % dropouts, "
          "5/20 Hz filters, occlusal frame; child processes, unpinned")  # fmt: skip
    ok = True
    for label, runs in rounds(cmds, repeat):
        walls = {}
        for name, rs in runs.items():
            sw = spread([r.report["subject"]["wall"] for r in rs])
            sc = spread([r.report["subject"]["cpu"] for r in rs])
            fc = spread([r.report["floor"]["cpu"] for r in rs])
            rss = max(r.rss_mb for r in rs)
            walls[name] = sw[1]
            print(f"  {name:<22} wall {sw[0]:.3f}/{sw[1]:.3f} s  cpu {sc[0]:.3f}/{sc[1]:.3f} s "
                  f"(min/median)  {n / sc[0] / 1e6:.2f} M frames/s cpu  floor (numpy copy) "
                  f"{fc[0]:.3f} s cpu, {sc[0] / fc[0]:.1f}x  peak RSS {rss:.0f} MB")  # fmt: skip
            ok &= n / sc[0] >= GOAL_PIPELINE_FPS
        ratio = walls["default BLAS threads"] / walls["one BLAS thread"]
        print(f"  default threads / one thread, median wall: {ratio:.2f}x ({label})")
        ok &= ratio <= SAME_SPEED
    print(
        f"  goals: >= {GOAL_PIPELINE_FPS:,} frames/s cpu; default threads within "
        f"{SAME_SPEED}x of one thread's wall: {'met' if ok else 'MISSED'}"
    )
    return ok


def _naive(fb: FrameBlock, pose: np.ndarray) -> np.ndarray:
    """One SVD per frame in a Python loop, reflection fix included."""
    out = np.empty_like(fb.positions)
    cd = pose.mean(axis=0)
    for i in range(len(fb)):
        src = fb.positions[i, REFS].astype(np.float64)
        cs = src.mean(axis=0)
        u, _, vt = np.linalg.svd((src - cs).T @ (pose - cd))
        d = np.sign(np.linalg.det(vt.T @ u.T))
        r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
        out[i] = fb.positions[i] @ r.T.astype(np.float32) + (cd - r @ cs).astype(np.float32)
    return out


def _batched_svd(fb: FrameBlock, pose: np.ndarray) -> np.ndarray:
    rot, trans = kabsch_svd(fb.positions[:, REFS], pose)
    return np.matmul(fb.positions, rot.transpose(0, 2, 1).astype(np.float32)) + trans[
        :, None
    ].astype(np.float32)


def _axes(angles: np.ndarray) -> np.ndarray:
    phi, theta = np.radians(angles[..., 0]), np.radians(angles[..., 1])
    return np.stack([np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi), np.sin(theta)], -1)


def _axis_error_deg(fb: FrameBlock, pose: ReferencePose) -> float:
    """Largest angle (degrees) between head_correct's coil axes and float64 numpy's."""
    rot, _ = kabsch_svd(fb.positions[:, REFS], POSE)
    want = np.einsum("nab,nkb->nka", rot, _axes(fb.angles.astype(np.float64)))
    got = _axes(head_correct(fb, REFS, pose).angles.astype(np.float64))
    sep = np.linalg.norm(np.cross(got, want), axis=-1)
    return float(np.degrees(np.arcsin(np.minimum(sep, 1.0))).max())


def _best_fps(fn: Callable[[], object], n: int, repeats: int = 5) -> tuple[float, float]:
    """Best-of-``repeats`` frames/s by wall clock and by this process's CPU time."""
    wall = cpu = float("inf")
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall = min(wall, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)
    return n / wall, n / max(cpu, 1e-9)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_calibration_throughput")
    ap.add_argument("--frames", type=int, default=300_000)
    ap.add_argument("--naive-frames", type=int, default=20_000)
    ap.add_argument("--pipeline-frames", type=int, default=500_000)
    ap.add_argument("--repeat", type=int, default=3, help="child runs per case and round")
    ap.add_argument("--only-pipeline", action="store_true", help="skip the in-process rows")
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        _pipeline_child(args.child)
        return 0
    if args.only_pipeline:
        return 0 if _pipeline(args.pipeline_frames, args.repeat) else 1
    fb = _frames(args.frames)
    pose = ReferencePose(POSE, tuple(REFS))
    rec = Recording(SensorLayout.generic(16), fb, 250.0)
    small = fb[: args.naive_frames]
    # The fast path must agree with the naive one before its speed means anything.
    fast = head_correct(small, REFS, pose, rotate_angles=False).positions
    err = float(np.abs(fast - _naive(small, POSE)).max())
    axis_err = _axis_error_deg(small, pose)
    # The pipeline's figure only counts if it corrected the frames rather than refusing them.
    small_rec = Recording(SensorLayout.generic(16), small, 250.0)
    calibration = correct_recording(small_rec, REFS, pose).info.calibration or {}
    invalid = calibration.get("head_invalid_frames", -1)
    results = [
        (
            "head_correct, positions",
            _best_fps(lambda: head_correct(fb, REFS, pose, rotate_angles=False), args.frames),
        ),
        (
            "head_correct, + coil angles",
            _best_fps(lambda: head_correct(fb, REFS, pose), args.frames),
        ),
        (
            "correct_recording (filters)",
            _best_fps(lambda: correct_recording(rec, REFS, pose), args.frames, 2),
        ),
        ("batched np.linalg.svd", _best_fps(lambda: _batched_svd(fb, POSE), args.frames)),
        ("naive per-frame svd loop", _best_fps(lambda: _naive(small, POSE), args.naive_frames, 2)),
    ]
    naive_wall, naive_cpu = results[-1][1]
    print(
        f"{args.frames} frames × 16 channels; fast vs naive max difference {err:.2e} mm, "
        f"coil axes vs float64 numpy {axis_err:.1e}°; pipeline left {invalid} frames invalid; "
        f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores"
    )
    print(
        f"  {'method':<30} {'frames/s wall':>14} {'frames/s cpu':>13} {'vs naive':>9} "
        f"{'2.25 M frames':>14}"
    )
    for name, (wall, cpu) in results:
        print(
            f"  {name:<30} {wall:>14,.0f} {cpu:>13,.0f} {cpu / naive_cpu:>8.1f}x "
            f"{CORPUS_FRAMES / cpu:>12.2f} s"
        )
    # On a shared machine the wall clock counts other processes' turns on the core;
    # the CPU time of this process is what one dedicated core would take.
    print(
        f"  goal: default path (coil angles) >= {GOAL_FPS:,} frames/s of CPU time "
        "(ratio and corpus time: cpu)"
    )
    ok = results[1][1][1] >= GOAL_FPS and err < 1e-2 and axis_err < 1e-3 and invalid == 0
    ok &= _pipeline(args.pipeline_frames, args.repeat)
    return 0 if ok else 1


if __name__ == "__main__":
    import sys

    sys.exit(main(sys.argv[1:]))
