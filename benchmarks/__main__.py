"""Run every benchmark: ``python -m benchmarks [NAME-SUBSTRING ...]``.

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
    wanted = [n for n in names if not argv or any(a in n for a in argv)]
    status = 0
    for name in wanted:
        print(f"== {name}", flush=True)
        mod = importlib.import_module(f"benchmarks.{name}")
        status |= int(mod.main([]) or 0)
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
