"""``emacap sync check`` of a 10-minute trial, the whole process, against reading its ``.wav``.

``python -m benchmarks bench_sync_check`` (or ``python -m benchmarks.bench_sync_check
[--minutes 10] [--repeat 5] [--cache DIR]``) simulates, once, a trial of ``--minutes``
(16 channels at 250 Hz, 48 kHz stereo audio with sync pulses: a 67 MB ``.pos``
and a 115 MB ``.wav``) into ``--cache`` (default ``$TMPDIR/emacap-bench-sync-check``;
reused while it is there), then runs, each as a child process of its own,
unpinned, interleaved, ``--repeat`` times:

* the subject: ``python -m emacap sync check --pos T.pos --wav T.wav``;
* the floor: ``python -c`` that reads the ``.wav`` with soundfile (what any
  tool that looks at the audio does).

once quiet and once beside a busy loop (one ``python3 -c 'while 1: pass'``
child, on the other core of a 2-core machine). It prints min and median wall
time, CPU time (user + system, ``os.wait4``) and peak RSS of each, and the
ratio. The children's bytecode is cached under the cache folder
(``PYTHONPYCACHEPREFIX``), as an installed package's is, and a warm-up run of
each comes first, so neither pays for compiling or a cold page cache.

Goal (the performance issue): subject <= 2x the floor, median wall time of the
quiet run. Exit status 1 if it is missed.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

from benchmarks._runs import Run, measure, ratio_line, rounds, spread

GOAL_RATIO = 2.0
FLOOR = "import soundfile as sf, sys; sf.read(sys.argv[1])"


def make_trial(folder: Path, minutes: float) -> tuple[Path, Path]:
    """The simulated trial's ``.pos`` and ``.wav`` (written once, then reused).

    Written by a child process, so this one stays small: a child's peak RSS
    starts from its parent's.
    """
    pos, wav = _paths(folder, minutes)
    if not (pos.exists() and wav.exists()):
        folder.mkdir(parents=True, exist_ok=True)
        measure([sys.executable, "-m", "benchmarks.bench_sync_check", "--minutes", str(minutes),
                 "--cache", str(folder), "--write-trial"])
    return pos, wav


def _paths(folder: Path, minutes: float) -> tuple[Path, Path]:
    return folder / f"trial-{minutes:g}min.pos", folder / f"trial-{minutes:g}min.wav"


def _write_trial(pos: Path, wav: Path, minutes: float) -> None:
    from emacap.formats import write_pos, write_wav
    from emacap.simulators.config import SimConfig
    from emacap.simulators.engine import simulate_trial

    rec, _ = simulate_trial(SimConfig(seed=0), minutes * 60)
    assert rec.audio is not None and rec.audio_rate_hz
    write_pos(pos.with_suffix(".part"), rec.frames, rec.rate_hz, layout=rec.layout)
    # 16-bit, as the recorder's sessions hold it
    write_wav(wav.with_suffix(".part.wav"), rec.audio, rec.audio_rate_hz, subtype="PCM_16")
    wav.with_suffix(".part.wav").replace(wav)
    pos.with_suffix(".part").replace(pos)


def _row(label: str, runs: list[Run]) -> tuple[float, float]:
    wall, cpu, rss = (spread([getattr(r, f) for r in runs]) for f in ("wall_s", "cpu_s", "rss_mb"))
    print(f"  {label:<11} wall min {wall[0]:6.2f} s  med {wall[1]:6.2f} s   CPU min {cpu[0]:6.2f} s"
          f"  med {cpu[1]:6.2f} s   peak RSS min {rss[0]:6.0f} MB  med {rss[1]:6.0f} MB")
    return wall


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_sync_check")
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--cache", type=Path,
                    default=Path(tempfile.gettempdir()) / "emacap-bench-sync-check")
    ap.add_argument("--write-trial", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.write_trial:
        _write_trial(*_paths(a.cache, a.minutes), a.minutes)
        return 0
    pos, wav = make_trial(a.cache, a.minutes)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPYCACHEPREFIX"] = str(a.cache / "pycache")
    cmds = {
        "sync check": [sys.executable, "-m", "emacap", "sync", "check", "--pos", str(pos),
                       "--wav", str(wav)],
        "floor": [sys.executable, "-c", FLOOR, str(wav)],
    }
    print(f"{pos} ({pos.stat().st_size / 1e6:.0f} MB) and {wav.name} "
          f"({wav.stat().st_size / 1e6:.0f} MB); {a.repeat} runs each, interleaved")
    for cmd in cmds.values():  # warm-up: bytecode and page cache
        measure(cmd, env)
    status = 0
    for label, runs in rounds(cmds, a.repeat, env):
        floor = _row("floor", runs["floor"])
        subject = _row("sync check", runs["sync check"])
        met = subject[1] / floor[1] <= GOAL_RATIO
        print(ratio_line(subject, floor, f"<= {GOAL_RATIO:g}x (median)", met))
        if label == "quiet" and not met:
            status = 1
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
