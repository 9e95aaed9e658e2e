"""The soak test's long form: `python -m benchmarks.soak [--minutes M] [--speed X] [--out DIR]`.

Runs emacap.simulators.soak.run_soak with as many trials as fill the wall time at the
given speed (default: an hour at 10x real time) and prints the report; figures in
docs/benchmarks.md ("Soak").
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from emacap.simulators.soak import SoakPlan, run_soak


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="benchmarks soak")
    p.add_argument("--minutes", type=float, default=60.0, help="wall time to fill")
    p.add_argument("--speed", type=float, default=10.0, help="device time / wall time")
    p.add_argument("--trial-s", type=float, default=5.0, help="device seconds per trial")
    p.add_argument("--out", default=None, help="folder for the session and report")
    a = p.parse_args(argv)
    per_trial_wall = (a.trial_s + 0.6) / a.speed + 1.5  # finalize and start-up per trial
    trials = max(8, int(a.minutes * 60 / per_trial_wall))
    plan = SoakPlan(trials=trials, trial_s=a.trial_s, speed=a.speed,
                    disconnect_every_s=max(7.0, trials * a.trial_s / 20))
    out = Path(a.out or tempfile.mkdtemp(prefix="emacap-soak-"))
    report = run_soak(plan, out)
    (out / "soak-report.json").write_text(json.dumps(report.to_dict(), indent=1, default=str))
    print(report.summary())
    print(f"report: {out / 'soak-report.json'}")
    return 1 if report.problems else 0


if __name__ == "__main__":
    raise SystemExit(main())
