"""``emacap qa``: the sensor quality report of one or more trials.

Prints, per trial, the verdict (OK / WARN / FAIL), the issues found and a
per-sensor table: dropout, device rms, peak speed and velocity spikes, the
rigidity of the reference sensors (with the moment one came loose) and the
anatomical ordering checks that catch swapped or mislabelled sensors. The same
code (:func:`emacap.calibration.qa_report`) runs on every trial a session records.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

NAME = "qa"

#: Library parameter → the option that sets it, for error messages.
OPTIONS = {"ref_channels": "--refs"}


def register(subparsers: Any) -> None:
    from .common import add_input_options

    p = subparsers.add_parser(
        NAME,
        help="check sensor tracking quality of trials (dropout, rms, loose or swapped sensors)",
        description="Report per-sensor dropout, rms, velocity spikes, reference-sensor rigidity "
        "(flags > 0.5 mm std and locates a sensor coming loose) and anatomical ordering "
        "(TT anterior of TB anterior of TD, UL above LL, BL left of BR) for each trial.",
    )
    p.add_argument(
        "trials",
        nargs="+",
        metavar="TRIAL",
        help=".pos file (with its .wav), trial path without suffix, session folder (every "
        "trial), mview .mat, EST or Wave .tsv",
    )
    p.add_argument("--json", action="store_true", help="print JSON (a list for several trials)")
    add_input_options(p)
    p.add_argument(
        "--refs",
        metavar="CH,CH,CH",
        help="reference channels, 1-based (default: the layout's reference sensors)",
    )
    p.add_argument(
        "--rms-threshold",
        type=float,
        default=25.0,
        metavar="X",
        help="device rms above which a sample is badly tracked (default 25)",
    )
    p.add_argument(
        "--max-speed",
        type=float,
        default=1000.0,
        metavar="MM_S",
        help="speed counted as a spike, mm/s (default 1000)",
    )
    p.add_argument(
        "--rigidity",
        type=float,
        default=0.5,
        metavar="MM",
        help="flag reference distances varying more than this (std, mm; default 0.5)",
    )
    p.add_argument("--strict", action="store_true", help="exit with status 1 if any trial FAILs")
    p.add_argument(
        "--verify",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="of a recorded session: check each trial's files against the sizes and sha256 "
        "in session.json first; a damaged, missing or unfinished trial is reported, not "
        "skipped (default: on)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..calibration import QaSettings, qa_report
    from ..errors import EmaError, UsageError
    from ..formats import list_trials
    from .common import layout_option, option_names, parse_channels, print_json, read_input

    for opt, v in (
        ("--rms-threshold", args.rms_threshold),
        ("--max-speed", args.max_speed),
        ("--rigidity", args.rigidity),
    ):
        if not v > 0:
            raise UsageError(f"{opt}: must be positive, got {v}")
    settings = QaSettings(
        rms_threshold=args.rms_threshold,
        max_speed_mm_s=args.max_speed,
        rigidity_max_std_mm=args.rigidity,
    )
    layout_option(args.layout)  # a wrong --layout is one usage error, not one per trial
    paths: list[Path] = []
    unreadable = 0
    for path in map(Path, args.trials):
        if path.is_dir():  # a session: every trial in it
            listed, known, problems = _recorded_trials(path, args.verify)
            for line in problems:  # never skipped in silence
                print(f"emacap qa: error: {line}", file=sys.stderr)
            unreadable += len(problems)
            # .pos files beside them that the manifest does not know are checked too
            trials = listed + [t for t in list_trials(path) if t.resolve() not in known]
            if not trials and not problems:
                raise UsageError(f"TRIAL: no NNNN.pos trials in folder {path}")
            paths.extend(trials)
        else:
            paths.append(path)
    reports = []
    for path in paths:
        try:
            rec = read_input(path, args)
        except EmaError as e:
            if len(paths) == 1 and not unreadable:
                raise
            # One bad file must not hide the QA of the others.
            print(f"emacap qa: error: {e}", file=sys.stderr)
            unreadable += 1
            continue
        refs = (
            None
            if args.refs is None
            else parse_channels(args.refs, rec.frames.n_channels, "--refs")
        )
        with option_names(OPTIONS):
            reports.append(qa_report(rec, ref_channels=refs, settings=settings))
    if args.json:
        dicts = [r.to_dict() for r in reports]
        print_json(dicts[0] if len(dicts) == 1 else dicts)
    elif reports:
        from .common import printable

        print(printable("\n\n".join(r.to_text() for r in reports), keep_newlines=True))
    failed = any(r.status == "fail" for r in reports)
    return 1 if unreadable or (args.strict and failed) else 0


def _recorded_trials(folder: Path, verify: bool) -> tuple[list[Path], set[Path], list[str]]:
    """The ``.pos`` of each trial a recorded session's ``session.json`` lists whose files
    are as recorded (their size; with ``verify`` their sha256), every ``.pos`` path the
    manifest names (resolved), and one line for each trial that cannot be checked (files
    missing or damaged; not finished yet). Nothing if ``folder`` has no such manifest."""
    from ..acquisition.session import MANIFEST, SESSION_FORMAT
    from ..acquisition.verify import verify_trial
    from ..errors import EmaError
    from ..formats.sidecar import read_json

    if not (folder / MANIFEST).is_file():
        return [], set(), []
    try:
        m = read_json(folder / MANIFEST)
    except EmaError:
        return [], set(), []
    if not isinstance(m, dict) or m.get("format") != SESSION_FORMAT:
        return [], set(), []
    paths, known, problems = [], set(), []
    for t in m.get("trials", []):
        check = verify_trial(folder, t, full=verify)
        name = f"{folder}: trial {check.name}"
        pos = [f["path"] for f in t.get("files") or [] if str(f.get("path", "")).endswith(".pos")]
        folder_name = "trials" if t.get("kind") in (None, "speech") else "calibration"
        known |= {(folder / q).resolve() for q in [*pos, f"{folder_name}/{check.name}.pos"]}
        if check.status == "unfinished" or (check.ok and not pos):
            problems.append(f"{name}: not finished (status {t.get('status')!r}, no .pos copy); "
                            f"run `emacap recover {folder}`")  # fmt: skip
        elif not check.ok:
            problems.append(f"{name}: {check.to_text()}")
        else:
            paths.append(folder / pos[0])
    return paths, known, problems
