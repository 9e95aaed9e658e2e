"""``emacap export``: write a training corpus, a BIDS motion dataset or a Hugging
Face dataset, or check a corpus (``docs/corpus-format.md``, ``docs/hf.md``).

``emacap export SOURCE… --out DIR [--format corpus|bids|hf]`` (session folders,
``.pos`` trials, mview ``.mat`` files); ``emacap export --check CORPUS [--probe]``
(or a dataset folder). The work is :func:`emacap.export.export_corpus`,
:func:`emacap.export.bids.export_bids`, :func:`emacap.export.hf.export_hf`,
:func:`emacap.export.check_corpus` and :func:`emacap.export.hf.check_hf`.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from ..errors import UsageError
from .common import LazyChoices, add_input_options, layout_option, option_names

NAME = "export"

#: The library's parameters as the options that set them.
OPTIONS = {
    "audio_rate_hz": "--audio-rate", "frame_rate_hz": "--frame-rate", "landmarks": "--landmarks",
    "ema_resample": "--ema-resample", "train_fraction": "--split", "seed": "--seed",
    "group_by": "--group-by", "ema_shape": "--ema-shape", "max_mismatch_s": "--max-mismatch",
    "audio_subtype": "--audio-subtype", "out": "--out", "sources": "SOURCE", "statuses": "--status",
    "scheduler": "--scheduler", "workers": "--workers", "textgrid": "--textgrid", "format": "--format",
    "nan": "--nan",
}  # fmt: skip

FORMATS = ("corpus", "bids", "hf")
#: The options that apply to some formats only (argparse dest → formats). Their
#: argparse default is None, so a given one is told from an absent one.
ONLY_FOR = {
    **{dest: ("corpus", "hf") for dest in (
        "audio_rate", "frame_rate", "landmarks", "ema_resample", "ema_shape", "audio_subtype",
        "split", "seed", "group_by", "no_headcorrect", "max_mismatch", "scheduler", "nan")},
    "textgrid": ("corpus", "bids"),
}  # fmt: skip
#: argparse dest → the ExportSettings field it sets (as given; absent: the default).
SETTINGS = {"audio_rate": "audio_rate_hz", "frame_rate": "frame_rate_hz", "landmarks": "landmarks",
            "ema_resample": "ema_resample", "ema_shape": "ema_shape",
            "audio_subtype": "audio_subtype", "split": "train_fraction", "seed": "seed",
            "group_by": "group_by", "max_mismatch": "max_mismatch_s", "nan": "nan"}  # fmt: skip


def _resample_methods() -> tuple[str, ...]:
    from ..sync.resample import METHODS

    return METHODS


def _ema_shapes() -> tuple[str, ...]:
    from ..export.corpus import EMA_SHAPES

    return EMA_SHAPES


def _nan_policies() -> tuple[str, ...]:
    from ..export.corpus import NAN_POLICIES

    return NAN_POLICIES


def _group_by() -> tuple[str, ...]:
    from ..export.split import GROUP_BY

    return GROUP_BY


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        NAME,
        help="export a training corpus (16 kHz audio, 50 frames/s EMA landmarks), or check one",
        description="Export session folders, .pos+.wav trials and mview .mat files as a "
        "speech-to-articulation corpus (defaults: Medina et al. 2022), the same as a Hugging "
        "Face dataset (--format hf), or as BIDS motion (--format bids); or verify a corpus or "
        "dataset with --check. Layouts: docs/corpus-format.md, docs/hf.md.",
    )
    p.add_argument("sources", nargs="+", metavar="SOURCE",
                   help="session folders, .pos trials, mview .mat files (with --check: CORPUS)")
    p.add_argument("--out", metavar="DIR", help="folder to write")
    p.add_argument("--format", choices=FORMATS, default="corpus",
                   help="corpus: the training layout (default; docs/corpus-format.md); bids: "
                   "BIDS motion; hf: a Hugging Face datasets DatasetDict (pip install "
                   "'emacap[hf]'; docs/hf.md)")
    p.add_argument("--audio-rate", type=float, metavar="HZ",
                   help="audio rate, at most 192000 (default 16000)")
    p.add_argument("--frame-rate", type=float, metavar="HZ",
                   help="EMA frames per second, at most the EMA rate; must divide the audio "
                   "rate (default 50)")
    p.add_argument("--landmarks", metavar="A,B,…",
                   help="sensor names (or aliases), in order (default: the medina2022 ten, "
                   "TD,TB,BR,BL,TT,UL,LC,LL,LI,LJ, where the layout has them all, else its "
                   "articulators)")
    p.add_argument("--ema-resample", choices=LazyChoices(_resample_methods),
                   metavar="METHOD", help="EMA at each frame's start: %(choices)s (default "
                   "nearest, ties to the earlier sample)")
    p.add_argument("--ema-shape", choices=LazyChoices(_ema_shapes), metavar="SHAPE",
                   help="ema/<id>.npy as (n_frames, L, 3) or flat (n_frames, 3L), landmark-major: "
                   "%(choices)s (default 3d)")
    p.add_argument("--audio-subtype", choices=("PCM_16", "PCM_24", "FLOAT"),
                   help="wav sample format (default PCM_16: 16-bit integers)")
    p.add_argument("--split", type=float, metavar="X",
                   help="train share of the utterances, 0 < X <= 1 (default 0.8)")
    p.add_argument("--seed", type=int, metavar="K",
                   help="seed of the split, 0 … 4294967295 (default 0)")
    p.add_argument("--nan", choices=LazyChoices(_nan_policies), metavar="POLICY",
                   help="frames where a landmark is NaN (lost): %(choices)s (default keep: "
                   "kept, counted in the manifest and noted; skip: the utterance is skipped; "
                   "interpolate: linearly in time)")
    p.add_argument("--group-by", choices=LazyChoices(_group_by), metavar="KEY",
                   help="what stays in one split: %(choices)s (default text: every repetition "
                   "of a prompt)")
    p.add_argument("--no-headcorrect", action="store_true", default=None,
                   help="export positions as they are (already head-corrected, e.g. mview files)")
    p.add_argument("--status", default="ok", metavar="S,…",
                   help="trial statuses taken from sessions, among recording, ok, bad, retake, "
                   "interrupted, recovered (default ok)")
    p.add_argument("--max-mismatch", type=float, metavar="S",
                   help="skip trials whose EMA and audio durations differ more (default 1 s)")
    p.add_argument("--textgrid", action="store_true", default=None,
                   help="also write textgrid/<id>.TextGrid (prompt, words, phones) aligned "
                   "to the corpus audio")
    p.add_argument("--workers", type=int, metavar="N",
                   help="processes, 1 … 512 (default: CPU count)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="export on a Dask cluster: its scheduler's address (tcp://host:8786; "
                   "pip install 'emacap[dask]')")
    p.add_argument("--force", action="store_true",
                   help="replace a folder holding another corpus or dataset")
    p.add_argument("--check", action="store_true",
                   help="verify the corpus (or Hugging Face dataset) SOURCE instead")
    p.add_argument("--probe", action="store_true",
                   help="with --check: ridge probe of the audio-EMA alignment (lags -10..+10)")
    p.add_argument("--allow-nan", action="store_true", help="with --check: NaN positions are fine")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    add_input_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.check:
        return _check(args)
    if args.probe or args.allow_nan:
        raise UsageError("--probe/--allow-nan: only with --check CORPUS")
    for dest, formats in ONLY_FOR.items():
        if getattr(args, dest) is not None and args.format not in formats:
            raise UsageError(f"--{dest.replace('_', '-')}: not for --format {args.format} "
                             f"(only {' and '.join(formats)})")  # fmt: skip
    if not args.out:
        raise UsageError("--out: the folder to write is required")
    if args.lenient:
        raise UsageError("--lenient: the export reads strictly (a partial sample or an "
                         "implausible position skips the trial, with its reason)")
    if args.layout is not None:
        layout_option(args.layout)  # a bad --layout fails before any trial is read
    from .common import print_json, progress

    statuses = tuple(args.status.split(","))
    phases = iter(("exporting", "converting"))  # hf: the corpus export, then its conversion
    bar = lambda items, n: progress(items, total=n, desc=next(phases, "exporting"))  # noqa: E731
    with option_names(OPTIONS), _option_phrases():
        if args.format == "bids":
            return _bids(args, statuses, bar)
        from ..export import ExportSettings, export_corpus

        given = {field: getattr(args, dest) for dest, field in SETTINGS.items()
                 if getattr(args, dest) is not None}  # fmt: skip
        if "landmarks" in given:
            given["landmarks"] = tuple(n.strip() for n in args.landmarks.split(",") if n.strip())
        settings = ExportSettings(**given, head_correct=not args.no_headcorrect,
                                  statuses=statuses, textgrid=bool(args.textgrid))  # fmt: skip
        if args.format == "hf":
            from ..export.hf import export_hf

            export = export_hf
        else:
            export = export_corpus
        extra = {"layout": args.layout} if args.layout is not None else {}
        report = export(args.sources, args.out, settings, force=args.force, workers=args.workers,
                        progress=bar, scheduler=args.scheduler, **extra)  # fmt: skip
    if args.json:
        print_json(report)
        return 0
    what = "a Hugging Face dataset" if args.format == "hf" else "a corpus"
    print(f"wrote {report.exported} utterance(s) ({report.train} train, {report.test} test, "
          f"{report.frames} frames) as {what} to {report.out}")
    for s in report.skipped:
        print(f"skipped {s['id']}: {s['reason']}")
    for n in report.notes:
        print(f"note {n['id']}: {n['note']}")
    return 0


def _bids(args: argparse.Namespace, statuses: tuple[str, ...], bar: Any) -> int:
    """``--format bids``: :func:`emacap.export.bids.export_bids`, its counts in one line."""
    from ..export.bids import export_bids
    from .common import print_json

    report = export_bids(args.sources, args.out, statuses=statuses, force=args.force,
                         textgrid=bool(args.textgrid), progress=bar, workers=args.workers,
                         layout=args.layout)  # fmt: skip
    if args.json:
        print_json(report)
        return 0
    print(f"wrote {report.recordings} recording(s) of {report.subjects} subject(s) in "
          f"{report.sessions} session(s) as a BIDS dataset to {report.out}")
    for s in report.skipped:
        print(f"skipped {s['id']}: {s['reason']}")
    return 0


#: Library phrases naming a parameter's value, as the options that set it.
_PHRASES = {"head_correct=False": "--no-headcorrect",
            "force=True": "--force"}  # fmt: skip


@contextmanager
def _option_phrases() -> Iterator[None]:
    """Library errors' ``head_correct=False`` and ``force=True`` as the options."""
    try:
        yield
    except UsageError as e:
        msg = str(e)
        for phrase, option in _PHRASES.items():
            msg = msg.replace(phrase, option)
        if msg == str(e):
            raise
        raise UsageError(msg) from None


