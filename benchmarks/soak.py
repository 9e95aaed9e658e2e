"""The soak test's long form: `python -m benchmarks.soak [--minutes M] [--speed X] [--out DIR]`.

Runs emacap.simulators.soak.run_soak for ``--minutes`` of session (device time; the
recorder begins no trial after it) at ``--speed`` times real time (default: an hour
at 10x, about 6 minutes of wall time), prints the report with the wall and CPU time
and the peak memory of the harness, and writes it as JSON beside the session;
figures in docs/benchmarks.md ("Soak").
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from pathlib import Path

from emacap.simulators.soak import SoakPlan, run_soak
from emacap.simulators.soak.run import analyze_saved


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="benchmarks soak")
    p.add_argument("--minutes", type=float, default=60.0, help="session length, device minutes")
    p.add_argument("--speed", type=float, default=10.0, help="device time / wall time")
    p.add_argument("--trial-s", type=float, default=5.0, help="device seconds per trial")
    p.add_argument("--out", default=None, help="folder for the session and report")
    p.add_argument("--analyze", metavar="DIR", help="report a finished run's folder again")
    a = p.parse_args(argv)
    if a.analyze:
        report = analyze_saved(a.analyze)
        print(report.summary())
        return 1 if report.problems else 0
    session_s = a.minutes * 60
    trials = max(8, int(session_s / a.trial_s))  # more than fit: the session's length ends it
    plan = SoakPlan(
        trials=trials,
        trial_s=a.trial_s,
        speed=a.speed,
        session_s=session_s,
        disconnect_every_s=max(7.0, session_s / 40),
    )
    out = Path(a.out or tempfile.mkdtemp(prefix="emacap-soak-"))
    t0, c0 = time.monotonic(), time.process_time()
    report = run_soak(plan, out)
    wall, cpu = time.monotonic() - t0, time.process_time() - c0
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    (out / "soak-report.json").write_text(json.dumps(report.to_dict(), indent=1, default=str))
    print(report.summary())
    print(f"benchmark: {wall:.0f} s wall with the analysis ({cpu:.0f} s CPU in this process), "
          f"harness peak RSS {peak_mb:.0f} MB")  # fmt: skip
    print(f"report: {out / 'soak-report.json'}")
    return 1 if report.problems else 0


if __name__ == "__main__":
    raise SystemExit(main())
