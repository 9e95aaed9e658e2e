"""``emacap sync check``: fit and report the EMA ↔ audio clock model of a trial.

Reads a ``.pos`` file and its ``.wav``, finds the device's sync pulses on the
chosen audio channel (``--sync-channel``, numbered from 1 like every channel
option; default 2, the second channel), matches them to the frames with
``seq % P == 0`` (``P`` = ``--pulse-period``, default the frame rate) and prints
the fitted model and its QA flags. A ``.pos`` file has no host timestamps, so the coarse alignment
assumes audio and EMA started within half a pulse period of each other unless
``--start-offset`` says where the first frame lies in the audio.
"""

from __future__ import annotations

import argparse
import math
import re
from typing import Any

import numpy as np

NAME = "sync"


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        NAME,
        help="align EMA frames with audio through the sync pulses",
        description="Sync tools. 'check' fits the clock model (EMA seq → audio sample) "
        "of a .pos/.wav pair from the device's sync pulses and reports its quality.",
    )
    sub = p.add_subparsers(dest="sync_command", metavar="ACTION")
    c = sub.add_parser(
        "check",
        help="fit and report the clock model of a .pos/.wav pair",
        description="Find the sync pulses in the WAV, match them to the pulse frames of "
        "the .pos file, fit offset and drift robustly and print the model with its "
        "residuals and QA flags (exit status 1 with --strict if any flag is raised).",
    )
    add_pair_options(c)
    c.add_argument("--strict", action="store_true", help="exit with status 1 if any QA flag is set")
    c.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=run, _sync_parser=p)


def add_pair_options(parser: argparse.ArgumentParser) -> None:
    """The options naming a .pos/.wav pair and its sync channel (``sync check``, ``plot sync``)."""
    parser.add_argument("--pos", required=True, metavar="FILE", help="AG50x .pos file")
    parser.add_argument("--wav", required=True, metavar="FILE", help="the trial's audio")
    parser.add_argument(
        "--sync-channel",
        type=int,
        default=2,
        metavar="N",
        help="audio channel carrying the sync pulses, numbered from 1 (default 2: the second)",
    )
    parser.add_argument(
        "--pulse-period",
        type=int,
        default=None,
        metavar="FRAMES",
        help="frames between pulses; pulses mark seq %% P == 0 (default: the frame rate)",
    )
    parser.add_argument(
        "--start-offset",
        type=float,
        default=None,
        metavar="SECONDS",
        help="approximate audio time of the first frame, if audio and EMA did not start "
        "within half a pulse period of each other",
    )


def fit_pair(args: argparse.Namespace) -> tuple[Any, np.ndarray, float]:
    """Read the pair named by :func:`add_pair_options` and fit its clock model.

    Returns the :class:`~emacap.sync.SyncResult` (its notes in option terms, see
    :func:`in_option_terms`), the sync channel's samples ``(n,)`` float32 and the
    audio rate in Hz.
    """
    from ..errors import SyncError, UsageError
    from ..formats import read_pos, read_wav
    from ..sync import ClockModel, synchronize

    if args.start_offset is not None and not math.isfinite(args.start_offset):
        raise UsageError(f"--start-offset {args.start_offset}: must be a finite number of seconds")
    if args.pulse_period is not None and args.pulse_period < 1:
        raise UsageError(f"--pulse-period {args.pulse_period}: must be a positive number of frames")
    pos = read_pos(args.pos)
    samples, audio_rate = read_wav(args.wav)
    n_ch = samples.shape[1]
    if not 1 <= args.sync_channel <= n_ch:
        raise UsageError(
            f"--sync-channel {args.sync_channel}: the audio has {n_ch} channel(s), "
            f"numbered 1..{n_ch}"
        )
    channel = args.sync_channel - 1
    frames = pos.frames()
    coarse = None
    if args.start_offset is not None:
        coarse = ClockModel.nominal(
            pos.rate_hz, audio_rate, int(frames.seq[0]), args.start_offset * audio_rate
        )
    try:
        result = synchronize(
            frames,
            samples,
            frame_rate_hz=pos.rate_hz,
            audio_rate_hz=audio_rate,
            sync_channel=channel,
            pulse_period=args.pulse_period,
            coarse=coarse,
        )
    except SyncError as e:
        # the message says what is wrong; the operator also needs to know with which pair
        raise SyncError(f"{args.pos} + {args.wav}: {in_option_terms(str(e))}") from None
    result.quality.notes[:] = [in_option_terms(n) for n in result.quality.notes]
    return result, samples[:, channel], audio_rate


#: The parameters of :func:`~emacap.sync.synchronize` that sync notes name, and
#: the options that set them; ``sync_channel`` is 0-based, ``--sync-channel`` from 1.
_OPTION_OF = {
    re.compile(r"\bsync_channel=(\d+)"): lambda m: f"--sync-channel {int(m[1]) + 1}",
    re.compile(r"\bpulse_period=(\d+)"): lambda m: f"--pulse-period {m[1]}",
    re.compile(r"\bcoarse \(an approximate ClockModel\)"): lambda m: "--start-offset",
}


def in_option_terms(text: str) -> str:
    """A library sync message with its parameters named as the options that set them."""
    for pattern, option in _OPTION_OF.items():
        text = pattern.sub(option, text)
    return text


def run(args: argparse.Namespace) -> int:
    if getattr(args, "sync_command", None) != "check":
        args._sync_parser.print_help()
        return 2
    return _check(args)


def _check(args: argparse.Namespace) -> int:
    from .common import print_json

    result, _, _ = fit_pair(args)
    if args.json:
        pulses = result.pulses
        per_pulse = (
            None
            if pulses is None
            else {
                "seq": pulses.seq,
                "residual_us": pulses.residual_us(result.model),
                "used": pulses.used,
            }
        )
        print_json(
            {"pos": str(args.pos), "wav": str(args.wav), **result.to_dict(), "pulses": per_pulse}
        )
    else:
        print(_report(args.pos, args.wav, result))
    return 1 if args.strict and not result.quality.ok else 0


def _us(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.2f} µs"


def _report(pos: str, wav: str, result: Any) -> str:
    q, m = result.quality, result.model
    lines = [
        f"{pos} ↔ {wav}: sync by {q.method}",
        f"  offset          {q.offset_s:.6f} s (frame {m.seq_start} at audio sample "
        f"{m.segments[0].offset:.3f})",
        f"  drift           {q.drift_ppm:+.3f} ppm",
        f"  residual        RMS {_us(q.residual_rms_us)}, max {_us(q.residual_max_us)}",
        f"  expected error  RMS {_us(q.expected_rms_us)}, max {_us(q.expected_max_us)}",
        f"  pulses          {q.pulses_expected} expected, {q.pulses_found} found, "
        f"{q.pulses_used} used, {q.pulses_rejected} rejected, "
        f"{q.pulses_outside} outside the EMA span",
    ]
    if len(m.segments) > 1:
        for s in q.segments:
            lines.append(
                f"  segment         seq {s.seq_start}..{s.seq_end}: {s.method}, "
                f"{s.drift_ppm:+.3f} ppm"
            )
    p = result.pulses
    if p is not None and not p.used.all():
        res = p.residual_us(m)[~p.used]
        out = [f"seq {k} ({r:+.1f} µs)" for k, r in zip(p.seq[~p.used], res, strict=True)]
        more = f", and {len(out) - 5} more" if len(out) > 5 else ""
        lines.append(f"  outliers        {', '.join(out[:5])}{more}")
    lines.append(f"  flags           {', '.join(q.flags)}")
    lines += [f"  note            {n}" for n in q.notes]
    return "\n".join(lines)
