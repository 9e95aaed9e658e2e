"""``emacap palate``: trace the palate from a calibration trial.

In a palate trial the operator runs one sensor (usually the tongue tip, or a
sensor on a wand) along the palate. With the session's calibration record
(``OUT.calibration.json`` from ``emacap headcorrect --biteplate``) the sensor's
positions are head-corrected into the occlusal frame; the point cloud and its
smoothed midsagittal contour (x anterior, z up, mm) are written as JSON for the
viewer and the corpus export. The output is never one of its inputs (the
calibration record or the trial), ``--force`` or not.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from .common import add_input_options

NAME = "palate"


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        NAME,
        help="trace the palate: head-corrected points and midsagittal contour (JSON)",
        description="Head-correct a palate-tracing trial into the occlusal frame of a "
        "calibration record and extract the smoothed midsagittal palate contour.",
    )
    p.add_argument("trial", metavar="TRIAL", help="the palate-tracing .pos (or trial path)")
    p.add_argument(
        "--channel", required=True, metavar="CH", help="the tracing sensor: 1-based channel or name"
    )
    p.add_argument(
        "--calibration",
        required=True,
        metavar="CAL.json",
        help="calibration record with an occlusal frame (emacap headcorrect --biteplate)",
    )
    p.add_argument("-o", "--out", required=True, metavar="PALATE.json", help="output file")
    p.add_argument(
        "--band", type=float, default=4.0, metavar="MM",
        help="points within this distance of the midsagittal plane make the contour (default 4)",
    )
    p.add_argument("--force", action="store_true", help="replace PALATE.json if it exists")
    p.add_argument("--json", action="store_true", help="print a summary as JSON")
    add_input_options(p)
    p.set_defaults(func=run)


def _same_file(a: Path, b: Path) -> bool:
    """``a`` and ``b`` name one file (through links, ``..`` or another spelling)."""
    try:
        return a.exists() and b.exists() and a.samefile(b)
    except OSError:
        return False


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from ..calibration import SessionCalibration, trace_palate
    from ..errors import CalibrationError, UsageError
    from .common import option_names, print_json, read_input

    if not args.band > 0:
        raise UsageError(f"--band: must be positive, got {args.band}")
    out = Path(args.out)
    if not out.parent.is_dir():
        raise UsageError(f"--out: folder {out.parent} does not exist")
    for option, given in (("--calibration", args.calibration), ("TRIAL", args.trial)):
        if _same_file(out, Path(given)):
            raise UsageError(f"--out: {out} is the {option} input; write the palate elsewhere")
    if out.exists() and not args.force:
        raise UsageError(f"--out: {out} exists; --force replaces it")
    calib = SessionCalibration.load(args.calibration)
    if calib.occlusal is None:
        # Without the occlusal frame x-z is not the midsagittal plane.
        raise CalibrationError(
            f"{args.calibration}: no occlusal frame; make the record with "
            "emacap headcorrect --biteplate BP.pos --bp CH,CH,CH"
        )
    rec = read_input(args.trial, args)
    try:
        channel = rec.layout.parse_channel(args.channel)
    except UsageError as e:
        raise UsageError(f"--channel: {e}") from None
    refs = calib.channels_in(rec.layout, str(args.trial))
    with option_names({"channel": "--channel", "band_mm": "--band"}):
        trace = trace_palate(
            rec.frames,
            channel,
            refs,
            calib.reference_pose,
            calib.occlusal.transform,
            band_mm=args.band,
        )
    trace.save(out, overwrite=args.force)
    x, z = trace.contour[:, 0], trace.contour[:, 1]
    span = [float(x.min()), float(x.max())] if len(x) else None
    summary: dict[str, Any] = {
        "trial": str(args.trial),
        "channel": channel + 1,
        "sensor": rec.layout.channels[channel].name,
        "points": len(trace.points),
        "contour_points": len(trace.contour),
        "contour_x_mm": span,
        "contour_z_max_mm": float(np.max(z)) if len(z) else None,
        "out": str(out),
    }
    if args.json:
        print_json(summary)
    else:
        print(
            f"palate from {summary['sensor']} (Ch{channel + 1}): {summary['points']} points, "
            f"contour of {summary['contour_points']} points"
            + (f" from x = {span[0]:.1f} to {span[1]:.1f} mm" if span else "")
            + f"; written to {out}"
        )
    return 0
