"""``emacap headcorrect``: remove head motion from a ``.pos`` trial.

The reference pose comes from ``--reference`` (a biteplate or rest trial): the
robust median of the ``--refs`` sensors over a segment. With ``--biteplate`` and
``--bp`` the output is in the occlusal frame (x anterior, y left, z up; see
``docs/calibration.md``), otherwise in the device frame of the reference pose.
The full calibration record (pose, occlusal transform, filters) is written next
to the output as ``OUT.calibration.json``; ``--calibration`` applies such a
record to more trials of the session without recomputing it.

The output keeps the input's sensor names and roles and records its frame and
calibration in the ``.pos`` header. Existing outputs are not replaced without
``--force``; a result with fewer than half of its frames corrected is refused
(naming the cause) unless ``--allow-partial``, and a biteplate given in the
wrong order is refused naming the likely swap.
"""

from __future__ import annotations

import argparse
import os
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .common import add_input_options

if TYPE_CHECKING:
    from ..calibration import FilterSettings, SessionCalibration

NAME = "headcorrect"

#: Below this share of corrected frames the result is refused (``--allow-partial``).
MIN_CORRECTED_FRACTION = 0.5

#: Library parameter → the option that sets it, for error messages.
OPTIONS = {
    "ref_channels": "--refs",
    "bp_channels": "--bp",
    "ui_channel": "--refs",
    "start_s": "--ref-start",
    "duration_s": "--ref-duration",
    "max_residual_mm": "--max-residual",
    "origin": "--origin",
    "mode": "--mode",
}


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
        help="reference sensors (>= 3), by channel (11,12,13) or name (UI,LMA,RMA); with "
        "--biteplate the first is taken as the upper incisor unless --origin front. Default: "
        "the --calibration record's references, else the layout's reference sensors",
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
        help="biteplate front, left and right sensors in BP.pos, by channel (14,15,16) or name",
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
    p.add_argument(
        "--allow-partial",
        action="store_true",
        help=f"write the result even if fewer than {MIN_CORRECTED_FRACTION:.0%}% of its frames "
        "could be corrected (default: refuse, naming the cause)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="replace OUT.pos and OUT.calibration.json if they exist",
    )
    p.add_argument("--json", action="store_true", help="print the calibration record as JSON")
    add_input_options(p)
    p.set_defaults(func=run)


def _sidecar(output: str) -> Path:
    return Path(output).with_suffix(".calibration.json")


def _check_options(args: argparse.Namespace) -> None:
    from ..errors import UsageError

    if (args.reference is None) == (args.calibration is None):
        raise UsageError("give one of --reference REF.pos or --calibration CAL.json")
    if args.calibration is not None and args.biteplate is not None:
        raise UsageError("--biteplate: the --calibration record already fixes the output frame")
    if (args.biteplate is None) != (args.bp is None):
        raise UsageError("--biteplate and --bp go together: give both or neither")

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
    if Path(args.output).suffix.lower() != ".pos":
        raise UsageError(f"-o: {args.output} must end in .pos (headcorrect writes .pos)")
    if not args.force:
        for out in (Path(args.output), _sidecar(args.output)):
            if out.exists():
                raise UsageError(f"-o: {out} exists; --force replaces it")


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


def _refs(args: argparse.Namespace, layout: Any, path: str) -> list[int]:
    """``--refs`` in ``layout`` (a warning if it names articulators, by the rule
    ``qa`` judges by), else the layout's reference sensors (3 or more)."""
    from ..calibration.qa import articulators_as_references
    from ..errors import UsageError
    from .common import parse_channels

    if args.refs is not None:
        refs = parse_channels(args.refs, layout, "--refs")
        if articulators := articulators_as_references(layout, refs):
            warnings.warn(f"--refs: {', '.join(articulators)} the layout calls articulator(s), not "
                          "references; used as references as asked", stacklevel=2)  # fmt: skip
        return refs
    refs = layout.references
    if len(refs) < 3:
        named = ", ".join(layout.names[c] for c in refs) or "none"
        where = f"--layout {args.layout}" if args.layout else f"the layout of {path}"
        raise UsageError(f"--refs: {where} has {len(refs)} reference sensor(s) ({named}); head "
                         "correction needs 3 (give --refs, e.g. --refs 11,12,13)")  # fmt: skip
    return refs


