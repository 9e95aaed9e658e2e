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

``--dask`` also exports on a Dask ``LocalCluster`` of ``--workers`` worker
processes (one thread each) through its scheduler's address, as
``emacap export --scheduler`` would: wall time of the export on the running
cluster (its start is timed apart), the workers' CPU and peak memory. Dask
starts its workers with ``MALLOC_TRIM_THRESHOLD_=65536``; ``--keep-malloc``
starts them without it (``docs/scale.md``).
``--stages N`` times the steps of ``export_utterance`` over N utterances in this
process (CPU ms per utterance: read, head correction, resampling, writes).
``--client N`` measures what the client holds and does per utterance, on N
copies of a real result (``docs/scale.md``).

Run: ``.venv/bin/python -m benchmarks bench_export`` (or
``python benchmarks/bench_export.py [--trials N] [--workers W] [--cache DIR] [--dask]
[--stages N]``).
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
        # into a folder of its own, renamed when complete: an interrupted run is not reused
        partial = folder.with_name(folder.name + ".partial")
        write_session(partial, SimConfig(seed=1), trials, TRIAL_S, force=True)
        partial.rename(folder)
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


def _worker_usage() -> tuple[float, float]:
    """CPU seconds and peak resident MB of the (Dask worker) process it runs in."""
    u = resource.getrusage(resource.RUSAGE_SELF)
    return u.ru_utime + u.ru_stime, u.ru_maxrss / 1024


def _dask(session: Path, out: Path, workers: int, repeat: int, keep_malloc: bool) -> None:
    import dask
    from dask.distributed import Client, LocalCluster

    from emacap.export import export_corpus

    env = dict(dask.config.get("distributed.nanny.pre-spawn-environ"))
    if keep_malloc:  # glibc's own malloc tuning: Dask's fixed trim threshold also fixes
        env.pop("MALLOC_TRIM_THRESHOLD_", None)  # the mmap threshold, so every large array faults
    t0 = time.perf_counter()
    with dask.config.set({"distributed.nanny.pre-spawn-environ": env}), \
            LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                         dashboard_address=None) as cluster, Client(cluster) as client:  # fmt: skip
        start = time.perf_counter() - t0
        runs = []
        for _ in range(repeat):
            before = client.run(_worker_usage)
            t0 = time.perf_counter()
            report = export_corpus([session], out, scheduler=cluster.scheduler_address, force=True)
            wall = time.perf_counter() - t0
            after = client.run(_worker_usage)
            runs.append((wall, sum(after[w][0] - before[w][0] for w in after)))
        peak = max(m for _, m in client.run(_worker_usage).values())
    malloc = "glibc malloc defaults" if keep_malloc else "Dask's MALLOC_TRIM_THRESHOLD_"
    print(f"dask LocalCluster ({workers} worker processes, {malloc}, started in {start:.1f} s): runs "
          "(wall/worker CPU s) " + ", ".join(f"{t:.1f}/{c:.1f}" for t, c in runs)
          + f"; best {min(runs)[0]:.1f} s wall for {report.exported} utterances; "
          f"peak worker resident {peak:.0f} MB")  # fmt: skip


