"""``emacap headcorrect``: remove head motion from a ``.pos`` trial.

The reference pose comes from ``--reference`` (a biteplate or rest trial): the
robust median of the ``--refs`` sensors over a segment. With ``--biteplate`` and
``--bp`` the output is in the occlusal frame (x anterior, y left, z up; see
``docs/calibration.md``), otherwise in the device frame of the reference pose.
The full calibration record (pose, occlusal transform, filters) is written next
to the output as ``OUT.calibration.json``; ``--calibration`` applies such a
record to more trials of the session without recomputing it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ..calibration import FilterSettings, SessionCalibration

NAME = "headcorrect"


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        NAME,
        help="head-correct a .pos trial (optionally into the biteplate occlusal frame)",
        description="Fit the reference sensors of every frame onto a reference pose, map all "
        "sensors through the inverse head motion, low-pass them, and write a .pos in the "
        "reference (or occlusal) frame. Channels are 1-based, as AG501's Ch1..Ch16.",
    )
    p.add_argument("input", metavar="IN.pos", help="the trial to correct")
    p.add_argument("-o", "--output", metavar="OUT.pos", required=True, help="corrected .pos")
    p.add_argument(
        "--refs",
        metavar="CH,CH,CH",
        help="reference sensor channels (>= 3, e.g. 11,12,13); with --biteplate the first is "
        "taken as the upper incisor unless --origin front. Default with --calibration: its refs",
    )
    p.add_argument(
        "--reference",
        metavar="REF.pos",
        help="biteplate or rest recording whose median reference pose defines the output frame",
    )
    p.add_argument(
        "--calibration",
        metavar="CAL.json",
        help="instead of --reference/--biteplate: a calibration record written by an earlier "
        "run (OUT.calibration.json)",
    )
    p.add_argument(
        "--ref-start",
        type=float,
        metavar="S",
        help="reference segment start, s (default: the segment is centred in the recording)",
    )
    p.add_argument(
        "--ref-duration",
        type=float,
        default=10.0,
        metavar="S",
        help="reference segment length, s (default 10)",
    )
    p.add_argument(
        "--biteplate", metavar="BP.pos", help="biteplate recording for the occlusal frame"
    )
    p.add_argument(
        "--bp",
        metavar="F,L,R",
        help="biteplate front, left and right channels in BP.pos (e.g. 14,15,16)",
    )
    p.add_argument(
        "--mode",
        choices=("occlusal", "normpos"),
        default="occlusal",
        help="occlusal frame origin: 'occlusal' = incisor dropped onto the biteplane "
        "(default); 'normpos' = Carstens NormPos, the incisor sensor itself",
    )
    p.add_argument(
        "--origin",
        choices=("ui", "front"),
        default="ui",
        help="occlusal mode: origin from the upper incisor (first --refs channel, "
        "default) or the biteplate front sensor",
    )
    p.add_argument(
        "--art-cutoff",
        type=float,
        default=20.0,
        metavar="HZ",
        help="articulator low-pass cut-off, Hz (default 20)",
    )
    p.add_argument(
        "--ref-cutoff",
        type=float,
        default=5.0,
        metavar="HZ",
        help="reference low-pass cut-off before the fit, Hz (default 5)",
    )
    p.add_argument("--no-filter", action="store_true", help="no low-pass and no gap filling")
    p.add_argument(
        "--max-gap-ms",
        type=float,
        default=50.0,
        metavar="MS",
        help="longest dropout bridged by spline, ms (default 50)",
    )
    p.add_argument(
        "--max-residual",
        type=float,
        default=1.5,
        metavar="MM",
        help="frames whose references fit worse than this (rms, mm) are marked invalid",
    )
    p.add_argument("--json", action="store_true", help="print the calibration record as JSON")
    p.set_defaults(func=run)


def _check_options(args: argparse.Namespace) -> None:
    from ..errors import UsageError

    if (args.reference is None) == (args.calibration is None):
        raise UsageError("give one of --reference REF.pos or --calibration CAL.json")
    if args.calibration is not None and args.biteplate is not None:
        raise UsageError("--biteplate: the --calibration record already fixes the output frame")
    if args.calibration is None and args.refs is None:
        raise UsageError("--refs: required with --reference (e.g. --refs 11,12,13)")

    if not args.max_gap_ms >= 0:
        raise UsageError(f"--max-gap-ms: must be >= 0, got {args.max_gap_ms}")
    for opt, v in (("--max-residual", args.max_residual), ("--ref-duration", args.ref_duration)):
        if not v > 0:
            raise UsageError(f"{opt}: must be positive, got {v}")
    if args.ref_start is not None and not args.ref_start >= 0:
        raise UsageError(f"--ref-start: must be >= 0 s, got {args.ref_start}")
    if Path(args.output).resolve() == Path(args.input).resolve():
        raise UsageError("-o: the output would overwrite IN.pos")
    if not Path(args.output).resolve().parent.is_dir():
        raise UsageError(f"-o: directory {Path(args.output).parent} does not exist")


def _check_cutoffs(args: argparse.Namespace, rate_hz: float) -> None:
    """Both cut-offs must lie strictly between 0 and the trial's Nyquist frequency."""
    from ..errors import UsageError

    if args.no_filter:
        return
    for opt, v in (("--art-cutoff", args.art_cutoff), ("--ref-cutoff", args.ref_cutoff)):
        if not 0 < v < rate_hz / 2:
            raise UsageError(
                f"{opt}: {v:g} Hz must lie between 0 and the Nyquist frequency "
                f"{rate_hz / 2:g} Hz of the {rate_hz:g} Hz trial"
            )


