"""Convert a corpus into a Hugging Face dataset (``emacap export --format hf``).

Subject: :func:`emacap.export.hf.corpus_to_hf` (rows through pyarrow's stream
writer, ``Dataset.from_file``, ``save_to_disk``).
Baseline, same run: the same rows through ``datasets.Dataset.from_generator``
(the documented streaming path) and ``save_to_disk``.
Best of ``--repeat`` runs each, alternating, each in a fresh process, after
``import datasets`` (2–4 s, not timed). Peak memory: the largest anonymous
resident set (``RssAnon``, sampled every 10 ms; the memory-mapped Arrow files'
page cache is left out) above what the process held before the call;
``--copies K`` repeats the corpus's utterances K times under new ids to show it
does not grow with the corpus (``--only corpus_to_hf`` skips the slow baseline). Goals: ratio ≤ 0.2 (the baseline's writer turns every audio sample into
a Python float), memory bounded by a batch of utterances.

Run: ``.venv/bin/python -m benchmarks bench_export_hf`` (or ``python
benchmarks/bench_export_hf.py [--trials N] [--seconds S] [--copies K] [--cache DIR]``).
The session and its corpus are made once into ``--cache`` (default
``/tmp/emacap-bench-export-hf``) and reused.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path


def _corpus(cache: Path, trials: int, seconds: float, copies: int) -> Path:
    from emacap.cli.simulate import write_session
    from emacap.export import export_corpus
    from emacap.simulators import SimConfig

    session = cache / f"session-{trials}x{seconds:g}"
    corpus = cache / f"corpus-{trials}x{seconds:g}"
    if not (corpus / "corpus.json").is_file():
        print(f"simulating {trials} trials of {seconds:g} s and exporting them (once) ...",
              flush=True)  # fmt: skip
        write_session(session, SimConfig(seed=1), trials, seconds, force=True)
        export_corpus([session], corpus, force=True)
    if copies == 1:
        return corpus
    big = cache / f"corpus-{trials}x{seconds:g}-x{copies}"
    if not (big / "corpus.json").is_file():
        shutil.rmtree(big, ignore_errors=True)
        for sub in ("audio", "ema"):
            (big / sub).mkdir(parents=True)
        entries = [json.loads(line) for line in (corpus / "manifest.jsonl").read_text().splitlines()]
        out = []
        for k in range(copies):
            for e in entries:
                uid = f"{e['id']}-{k}"
                for sub, suffix in (("audio", ".wav"), ("ema", ".npy")):
                    (big / sub / f"{uid}{suffix}").hardlink_to(corpus / sub / f"{e['id']}{suffix}")
                out.append(dict(e, id=uid))
        out.sort(key=lambda e: e["id"])
        (big / "manifest.jsonl").write_text("".join(json.dumps(e) + "\n" for e in out))
        for name in ("stats.json", "corpus.json"):
            shutil.copyfile(corpus / name, big / name)
    return big


def _anon_kb() -> int:
    text = Path("/proc/self/status").read_text()
    match = re.search(r"RssAnon:\s+(\d+)", text)
    return int(match.group(1)) if match else 0


@contextmanager
def _peak_anon() -> Iterator[Callable[[], float]]:
    """The peak anonymous memory above the start while the block runs, MB."""
    start, peak, done = _anon_kb(), [0], threading.Event()

    def watch() -> None:
        while not done.wait(0.01):
            peak[0] = max(peak[0], _anon_kb())

    t = threading.Thread(target=watch, daemon=True)
    t.start()
    try:
        yield lambda: max(peak[0] - start, 0) / 1024
    finally:
        done.set()
        t.join()


def _baseline(corpus: Path, out: Path) -> None:
    import datasets

    from emacap.export.hf import _features, _row
    from emacap.export.loader import Corpus

    c = Corpus(corpus)
    features, rate = _features(datasets, c), int(c.info["audio"]["rate_hz"])

    def rows(ids: list[str]) -> Iterator[dict[str, object]]:
        for uid in ids:
            yield _row(c, uid, rate)

    with tempfile.TemporaryDirectory(dir=out.parent) as cache:
        dd = datasets.DatasetDict({
            name: datasets.Dataset.from_generator(
                rows, features=features, cache_dir=cache, split=name, writer_batch_size=16,
                gen_kwargs={"ids": c.ids(name)}, fingerprint=f"bench-{name}")
            for name in ("train", "test")
        })  # fmt: skip
        dd.save_to_disk(str(out))


def _child(name: str, corpus: Path, out: Path) -> None:
    """One timed conversion in this (fresh) process: prints seconds and peak MB as JSON."""
    import datasets

    from emacap.export.hf import corpus_to_hf

    datasets.disable_progress_bars()
    with _peak_anon() as peak:
        t = time.perf_counter()
        corpus_to_hf(corpus, out) if name == "corpus_to_hf" else _baseline(corpus, out)
        seconds = time.perf_counter() - t
        print(json.dumps({"s": seconds, "mb": peak()}))


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=100)
    p.add_argument("--seconds", type=float, default=4.737)
    p.add_argument("--copies", type=int, default=1, metavar="K")
    p.add_argument("--repeat", type=int, default=2)
    p.add_argument("--only", choices=("corpus_to_hf", "from_generator"))
    p.add_argument("--cache", type=Path, default=Path("/tmp/emacap-bench-export-hf"))
    p.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        _child(args.child[0], Path(args.child[1]), Path(args.child[2]))
        return 0
    corpus = _corpus(args.cache, args.trials, args.seconds, args.copies)
    n = sum(1 for _ in (corpus / "manifest.jsonl").open())
    names = [args.only] if args.only else ["corpus_to_hf", "from_generator"]
    best = dict.fromkeys(names, float("inf"))
    memory = dict.fromkeys(names, 0.0)
    for _ in range(args.repeat):
        for name in names:  # each in a fresh process: no memory kept from the other
            with tempfile.TemporaryDirectory(dir=args.cache) as tmp:
                r = subprocess.run([sys.executable, __file__, "--child", name, str(corpus),
                                    str(Path(tmp) / "hf")], capture_output=True, text=True,
                                   check=True)  # fmt: skip
            result = json.loads(r.stdout.strip().splitlines()[-1])
            best[name] = min(best[name], result["s"])
            memory[name] = max(memory[name], result["mb"])
    audio_s = n * args.seconds
    for name, s in best.items():
        print(f"{name}: {s:.2f} s for {n} utterances ({audio_s:.0f} s of audio), "
              f"{1000 * s / n:.1f} ms each; peak anonymous memory +{memory[name]:.0f} MB")
    if len(names) == 1:
        return 0
    ratio = best["corpus_to_hf"] / best["from_generator"]
    print(f"ratio corpus_to_hf / from_generator: {ratio:.3f} (goal <= 0.2)")
    return 0 if ratio <= 0.2 else 1


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    sys.exit(main(sys.argv[1:]))
