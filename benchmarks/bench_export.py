"""Export a 2.5-hour simulated session (1900 utterances of 4.737 s) as a corpus.

Subject: :func:`emacap.export.export_corpus` with the defaults (head correction
from the session's first trial, filters, 16 kHz, 50 frames/s, nearest), on a
process pool of ``--workers`` (default: the CPU count).
Baseline, same run, same pool: read the same wav files and run
``scipy.signal.resample_poly`` 48 → 16 kHz on their speech channel, nothing else.
Peak memory: the largest resident set of the main process and of any worker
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

    folder = cache / f"session-{trials}x{TRIAL_S}"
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


def _baseline(wavs: list[str], workers: int) -> float:
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=workers) as pool:
        sum(pool.map(_baseline_one, wavs, chunksize=8))
    return time.perf_counter() - t0


def _ours(session: Path, out: Path, workers: int) -> tuple[float, int]:
    from emacap.export import export_corpus

    t0 = time.perf_counter()
    report = export_corpus([session], out, workers=workers, force=True)
    return time.perf_counter() - t0, report.exported


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_export", description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=1900, help="utterances (default 1900)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "emacap-bench-export")
    args = ap.parse_args(argv)
    session = _session(args.cache, args.trials)
    wavs = sorted(str(p) for p in session.glob("*.wav"))
    print(f"{len(wavs)} utterances, {len(wavs) * TRIAL_S / 3600:.2f} h, {args.workers} workers, "
          f"load {os.getloadavg()[0]:.1f}")  # fmt: skip
    base = _baseline(wavs, args.workers)  # also warms the page cache for both
    with tempfile.TemporaryDirectory(prefix="emacap-bench-corpus-") as tmp:
        ours, n = _ours(session, Path(tmp) / "corpus", args.workers)
        base2 = _baseline(wavs, args.workers)
    base = min(base, base2)
    peak_self = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    peak_child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(f"export: {ours:.1f} s wall for {n} utterances ({ours / n * 1e3 * args.workers:.1f} ms "
          f"per utterance per worker); baseline (read wav + resample_poly): {base:.1f} s; "
          f"ratio {ours / base:.2f}")  # fmt: skip
    print(f"peak resident: main {peak_self:.0f} MB, largest worker {peak_child:.0f} MB")
    print(f"goals: <= 20 s {'met' if ours <= 20 else 'MISSED'}, ratio <= 1.5 "
          f"{'met' if ours / base <= 1.5 else 'MISSED'}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