def _calibration(args: argparse.Namespace, n_channels: int) -> tuple[SessionCalibration, str]:
    """The session calibration (loaded or computed) and the file it came from."""
    from ..calibration import SessionCalibration, calibrate_session
    from ..errors import UsageError
    from ..formats import read_pos
    from .common import parse_channels

    if args.calibration is not None:
        calib = SessionCalibration.load(args.calibration)
        if args.refs is not None:
            refs = parse_channels(args.refs, n_channels, "--refs")
            if tuple(refs) != calib.ref_channels:
                have = ",".join(str(c + 1) for c in calib.ref_channels)
                raise UsageError(f"--refs: the calibration was made with --refs {have}")
        source = str(args.calibration)
    else:
        refs = parse_channels(args.refs, n_channels, "--refs")
        biteplate = None if args.biteplate is None else read_pos(args.biteplate).to_recording()
        n_bp = n_channels if biteplate is None else biteplate.frames.n_channels
        bp = None if args.bp is None else parse_channels(args.bp, n_bp, "--bp")
        calib = calibrate_session(
            read_pos(args.reference).to_recording(),
            refs,
            biteplate=biteplate,
            bp_channels=bp,
            mode=args.mode,
            origin=args.origin,
            start_s=args.ref_start,
            duration_s=args.ref_duration,
        )
        source = str(args.reference)
    return calib, source


def _lowpass_field(fs: FilterSettings) -> str:
    """The filter settings as one .pos header value (the JSON record has them all)."""

    def hz(v: float | None) -> str:
        return "none" if v is None else f"{v:g} Hz"

    return (
        f"articulators {hz(fs.articulator_cutoff_hz)}, references {hz(fs.reference_cutoff_hz)}, "
        f"Butterworth order {fs.order} zero-phase, gaps <= {1000 * fs.max_gap_s:g} ms filled"
    )


def run(args: argparse.Namespace) -> int:
    from ..calibration import FilterSettings
    from ..formats import read_pos, write_pos
    from .common import print_json, to_jsonable

    _check_options(args)
    trial = read_pos(args.input)
    _check_cutoffs(args, trial.rate_hz)
    calib, source = _calibration(args, trial.n_channels)
    filters = (
        FilterSettings.none()
        if args.no_filter
        else FilterSettings(args.art_cutoff, args.ref_cutoff, max_gap_s=args.max_gap_ms / 1000.0)
    )
    out = calib.correct(trial.to_recording(), filters, max_residual_mm=args.max_residual)
    cal = out.metadata["calibration"]
    cal["input"] = str(args.input)
    fields = {
        "CoordinateFrame": cal["frame"],
        "HeadCorrectionRefs": ",".join(str(c) for c in cal["ref_channels"]),
        "HeadCorrectionReference": Path(source).name,
        "Lowpass": _lowpass_field(filters),
    }
    write_pos(args.output, out.frames, trial.rate_hz, extra_fields=fields)
    sidecar = Path(args.output).with_suffix(".calibration.json")
    sidecar.write_text(json.dumps(to_jsonable(cal), indent=2) + "\n", "utf-8")
    if args.json:
        print_json(cal)
    else:
        pose = calib.reference_pose
        print(
            f"{args.output}: {len(out.frames)} frames in the {cal['frame']} frame; "
            f"{cal['head_invalid_frames']} frames not correctable, "
            f"{cal['interpolated_frames']} with filled gaps; "
            f"reference pose from {pose.n_used} frames ({pose.n_dropped} dropped, "
            f"residual {pose.residual_mm:.3f} mm); record in {sidecar}"
        )
    return 0
