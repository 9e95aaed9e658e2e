"""Export a 2.5-hour simulated session (1900 utterances of 4.737 s) as a corpus.

Subject: :func:`emacap.export.export_corpus` with the defaults (head correction
from the session's first trial, filters, 16 kHz, 50 frames/s, nearest), on a
process pool of ``--workers`` (default: the CPU count).
Baseline, same run, same pool: read the same wav files and run
``scipy.signal.resample_poly`` 48 → 16 kHz on their speech channel, nothing else.
Best of ``--repeat`` runs each, alternating.
CPU time (this process and the workers) is printed too: unlike the wall time, it
does not grow with other work on the machine. Peak memory: the largest resident set of the main process and of any worker
(``ru_maxrss`` of self and children). Goals: ≤ 20 s wall on 2 cores, ratio ≤ 1.5,
memory bounded by one utterance per worker.

Run: ``.venv/bin/python -m benchmarks bench_export`` (or
``python benchmarks/bench_export.py [--trials N] [--workers W] [--cache DIR]``).
The session is simulated once into ``--cache`` (default
``/tmp/emacap-bench-export``, about 3 GB for 1900 trials; simulating it takes
minutes) and reused; the corpus goes to a temporary folder.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

TRIAL_S = 4.737  # 1900 × 4.737 s = 2.5 h


def _session(cache: Path, trials: int) -> Path:
    from emacap.cli.simulate import write_session
    from emacap.simulators import SimConfig

    folder = cache / f"recorded-session-{trials}x{TRIAL_S}"  # as emacap record writes one
    if not (folder / "session.json").is_file():
        t0 = time.perf_counter()
        print(f"simulating {trials} trials of {TRIAL_S} s into {folder} (once) ...", flush=True)
        write_session(folder, SimConfig(seed=1), trials, TRIAL_S, force=True)
        print(f"  {time.perf_counter() - t0:.0f} s", flush=True)
    return folder


def _baseline_one(path: str) -> int:
    import soundfile as sf
    from scipy.signal import resample_poly

    audio, _ = sf.read(path, dtype="float32", always_2d=True)
    return len(resample_poly(audio[:, 0], 1, 3))


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children (the pool's workers)."""
    return sum(u.ru_utime + u.ru_stime for u in (resource.getrusage(resource.RUSAGE_SELF),
                                                resource.getrusage(resource.RUSAGE_CHILDREN)))


def _baseline(wavs: list[str], workers: int) -> tuple[float, float]:
    t0, c0 = time.perf_counter(), _cpu_s()
    with ProcessPoolExecutor(max_workers=workers) as pool:
        sum(pool.map(_baseline_one, wavs, chunksize=8))
    return time.perf_counter() - t0, _cpu_s() - c0


def _ours(session: Path, out: Path, workers: int) -> tuple[float, float, int]:
    from emacap.export import export_corpus

    t0, c0 = time.perf_counter(), _cpu_s()
    report = export_corpus([session], out, workers=workers, force=True)
    return time.perf_counter() - t0, _cpu_s() - c0, report.exported


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_export", description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=1900, help="utterances (default 1900)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--repeat", type=int, default=2, help="best of R runs each (default 2)")
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "emacap-bench-export")
    args = ap.parse_args(argv)
    session = _session(args.cache, args.trials)
    wavs = sorted(str(p) for p in (session / "trials").glob("*.wav"))
    print(f"{len(wavs)} utterances, {len(wavs) * TRIAL_S / 3600:.2f} h, {args.workers} workers, "
          f"load {os.getloadavg()[0]:.1f}")  # fmt: skip
    base, ours = [], []
    with tempfile.TemporaryDirectory(prefix="emacap-bench-corpus-") as tmp:
        for _ in range(args.repeat):  # alternating, so both see the same cache and load
            base.append(_baseline(wavs, args.workers))
            t, cpu, n = _ours(session, Path(tmp) / "corpus", args.workers)
            ours.append((t, cpu))
    print("runs (wall/CPU s): export " + ", ".join(f"{t:.1f}/{c:.1f}" for t, c in ours)
          + "; baseline " + ", ".join(f"{t:.1f}/{c:.1f}" for t, c in base))  # fmt: skip
    (base_s, base_cpu), (ours_s, ours_cpu) = min(base), min(ours)
    print(f"CPU: export {ours_cpu:.1f} s ({ours_cpu / n * 1e3:.1f} ms per utterance), baseline "
          f"{base_cpu:.1f} s; ratio {ours_cpu / base_cpu:.2f} (independent of other load)")
    peak_self = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    peak_child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(f"export: {ours_s:.1f} s wall for {n} utterances ({ours_s / n * 1e3 * args.workers:.1f} "
          f"ms per utterance per worker); baseline (read wav + resample_poly): {base_s:.1f} s; "
          f"ratio {ours_s / base_s:.2f}")  # fmt: skip
    print(f"peak resident: main {peak_self:.0f} MB, largest worker {peak_child:.0f} MB")
    print(f"goals: <= 20 s {'met' if ours_s <= 20 else 'MISSED'}, ratio <= 1.5 "
          f"{'met' if ours_s / base_s <= 1.5 else 'MISSED'}, load {os.getloadavg()[0]:.1f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
