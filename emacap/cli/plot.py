"""``emacap plot``: static PNG figures of a trial, its sync fit or its sensor QA.

* ``plot trial PATH -o OUT.png`` — speech waveform and spectrogram, per-sensor
  x and z over time (untracked frames shaded), midsagittal x–z traces with the
  reference sensors marked;
* ``plot sync --pos X.pos --wav X.wav -o OUT.png`` — the pulse-fit residuals,
  the drift line and one detected edge up close (same fit as ``emacap sync check``);
* ``plot qa TRIAL -o OUT.png`` — per-sensor dropout and rms against the QA
  thresholds, reference distances over time with the moment one came loose.

An existing ``OUT.png`` is replaced only with ``--force``.

The figures are drawn by :mod:`emacap.viewer.plots` (``docs/plots.md``).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import UsageError
from .common import add_input_options, read_input
from .sync import add_pair_options, fit_pair

if TYPE_CHECKING:  # matplotlib is imported only when a figure is drawn
    from matplotlib.figure import Figure

    from ..model import Recording

NAME = "plot"
_TRIAL_HELP = ".pos (with its .wav), trial path without suffix, mview .mat, EST or Wave .tsv"


def _output_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("-o", "--out", required=True, metavar="OUT.png", help="PNG file to write")
    p.add_argument("--force", action="store_true", help="replace OUT.png if it exists")
    p.add_argument(
        "--dpi",
        type=int,
        default=100,
        metavar="N",
        help="pixels per inch (default 100: about 1280 px wide, a laptop screen)",
    )


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        NAME,
        help="draw PNG figures of a trial, its sync fit or its sensor QA",
        description="Draw a static PNG figure: 'trial' (audio, spectrogram, sensor "
        "trajectories, midsagittal view), 'sync' (pulse-fit residuals, drift, one edge "
        "close up) or 'qa' (dropout, rms, reference rigidity).",
    )
    sub = p.add_subparsers(dest="plot_command", metavar="KIND")

    t = sub.add_parser(
        "trial",
        help="audio, spectrogram, per-sensor x/z over time and the midsagittal view",
        description="Plot one trial: the speech waveform and spectrogram (when audio is "
        "attached), each sensor's x and z position over time in mm (untracked frames "
        "shaded red) and the midsagittal x-z traces with the reference sensors marked.",
    )
    t.add_argument("path", metavar="PATH", help=_TRIAL_HELP)
    t.add_argument(
        "--sensors",
        metavar="NAME,...",
        help="sensors to draw, by name, ChN or 1-based number (default: the tracked articulators)",
    )
    t.add_argument("--start", type=float, metavar="S", help="start time, s from the first frame")
    t.add_argument("--end", type=float, metavar="S", help="end time, s from the first frame")
    add_input_options(t)
    _output_options(t)
    t.set_defaults(func=run)

    s = sub.add_parser(
        "sync",
        help="pulse-fit residuals, clock drift and one edge close up",
        description="Fit the EMA/audio clock model from the sync pulses (as 'emacap sync "
        "check' does) and plot the residual of every pulse over time, the drift against "
        "the nominal rates and one detected leading edge with its sub-sample crossing.",
    )
    add_pair_options(s)
    _output_options(s)
    s.set_defaults(func=run)

    q = sub.add_parser(
        "qa",
        help="per-sensor dropout and rms bars, reference rigidity over time",
        description="Run the sensor QA of one trial (as 'emacap qa' does) and plot dropout "
        "and rms per sensor against the thresholds, and the reference sensors' pairwise "
        "distances over time with the moment one came loose.",
    )
    q.add_argument("trial", metavar="TRIAL", help=_TRIAL_HELP)
    add_input_options(q)
    q.add_argument(
        "--refs",
        metavar="CH,CH,CH",
        help="reference channels, 1-based (default: the layout's reference sensors)",
    )
    _output_options(q)
    q.set_defaults(func=run)
    p.set_defaults(func=run, _plot_parser=p)


def run(args: argparse.Namespace) -> int:
    kind = getattr(args, "plot_command", None)
    if kind is None:
        args._plot_parser.print_help()
        return 2
    from ..viewer.plots import check_dpi, check_png_path, save_png

    # fail on a bad output before reading (and maybe synchronising) anything
    out = check_png_path(args.out)
    if out.exists() and not args.force:
        raise UsageError(f"-o: {out} exists (use --force to overwrite it)")
    check_dpi(args.dpi)
    fig = {"trial": _trial, "sync": _sync, "qa": _qa}[kind](args)
    save_png(fig, out, args.dpi)
    w, h = fig.get_size_inches() * args.dpi
    print(f"wrote {out} ({int(w)}×{int(h)} px)")
    return 0


def _warn_if_truncated(wav: str | Path | None) -> None:
    """libsndfile reads a cut-off WAV quietly: say that the audio drawn is not all of it."""
    import warnings

    from ..formats.wav import riff_shortfall

    short = None if wav is None else riff_shortfall(wav)
    if short is not None:
        warnings.warn(f"{short}; plotted what is there", stacklevel=2)


def _read(args: argparse.Namespace, path: str) -> Recording:
    rec = read_input(path, args)
    _warn_if_truncated(rec.metadata.get("audio_path"))
    return rec


def _trial(args: argparse.Namespace) -> Figure:
    from ..viewer.plots import resolve_sensors, trial_figure

    rec = _read(args, args.path)
    sensors = None if args.sensors is None else resolve_sensors(rec.layout, args.sensors)
    return trial_figure(rec, sensors=sensors, start_s=args.start, end_s=args.end)


def _sync(args: argparse.Namespace) -> Figure:
    from ..viewer.plots import sync_figure

    _warn_if_truncated(args.wav)
    result, signal, _ = fit_pair(args)
    title = f"{Path(args.pos).name} ↔ {Path(args.wav).name}"
    return sync_figure(result, signal, title=title)


def _qa(args: argparse.Namespace) -> Figure:
    from ..calibration import qa_report
    from ..viewer.plots import qa_figure
    from .common import parse_channels

    rec = _read(args, args.trial)
    refs = None if args.refs is None else parse_channels(args.refs, rec.frames.n_channels, "--refs")
    return qa_figure(rec, qa_report(rec, ref_channels=refs))
