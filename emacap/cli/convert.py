"""``emacap convert IN OUT``: between .pos (V001–V003), mview .mat, EST tracks,
NDI Wave TSV exports and BIDS motion files; from XDF (LabRecorder, read only); to Praat TextGrids
(labels only).

The input format comes from the file's magic bytes (or ``.pos``/``.tsv`` suffix
for header-less V001 and TSV), the output format from OUT's extension: ``.pos``
(with a same-stem ``.wav`` when the input has audio), ``.mat``, ``.est``/``.txt``,
``.tsv``, a BIDS ``sub-…_task-…_tracksys-…_motion.tsv`` (its sidecars, the
``_emacap.json`` description and ``_audio.wav`` beside it; ``docs/bids.md``),
``.TextGrid`` (the prompt, words and phones over the audio's span). Sensor names, roles, frame and labels go wherever the target can hold
them; what it cannot is named in one warning. OUT (and its ``.wav``, or a
BIDS recording's other files) is never replaced without ``--force``.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from .common import add_input_options, option_names, read_input

NAME = "convert"


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        NAME,
        help="convert between .pos, mview .mat, EST track, NDI Wave .tsv and BIDS motion files; "
        "from .xdf; labels to .TextGrid",
        description="Convert a recording between AG50x .pos (V001/V002/V003, with its "
        "paired .wav), Haskins mview .mat, Edinburgh Speech Tools track files "
        "(.est/.txt), NDI Wave .tsv exports and BIDS motion files (OUT named "
        "sub-<label>[_ses-<label>]_task-<label>_tracksys-<label>[_run-<index>]_motion.tsv); read the MoCap and audio streams of an "
        "XDF file (LabRecorder); write a recording's labels (prompt, words, phones) as a "
        "Praat .TextGrid. The output format is chosen by OUT's extension. Sensor names and roles, the coordinate frame, provenance and labels "
        "are kept where the output can hold them (.pos V003, .mat, EST); what it cannot "
        "hold is named in one warning.",
    )
    p.add_argument("input", metavar="IN",
                   help="input file (.pos, .mat, EST track, .tsv, BIDS *_motion.tsv, .xdf)")
    p.add_argument("output", metavar="OUT",
                   help="output file: .pos, .mat, .est, .txt, .tsv, BIDS *_motion.tsv or .TextGrid")
    p.add_argument(
        "--version",
        choices=("V001", "V002", "V003"),
        help=".pos output version (default: V003, which holds names, roles, frame and "
        "labels; V002 for a V001/V002 input that has none of them); V001 needs 12 "
        "channels at 200 Hz",
    )
    p.add_argument("--est-binary", action="store_true", help="write an EST track as binary float32")
    add_input_options(p)
    p.add_argument("--force", action="store_true", help="overwrite OUT (and its .wav) if it exists")
    p.add_argument("--json", action="store_true", help="print what was written as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..errors import UsageError
    from ..formats import RECORDING_SUFFIXES, write_recording

    src, dst = Path(args.input), Path(args.output)
    if dst.is_dir():
        raise UsageError(
            f"OUT: {dst} is a folder; give the file to write (e.g. {dst / src.stem}.pos)"
        )
    if dst.suffix.lower() not in RECORDING_SUFFIXES:
        read_only = " (emacap reads XDF, it does not write it)" if dst.suffix.lower() == ".xdf" else ""
        raise UsageError(
            f"OUT: unknown extension {dst.suffix or '(none)'!r}{read_only} "
            f"(use one of {', '.join(RECORDING_SUFFIXES)})"
        )
    if dst.exists() and not args.force:
        raise UsageError(f"OUT: {dst} exists (use --force to overwrite)")
    if not dst.parent.is_dir():
        raise UsageError(f"OUT: folder {dst.parent} does not exist")
    from .common import RECORDING_OPTIONS, busy, print_json, progress

    if dst.name.endswith("_motion.tsv"):
        from ..formats.bids import BidsName, motion_files

        with option_names(RECORDING_OPTIONS):
            BidsName.parse(dst.name)
        taken = [f for f in motion_files(dst).values() if f.exists()]
        if taken and not args.force:
            raise UsageError(f"OUT: {taken[0]} exists (use --force to overwrite)")
    rec = read_input(src, args)
    wav = dst.with_suffix(".wav")
    if dst.suffix.lower() == ".pos" and rec.audio is not None and wav.exists() and not args.force:
        raise UsageError(f"OUT: {wav} exists and would get the audio (use --force to overwrite)")

    def wrap(blocks: Any, total: int) -> Any:
        return progress(blocks, total=total, desc=f"writing {dst.name}")

    ascii_est = RECORDING_SUFFIXES[dst.suffix.lower()] == "est" and not args.est_binary
    with busy(f"writing {dst.name}", enabled=not ascii_est), option_names(RECORDING_OPTIONS):
        written = write_recording(  # ascii EST has its own bar
            dst, rec, version=args.version, est_binary=args.est_binary, wrap=wrap
        )
    if args.json:
        print_json(
            {
                "input": str(src),
                "written": [str(w) for w in written],
                "n_samples": len(rec.frames),
                "n_channels": rec.layout.n_channels,
                "rate_hz": rec.rate_hz,
            }
        )
    elif RECORDING_SUFFIXES[dst.suffix.lower()] == "textgrid":
        print(f"wrote {dst}: labels only ({len(rec.info.words)} words, "
              f"{len(rec.info.phones)} phones{', the prompt' if rec.info.text else ''})")
    else:
        print(
            f"wrote {', '.join(map(str, written))}: {len(rec.frames)} frames, "
            f"{rec.layout.n_channels} channels at {rec.rate_hz:g} Hz"
        )
    return 0