def _stages(session: Path, out: Path, n: int) -> None:
    """CPU time of each step of ``export_utterance``, wrapped where it is looked up."""
    from emacap.calibration.session import SessionCalibration
    from emacap.export import corpus, timing
    from emacap.export.sources import list_utterances
    from emacap.formats import trial
    from emacap.sync import resample

    spent: dict[str, float] = {}

    def timed(owner: object, name: str, label: str) -> None:
        f = getattr(owner, name)

        def g(*a: object, **k: object) -> object:
            c0 = time.process_time()
            try:
                return f(*a, **k)
            finally:
                spent[label] = spent.get(label, 0.0) + time.process_time() - c0

        setattr(owner, name, g)

    for owner, name, label in ((trial, "read_trial", "read .pos (header, map, layout)"),
                               (corpus, "_read_speech_source", "read .wav"),
                               (SessionCalibration, "correct", "head correction + filters"),
                               (resample, "resample_audio", "resample 48 -> 16 kHz"),
                               (timing, "ema_on_frames", "EMA on the frame grid"),
                               (corpus, "save_wav", "write wav"),
                               (corpus, "save_npy", "write npy")):  # fmt: skip
        timed(owner, name, label)
    utts = list_utterances([session])[:n]
    for sub in ("audio", "ema"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    settings = corpus.ExportSettings()
    corpus.export_utterance(utts[0], settings, str(out))  # imports, the session's calibration
    spent.clear()
    c0 = time.process_time()
    for u in utts[1:]:
        corpus.export_utterance(u, settings, str(out))
    total = (time.process_time() - c0) / (len(utts) - 1) * 1e3
    print(f"stages, CPU ms per utterance over {len(utts) - 1} (one process):")
    for label, t in sorted(spent.items(), key=lambda kv: -kv[1]):
        print(f"  {label:34s} {t / (len(utts) - 1) * 1e3:6.2f}")
    print(f"  {'the rest (sync, plan, moments, ...)':34s} "
          f"{total - sum(spent.values()) / (len(utts) - 1) * 1e3:6.2f}\n  {'total':34s} {total:6.2f}")


def _client(session: Path, out: Path, n: int) -> None:
    """What the client holds and does per utterance, on ``n`` copies of a real result:
    memory (tracemalloc) of the utterance records and results, CPU of the split, the
    moments merge and the manifest lines."""
    import pickle
    import tracemalloc

    from emacap.export import corpus
    from emacap.export.moments import Moments
    from emacap.export.sources import list_utterances
    from emacap.export.split import assign_splits

    for sub in ("audio", "ema"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    c0 = time.process_time()
    utts = list_utterances([session])
    listing = (time.process_time() - c0) / len(utts)
    tracemalloc.start()
    list_utterances([session])
    records = tracemalloc.get_traced_memory()[0] / len(utts)
    tracemalloc.stop()
    blob = pickle.dumps(corpus.export_utterance(utts[1], corpus.ExportSettings(), str(out)))
    tracemalloc.start()
    results = []
    for i in range(n):  # as they come back from the workers: unpickled
        r = pickle.loads(blob)
        r["id"] = r["entry"]["id"] = f"u{i:07d}"
        r["entry"]["text"] = f"prompt {i % 720}"
        results.append(r)
    held = tracemalloc.get_traced_memory()[0] / n
    tracemalloc.stop()
    tracemalloc.start()
    entries = [dict(r["entry"], split="train") for r in results]
    manifest = "".join(corpus._json_line(e) for e in entries)
    written = tracemalloc.get_traced_memory()[0] / n
    tracemalloc.stop()
    del entries, manifest
    c0 = time.process_time()
    split = assign_splits([r["entry"] for r in results], 0.8, 0, "text")
    c1 = time.process_time()
    train = Moments.empty(results[0]["moments"].n.shape)
    entries = []
    for r in results:
        entries.append(dict(r["entry"], split=split[r["id"]]))
        if entries[-1]["split"] == "train":
            train = train.merge(r["moments"])
    c2 = time.process_time()
    text = "".join(corpus._json_line(e) for e in entries)
    c3 = time.process_time()
    us = 1e6 / n
    print(f"client, per utterance ({n} results): records {records / 1e3:.1f} KB (listing "
          f"{listing * 1e6:.0f} us CPU), results held {held / 1e3:.1f} KB, entries and "
          f"manifest text {written / 1e3:.1f} KB; split "
          f"{(c1 - c0) * us:.0f} us, moments merge {(c2 - c1) * us:.0f} us, manifest line "
          f"{(c3 - c2) * us:.0f} us ({len(text) / n:.0f} B)")  # fmt: skip


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_export", description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=1900, help="utterances (default 1900)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--repeat", type=int, default=2, help="best of R runs each (default 2)")
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "emacap-bench-export")
    ap.add_argument("--dask", action="store_true", help="also export on a Dask LocalCluster")
    ap.add_argument("--keep-malloc", action="store_true",
                    help="--dask without Dask's MALLOC_TRIM_THRESHOLD_ in the workers")  # fmt: skip
    ap.add_argument("--stages", type=int, default=0, metavar="N",
                    help="only time the steps over N utterances, in this process")  # fmt: skip
    ap.add_argument("--client", type=int, default=0, metavar="N",
                    help="only measure the client's memory and work per utterance on N results")  # fmt: skip
    args = ap.parse_args(argv)
    session = _session(args.cache, args.trials)
    if args.stages or args.client:
        with tempfile.TemporaryDirectory(prefix="emacap-bench-corpus-") as tmp:
            if args.stages:
                _stages(session, Path(tmp), args.stages)
            if args.client:
                _client(session, Path(tmp), args.client)
        return 0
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
    if args.dask:
        with tempfile.TemporaryDirectory(prefix="emacap-bench-corpus-") as tmp:
            _dask(session, Path(tmp) / "corpus", args.workers, args.repeat, args.keep_malloc)
    print(f"goals: <= 20 s {'met' if ours_s <= 20 else 'MISSED'}, ratio <= 1.5 "
          f"{'met' if ours_s / base_s <= 1.5 else 'MISSED'}, load {os.getloadavg()[0]:.1f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
