"""Run every benchmark: ``python -m benchmarks [NAME ...] [--option ...]``.

A NAME that is a benchmark's (``bench_export``) picks that one; any other picks
every benchmark whose name holds it (``export``). The options after the names go
to each benchmark picked (``python -m benchmarks bench_export --dask``).

Each ``benchmarks/bench_*.py`` has a ``main(argv) -> int``. A benchmark measures
its subject against a baseline measured in the same run and prints the ratio;
the figures are recorded in ``docs/benchmarks.md``.
"""

from __future__ import annotations

import importlib
import pkgutil
import sys
from pathlib import Path


def main(argv: list[str]) -> int:
    here = Path(__file__).parent
    names = sorted(m.name for m in pkgutil.iter_modules([str(here)]) if m.name.startswith("bench_"))
    # NAME… [--option…]: the options go to each benchmark named; a name picks itself
    # when it is one, else every benchmark whose name holds it
    first = next((i for i, a in enumerate(argv) if a.startswith("-")), len(argv))
    picks, options = argv[:first], argv[first:]
    wanted = [n for n in names if not picks or n in picks
              or any(p not in names and p in n for p in picks)]  # fmt: skip
    status = 0
    for name in wanted:
        print(f"== {name}", flush=True)
        mod = importlib.import_module(f"benchmarks.{name}")
        status |= int(mod.main(list(options)) or 0)
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