def _check(args: argparse.Namespace) -> int:
    from ..export import check_corpus
    from .common import print_json

    if len(args.sources) != 1 or args.out:
        raise UsageError("--check: give exactly one CORPUS folder (and no --out)")
    path = args.sources[0]
    if args.format == "bids":
        raise UsageError("--check: verifies corpus and hf folders; a BIDS dataset is checked "
                         "by the bids-validator")  # fmt: skip
    if args.format == "hf" or (Path(path) / "dataset_dict.json").is_file():
        if args.probe:
            raise UsageError("--probe: only for a corpus folder (probe the corpus the dataset "
                             "was made from)")  # fmt: skip
        from ..export.hf import check_hf

        with option_names(OPTIONS):
            report = check_hf(path, allow_nan=args.allow_nan)
    else:
        report = check_corpus(path, allow_nan=args.allow_nan, probe=args.probe)
    if args.json:
        print_json(report)
    else:
        if report.probe and "peak_lag" in report.probe:
            p = report.probe
            print(f"probe: correlation peaks at lag {p['peak_lag']:+d} frames "
                  f"(r {max(p['correlation']):.3f}); L2 error {p['l2_mm']:.2f} mm, "
                  f"train mean {p['l2_mean_mm']:.2f} mm")  # fmt: skip
        for problem in report.problems:
            print(f"problem: {problem}")
        print(f"{report.path}: {report.utterances} utterance(s), "
              + ("ok" if report.ok else f"{len(report.problems)} problem(s)"))
    return 0 if report.ok else 1
