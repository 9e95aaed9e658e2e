"""``emacap recover SESSION_DIR``: finish the trials a crash left behind.

Every trial still ``recording`` (the recorder died) or ``interrupted`` (a
write failed) is read as far as its file is intact, finalized like a normal
stop (sync, QA, ``.pos``/``.wav`` copies, sha256 in ``session.json``) and
marked ``recovered``; one line per trial says how much was saved, and how many
frames of a damaged file were dropped (not on disk, zero-filled, implausible, seq
not rising). Each file is read in a child process killed after ``--timeout`` s,
so a file HDF5 cannot read ends the run, not hangs it. Finished trials are not
touched. A session a recorder still holds is refused.
"""

from __future__ import annotations

import argparse
from typing import Any

NAME = "recover"


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        NAME,
        help="finalize the trials a crash or a write failure left behind",
        description="Finalize every trial of SESSION_DIR still 'recording' or 'interrupted': "
        "keep what reached the disk, fit its sync, run QA, write its .pos/.wav copies and "
        "checksums, mark it 'recovered', and report how much was saved.",
    )
    p.add_argument("session", metavar="SESSION_DIR", help="the session directory")
    p.add_argument("--json", action="store_true", help="print JSON, one object per trial")
    p.add_argument(
        "--timeout",
        type=float,
        metavar="S",
        help="give up on a trial file not read within S seconds (default: 20 s plus 0.1 s "
        "per MB of file)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from ..acquisition.recovery import recover_session
    from .common import option_names, print_json, printable

    with option_names({"timeout_s": "--timeout"}):
        results = recover_session(args.session, timeout_s=args.timeout)
    if args.json:
        print_json([asdict(r) for r in results])
    elif not results:
        print(f"{args.session}: no trial needed recovering")
    else:
        for r in results:
            print(printable(r.to_text()))
    return 1 if any(r.error for r in results) else 0
