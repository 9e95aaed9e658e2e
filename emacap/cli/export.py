"""``emacap export``: write a training corpus, or check one (``docs/corpus-format.md``).

``emacap export SOURCE… --out CORPUS`` (session folders, ``.pos`` trials, mview
``.mat`` files); ``emacap export --check CORPUS [--probe]``. The work is
:func:`emacap.export.export_corpus` and :func:`emacap.export.check_corpus`.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from ..errors import UsageError
from .common import LazyChoices

NAME = "export"

#: The library's parameters as the options that set them.
OPTIONS = {
    "audio_rate_hz": "--audio-rate", "frame_rate_hz": "--frame-rate", "landmarks": "--landmarks",
    "ema_resample": "--ema-resample", "train_fraction": "--split", "seed": "--seed",
    "group_by": "--group-by", "ema_shape": "--ema-shape", "max_mismatch_s": "--max-mismatch",
    "audio_subtype": "--audio-subtype", "out": "--out", "sources": "SOURCE", "statuses": "--status",
}  # fmt: skip


def _resample_methods() -> tuple[str, ...]:
    from ..sync.resample import METHODS

    return METHODS


def _ema_shapes() -> tuple[str, ...]:
    from ..export.corpus import EMA_SHAPES

    return EMA_SHAPES


def _group_by() -> tuple[str, ...]:
    from ..export.split import GROUP_BY

    return GROUP_BY


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        NAME,
        help="export a training corpus (16 kHz audio, 50 frames/s EMA landmarks), or check one",
        description="Export session folders, .pos+.wav trials and mview .mat files as a "
        "speech-to-articulation corpus (defaults: Medina et al. 2022), or verify one with "
        "--check. Layout: docs/corpus-format.md.",
    )
    p.add_argument("sources", nargs="+", metavar="SOURCE",
                   help="session folders, .pos trials, mview .mat files (with --check: CORPUS)")
    p.add_argument("--out", metavar="CORPUS", help="corpus folder to write")
    p.add_argument("--audio-rate", type=float, default=16000.0, metavar="HZ",
                   help="audio rate (default 16000)")
    p.add_argument("--frame-rate", type=float, default=50.0, metavar="HZ",
                   help="EMA frames per second (default 50)")
    p.add_argument("--landmarks", metavar="A,B,…",
                   help="channel names, in order (default: the medina2022 ten, "
                   "TD,TB,BR,BL,TT,UL,LC,LL,LI,LJ)")
    p.add_argument("--ema-resample", choices=LazyChoices(_resample_methods), default="nearest",
                   metavar="METHOD", help="EMA at each frame's start: %(choices)s (default "
                   "nearest, ties to the earlier sample)")
    p.add_argument("--ema-shape", choices=LazyChoices(_ema_shapes), default="3d", metavar="SHAPE",
                   help="ema/<id>.npy as (n_frames, L, 3) or flat (n_frames, 3L), landmark-major: "
                   "%(choices)s (default 3d)")
    p.add_argument("--audio-subtype", choices=("PCM_16", "PCM_24", "FLOAT"), default="PCM_16",
                   help="wav sample format (default PCM_16: 16-bit integers)")
    p.add_argument("--split", type=float, default=0.8, metavar="X",
                   help="train share of the utterances (default 0.8)")
    p.add_argument("--seed", type=int, default=0, metavar="K", help="seed of the split")
    p.add_argument("--group-by", choices=LazyChoices(_group_by), default="text", metavar="KEY",
                   help="what stays in one split: %(choices)s (default text: every repetition "
                   "of a prompt)")
    p.add_argument("--no-headcorrect", action="store_true",
                   help="export positions as they are (already head-corrected, e.g. mview files)")
    p.add_argument("--status", default="ok", metavar="S,…",
                   help="trial statuses taken from sessions (default ok)")
    p.add_argument("--max-mismatch", type=float, default=1.0, metavar="S",
                   help="skip trials whose EMA and audio durations differ more (default 1 s)")
    p.add_argument("--textgrid", action="store_true",
                   help="also write textgrid/<id>.TextGrid (prompt, words, phones) aligned "
                   "to the corpus audio")
    p.add_argument("--workers", type=int, metavar="N", help="processes (default: CPU count)")
    p.add_argument("--force", action="store_true", help="replace a folder holding another corpus")
    p.add_argument("--check", action="store_true", help="verify the corpus SOURCE instead")
    p.add_argument("--probe", action="store_true",
                   help="with --check: ridge probe of the audio-EMA alignment (lags -10..+10)")
    p.add_argument("--allow-nan", action="store_true", help="with --check: NaN positions are fine")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.check:
        return _check(args)
    if args.probe or args.allow_nan:
        raise UsageError("--probe/--allow-nan: only with --check CORPUS")
    if not args.out:
        raise UsageError("--out: the corpus folder to write is required")
    from ..export import MEDINA2022_LANDMARKS, ExportSettings, export_corpus
    from .common import option_names, print_json, progress

    with option_names(OPTIONS), _option_phrases():
        settings = ExportSettings(
            audio_rate_hz=args.audio_rate, frame_rate_hz=args.frame_rate,
            landmarks=MEDINA2022_LANDMARKS if args.landmarks is None
            else tuple(n.strip() for n in args.landmarks.split(",") if n.strip()),
            ema_resample=args.ema_resample, train_fraction=args.split, seed=args.seed,
            group_by=args.group_by, head_correct=not args.no_headcorrect,
            ema_shape=args.ema_shape, audio_subtype=args.audio_subtype, statuses=tuple(args.status.split(",")),
            max_mismatch_s=args.max_mismatch, textgrid=args.textgrid,
        )  # fmt: skip
        report = export_corpus(
            args.sources, args.out, settings, force=args.force, workers=args.workers,
            progress=lambda results, n: progress(results, total=n, desc="exporting"),
        )  # fmt: skip
    if args.json:
        print_json(report)
        return 0
    print(f"wrote {report.exported} utterance(s) ({report.train} train, {report.test} test, "
          f"{report.frames} frames) to {report.out}")
    for s in report.skipped:
        print(f"skipped {s['id']}: {s['reason']}")
    for n in report.notes:
        print(f"note {n['id']}: {n['note']}")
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
    report = check_corpus(args.sources[0], allow_nan=args.allow_nan, probe=args.probe)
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
