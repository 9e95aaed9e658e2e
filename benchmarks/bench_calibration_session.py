"""Head correction at the scale of a session: a whole ``.pos`` file, one core.

``python -m benchmarks bench_calibration_session`` (or ``python -m
benchmarks.bench_calibration_session [--frames 225000]``) writes a 16-channel
``.pos`` of ``--frames`` frames (default 225 000: 15 minutes at 250 Hz, 101 MB)
whose three references move rigidly through the accuracy benchmark's head sweep
(±30°, ±30 mm) with σ = 0.1 mm noise, in three versions:

* *clean*: every sensor tracked in every frame;
* *0.1 % dropouts*: single untracked samples at random, 0.1 % of each sensor's
  frames (the rate ``bench_formats_pos_read`` injects);
* *2 % in bursts*: 2 % of each sensor's samples lost in bursts of 1-40 frames
  (geometric, mean 6): most are bridged, the longest split the filter's runs.

Each file goes through the whole pipeline, ``read_pos`` → ``to_recording`` →
:func:`emacap.calibration.correct_recording` (5 Hz references and 20 Hz
articulators with gap filling, Kabsch fit, every channel and coil angle into an
occlusal frame: the result in memory, as the API returns it), and, for the
dropout case, streamed into a ``.pos`` as ``emacap headcorrect`` writes it
(``plan_correction(...).write_pos``, case *streamed to .pos*), each in a child
process of its own, unpinned, with OpenBLAS's default threads, once on a quiet
machine and once beside a busy loop on the other core. The child reports the
pipeline's wall and CPU time (best of ``--repeat``) and the peak of numpy's
allocations during one more run (``tracemalloc``; the anonymous memory the
pipeline adds); ``os.wait4`` gives its peak RSS (the memory-mapped file's pages
included). Baseline in the same run, in the same kind of child on the clean
file: a plain numpy copy of the positions and angles, the least any tool
writing a corrected copy does; the pipeline's CPU time is printed as a ratio to
it, and every case's as a ratio to the clean case.

Goals (issues 8 and 18): ≥ 1 M frames/s of CPU time in every case; numpy peak ≤
1.2 × the file size; peak RSS of the streamed case ≤ 1.5 × the file + 150 MB.
The result must also be right: the frames refused are exactly those whose
references are lost for longer than the 50 ms gap fill (none but in the bursts
case), and with single dropouts no sample stays NaN. Exit status 1 if a goal or
check fails.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from ._runs import busy_core, measure

GOAL_FPS = 1_000_000
GOAL_MEMORY = 1.2  # × file size
GOAL_RSS = (1.5, 150e6)  # streamed: peak RSS ≤ 1.5 × file + 150 MB
STREAMED = "streamed to .pos"
RATE_HZ = 250.0
REFS = [10, 11, 12]
POSE = np.array([[2.0, 0.0, 6.0], [-88.0, 55.0, 12.0], [-88.0, -55.0, 12.0]])
BITEPLATE = np.array([[10.0, 0.0, -8.0], [-20.0, 22.0, -6.0], [-20.0, -22.0, -6.0]])
CASES = ("clean", "0.1 % dropouts", "2 % in bursts")


def _dropouts(case: str, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 16) bool: samples to lose; never the first or last frame (nothing to bridge from)."""
    lost = np.zeros((n, 16), bool)
    if case == CASES[1]:
        lost = rng.random((n, 16)) < 0.001
    elif case == CASES[2]:
        for c in range(16):
            lengths = np.minimum(rng.geometric(1 / 6, int(0.02 * n / 6)), 40)
            starts = rng.integers(1, n - 41, len(lengths))
            for s, k in zip(starts, lengths, strict=True):
                lost[s : s + k, c] = True
    lost[[0, -1]] = False
    return lost


def _unbridged(lost: np.ndarray, max_gap: int = 12) -> np.ndarray:
    """(n,) bool: frames where a column of ``lost`` (n, k) is in a hole longer than ``max_gap``."""
    from emacap.calibration.filters import finite_runs

    out = np.zeros(len(lost), bool)
    for c in range(lost.shape[1]):
        for a, b in finite_runs(lost[:, c]):
            if b - a > max_gap:
                out[a:b] = True
    return out