def _calibration(args: argparse.Namespace, trial: Any) -> tuple[SessionCalibration, str]:
    """The session calibration (loaded or computed) and the file it came from."""
    from ..calibration import SessionCalibration, calibrate_session
    from ..errors import UsageError
    from ..sensors import canonical_name
    from .common import parse_channels

    if args.calibration is not None:
        calib = SessionCalibration.load(args.calibration)
        if args.refs is not None:
            given = [trial.layout.names[c] for c in _refs(args, trial.layout, args.input)]

            def key(n: str) -> str:
                return canonical_name(n) or n.lower()

            if [key(n) for n in given] != [key(n) for n in calib.references]:
                raise UsageError(f"--refs: the calibration was made with the references "
                                 f"{','.join(calib.references)}, not {','.join(given)}")  # fmt: skip
        source = str(args.calibration)
    else:
        reference = _same_or_read(args.reference, [(args.input, trial)], args)
        refs = _refs(args, reference.layout, args.reference)
        biteplate = (None if args.biteplate is None else _same_or_read(
            args.biteplate, [(args.input, trial), (args.reference, reference)], args))  # fmt: skip
        bp = (None if args.bp is None or biteplate is None
              else parse_channels(args.bp, biteplate.layout, "--bp"))  # fmt: skip
        calib = calibrate_session(
            reference,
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


def _same_or_read(path: str, opened: list[tuple[str, Any]], args: argparse.Namespace) -> Any:
    """The trial at ``path``: one already read if it is the same file (one map of
    each input, not one per option that names it), else read now."""
    from .common import read_input

    for other, rec in opened:
        try:
            if os.path.samefile(path, other):
                return rec
        except OSError:
            continue  # read_input names the file that cannot be read
    return read_input(path, args, _positions_only)


def _lowpass_field(fs: FilterSettings) -> str:
    """The filter settings as one .pos header value (the JSON record has them all)."""

    def hz(v: float | None) -> str:
        return "none" if v is None else f"{v:g} Hz"

    return (
        f"articulators {hz(fs.articulator_cutoff_hz)}, references {hz(fs.reference_cutoff_hz)}, "
        f"Butterworth order {fs.order} zero-phase, gaps <= {1000 * fs.max_gap_s:g} ms filled"
    )


def _refuse_partial(cal: dict[str, Any], allow_partial: bool) -> None:
    """A mostly uncorrected result is an error, naming the cause, unless allowed."""
    from ..errors import CalibrationError

    fraction = cal["corrected_fraction"]
    if fraction >= MIN_CORRECTED_FRACTION or allow_partial:
        return
    raise CalibrationError(
        f"only {100 * fraction:.1f}% of frames could be head-corrected "
        f"({cal['head_invalid_frames']} not): {cal['head_invalid_cause']}; nothing written "
        "(--allow-partial writes it anyway)"
    )


def _positions_only(path: Any, **options: Any) -> Any:
    """A .pos trial without its audio: headcorrect writes a .pos (the audio stays put)."""
    from ..formats.trial import read_trial

    return read_trial(path, load_audio=False, **options)


def run(args: argparse.Namespace) -> int:
    from ..calibration import FilterSettings
    from ..formats.sidecar import write_json
    from .common import option_names, print_json, read_input

    _check_options(args)
    trial = read_input(args.input, args, _positions_only)
    _check_cutoffs(args, trial.rate_hz)
    filters = (
        FilterSettings.none()
        if args.no_filter
        else FilterSettings(args.art_cutoff, args.ref_cutoff, max_gap_s=args.max_gap_ms / 1000.0)
    )
    with option_names(OPTIONS):
        calib, source = _calibration(args, trial)
        plan = calib.plan(trial, filters, max_residual_mm=args.max_residual)
        cal = {**plan.calibration, "input": str(args.input)}
        _refuse_partial(cal, args.allow_partial)
    header = dict(plan.metadata.get("pos_header", {}))
    header.update(
        HeadCorrectionRefs=",".join(cal["references"]),
        HeadCorrectionReference=Path(source).name,
        Lowpass=_lowpass_field(filters),
    )
    plan.metadata["pos_header"] = header
    plan.write_pos(args.output)  # streamed a block at a time: memory stays one block
    sidecar = write_json(_sidecar(args.output), cal, overwrite=args.force)
    if args.json:
        print_json(cal)
    else:
        pose = calib.reference_pose
        print(
            f"{args.output}: {len(trial.frames)} frames in the {cal['frame']} frame; "
            f"{cal['head_invalid_frames']} frames not correctable, "
            f"{cal['interpolated_frames']} with filled gaps; "
            f"reference pose from {pose.n_used} frames ({pose.n_dropped} dropped, "
            f"residual {pose.residual_mm:.3f} mm); record in {sidecar}"
        )
    return 0