def _write(path: Path, n: int, case: str) -> tuple[int, int]:
    """The trial, one minute at a time; returns how many samples were dropped, and in
    how many frames a reference is lost for longer than the gap fill bridges."""
    from emacap.formats.pos import PosWriter

    from .bench_calibration_accuracy import head_sweep

    rng = np.random.default_rng(0)
    lost = _dropouts(case, n, np.random.default_rng(1))
    rot, trans = head_sweep(n, RATE_HZ)
    base = rng.normal(0, 30, (16, 7)).astype(np.float32)
    chunk = int(60 * RATE_HZ)
    with PosWriter(path, 16, RATE_HZ) as w:
        for a in range(0, n, chunk):
            b = min(a + chunk, n)
            t = np.arange(a, b) / RATE_HZ
            data = np.empty((b - a, 16, 7), np.float32)
            data[:] = base
            data[:, :, :3] += (5 * np.sin(2 * np.pi * 1.7 * t))[:, None, None].astype(np.float32)
            data[:, REFS, :3] = np.einsum("nab,kb->nka", rot[a:b], POSE) + trans[a:b, None]
            data[:, :, :3] += rng.normal(0, 0.1, (b - a, 16, 3)).astype(np.float32)
            data[lost[a:b], :3] = np.nan
            w.write(data)
    return int(lost.sum()), int(_unbridged(lost[:, REFS]).sum())


def _child(case: str, path: str, repeat: int) -> None:
    """Run in the pinned subprocess: time the subject, then trace its allocations."""
    from emacap.calibration import ReferencePose, correct_recording, occlusal_frame
    from emacap.calibration.correction import plan_correction
    from emacap.formats import read_pos

    pose = ReferencePose(POSE, tuple(REFS))
    occl = occlusal_frame(*BITEPLATE, ui=POSE[0])

    def subject() -> dict[str, int]:
        rec = read_pos(path).to_recording()
        if case == "copy":
            pos, ang = np.array(rec.frames.positions), np.array(rec.frames.angles)
            return {"frames": len(pos), "nan_samples": int(np.isnan(ang[..., 0]).sum())}
        if case == STREAMED:
            plan = plan_correction(rec, REFS, pose, occlusal=occl)
            plan.write_pos(path + ".out.pos")
            cal = plan.calibration
            os.unlink(path + ".out.pos")
            return {"frames": len(rec.frames), "invalid": cal["head_invalid_frames"],
                    "nan_samples": 0}  # fmt: skip
        out = correct_recording(rec, REFS, pose, occlusal=occl)
        cal = out.info.calibration or {}
        return {
            "frames": len(out.frames),
            "invalid": int(cal.get("head_invalid_frames", -1)),
            "nan_samples": int(np.isnan(out.frames.positions[..., 0]).sum()),
        }

    wall = cpu = float("inf")
    result: dict[str, int] = {}
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        result = subject()
        wall = min(wall, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)
    tracemalloc.start()
    subject()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(json.dumps({"wall": wall, "cpu": cpu, "numpy_peak": peak, "rss": rss, **result}))


def _run(case: str, path: Path, repeat: int) -> dict[str, float]:
    """One child (unpinned): its own report, and its peak RSS from ``os.wait4``."""
    cmd = [sys.executable, "-m", "benchmarks.bench_calibration_session", "--child", case, str(path)]
    run = measure([*cmd, "--repeat", str(repeat)])
    return {**run.report, "rss": run.rss_mb * 1e6}


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_calibration_session")
    ap.add_argument("--frames", type=int, default=225_000)
    ap.add_argument("--repeat", type=int, default=3, help="best of R runs (default 3)")
    ap.add_argument("--child", nargs=2, metavar=("CASE", "PATH"), help=argparse.SUPPRESS)
    ap.add_argument("--pos", type=Path, help="instead: peak RSS of the API on this 16-channel "
                    ".pos (references in channels 11-13, e.g. bench_memory's hour)")  # fmt: skip
    args = ap.parse_args(argv)
    if args.child:
        _child(args.child[0], args.child[1], args.repeat)
        return 0
    if args.pos:
        return _memory(args.pos)
    n = args.frames
    ok = True
    for label in ("quiet", "busy"):
        with busy_core() if label == "busy" else contextlib.nullcontext():
            ok &= _round(label, n, args.repeat)
    return 0 if ok else 1


def _memory(path: Path) -> int:
    """Peak RSS of the API on ``path``: streamed to a .pos, and the whole result in
    memory (``correct_recording``), against the numpy-copy baseline; 0 if the
    streamed case meets its goal."""
    size = path.stat().st_size
    goal = GOAL_RSS[0] * size + GOAL_RSS[1]
    print(f"{path} ({size / 1e6:.0f} MB); goal for the streamed API: peak RSS <= "
          f"{goal / 1e6:.0f} MB")  # fmt: skip
    status = 0
    for case, label in (("copy", "read + numpy copy"), (STREAMED, STREAMED),
                        (CASES[1], "correct_recording (in memory)")):  # fmt: skip
        r = _run(case, path, 1)
        print(f"  {label:<30} peak RSS {r['rss'] / 1e6:5.0f} MB {r['rss'] / size:5.2f} x file  "
              f"wall {r['wall']:6.2f} s  cpu {r['cpu']:6.2f} s")  # fmt: skip
        if case == STREAMED and r["rss"] > goal:
            status = 1
    return status


def _round(label: str, n: int, repeat: int) -> bool:
    """Every case once (quiet or beside a busy loop); prints the table, True if met."""
    ok = True
    with tempfile.TemporaryDirectory(prefix="emacap-bench-") as tmp:
        rows = []
        for i, case in enumerate(CASES):
            path = Path(tmp) / f"{i:04d}.pos"
            dropped, uncorrectable = _write(path, n, case)
            size = path.stat().st_size
            if i == 0:
                base = _run("copy", path, repeat)
            rows.append((case, dropped, uncorrectable, size, _run(case, path, repeat)))
            if case == CASES[1]:
                rows.append((STREAMED, dropped, uncorrectable, size, _run(STREAMED, path, repeat)))
            path.unlink()
    print(
        f"{label}: {n} frames × 16 channels ({n / RATE_HZ / 60:.0f} min at 250 Hz, "
        f"{rows[0][3] / 1e6:.0f} MB .pos), unpinned, default BLAS threads; baseline: read + "
        f"numpy copy of positions and angles, {base['cpu']:.3f} s CPU, peak RSS "
        f"{base['rss'] / 1e6:.0f} MB; load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores"
    )
    print(
        f"  {'case':<16} {'lost':>7} {'wall s':>7} {'cpu s':>7} {'frames/s cpu':>13} "
        f"{'vs copy':>8} {'vs clean':>9} {'numpy peak':>11} {'peak RSS':>14} "
        f"{'invalid (expected)':>19}"
    )
    clean_cpu = rows[0][4]["cpu"]
    for case, dropped, uncorrectable, size, r in rows:
        fps = n / r["cpu"]
        mem = r["numpy_peak"] / size
        print(
            f"  {case:<16} {dropped / (16 * n):>6.2%} {r['wall']:>7.3f} {r['cpu']:>7.3f} "
            f"{fps:>13,.0f} {r['cpu'] / base['cpu']:>7.1f}x {r['cpu'] / clean_cpu:>8.2f}x "
            f"{mem:>10.2f}x {r['rss'] / 1e6:>6.0f} MB {r['rss'] / size:>4.2f}x "
            f"{r['invalid']:>10} ({uncorrectable})"
        )
        # Right before fast: exactly the frames whose references are lost longer than
        # the 50 ms gap fill are refused, and with single dropouts nothing stays NaN.
        ok &= fps >= GOAL_FPS and r["invalid"] == uncorrectable
        ok &= case == STREAMED or mem <= GOAL_MEMORY
        ok &= case != STREAMED or r["rss"] <= GOAL_RSS[0] * size + GOAL_RSS[1]
        ok &= case != CASES[1] or r["nan_samples"] == 0
    print(
        f"  goal: >= {GOAL_FPS:,} frames/s CPU and numpy peak <= {GOAL_MEMORY} × file size "
        f"in every case; streamed peak RSS <= {GOAL_RSS[0]} × file + {GOAL_RSS[1] / 1e6:.0f} MB "
        "(numpy peak and RSS as multiples of the file size; expected: frames with a "
        "reference lost > 50 ms)"
    )
    return ok


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
