"""``emacap sync check``: fit and report the EMA ↔ audio clock model of a trial.

Reads a ``.pos`` file and its ``.wav``, finds the device's sync pulses on the
chosen audio channel (``--sync-channel``, numbered from 1 like every channel
option; default 2, the second channel), matches them to the frames with
``seq % P == 0`` (``P`` = ``--pulse-period``, default the frame rate) and prints
the fitted model and its QA flags. A ``.pos`` file has no host timestamps, so the coarse alignment
assumes audio and EMA started within half a pulse period of each other unless
``--start-offset`` says where the first frame lies in the audio.

Mono audio beside an AG501 ``.pos`` (V002/V003) that names no sync channel is the
device's own, sample-locked to its sweeps (what Carstens' recorder writes): it
has no pulses to fit, and the report is the device-locked map (method
``device``, 192 samples per frame) with the audio's length, trailing samples and
length mismatch (:mod:`emacap.sync.device`). ``--sync-channel`` on mono audio is
an error naming the option.
"""

from __future__ import annotations

import argparse
import math
import re
from typing import Any

import numpy as np

from .common import add_input_options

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
        default=None,
        metavar="N",
        help="audio channel carrying the sync pulses, numbered from 1 (default: the one the "
        ".pos names, else 2; mono audio beside an AG501 .pos is device-locked and has none)",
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
    add_input_options(parser)


def fit_pair(args: argparse.Namespace) -> tuple[Any, np.ndarray, float]:
    """Read the pair named by :func:`add_pair_options` and fit its clock model.

    Returns the :class:`~emacap.sync.SyncResult` (its notes in option terms, see
    :func:`in_option_terms`), the sync channel's samples ``(n,)`` float32 and the
    audio rate in Hz.
    """
    from ..errors import SyncError, UsageError
    from ..formats import read_wav
    from ..sync import ClockModel, synchronize
    from ..sync.device import device_sync, is_device_recorded

    if args.start_offset is not None and not math.isfinite(args.start_offset):
        raise UsageError(f"--start-offset {args.start_offset}: must be a finite number of seconds")
    if args.pulse_period is not None and args.pulse_period < 1:
        raise UsageError(f"--pulse-period {args.pulse_period}: must be a positive number of frames")
    pos = _read_pos(args)
    samples, audio_rate = read_wav(args.wav)
    n_ch = samples.shape[1]
    device = is_device_recorded(pos.header.version, n_ch, pos.info.sync_channel)
    if args.sync_channel is not None and n_ch == 1:
        per = audio_rate / pos.rate_hz
        why = (f"beside an AG501 .pos it is device-locked ({per:g} samples per frame): leave "
               "out --sync-channel" if device else "it has no sync channel")  # fmt: skip
        raise UsageError(f"--sync-channel {args.sync_channel}: the audio is mono; {why}")
    frames = pos.frames()
    if args.sync_channel is None and device:
        seq = frames.seq
        n = int(seq[-1] - seq[0]) + 1 if len(seq) else 0
        locked = device_sync(n, pos.rate_hz, audio_rate, len(samples),
                             seq_start=int(seq[0]) if len(seq) else 0)  # fmt: skip
        return locked, samples[:, 0], audio_rate
    default = 2 if pos.info.sync_channel is None else pos.info.sync_channel + 1
    number = default if args.sync_channel is None else args.sync_channel
    if not 1 <= number <= n_ch:
        raise UsageError(
            f"--sync-channel {number}: the audio has {n_ch} channel(s), numbered 1..{n_ch}"
        )
    channel = number - 1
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


def _read_pos(args: argparse.Namespace) -> Any:
    """The ``--pos`` file, read with ``--layout``/``--lenient``."""
    from ..formats import read_pos
    from .common import read_input

    return read_input(args.pos, args, reader=read_pos)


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


def _n(v: int | None) -> str:
    return "n/a" if v is None else f"{v:+d}" if v < 0 else str(v)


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
    ]
    if q.method != "device":  # device-locked audio has no pulses
        lines.append(f"  pulses          {q.pulses_expected} expected, {q.pulses_found} found, "
                     f"{q.pulses_used} used, {q.pulses_rejected} rejected, "
                     f"{q.pulses_outside} outside the EMA span")  # fmt: skip
    if len(m.segments) > 1:
        for s in q.segments:
            lines.append(
                f"  segment         seq {s.seq_start}..{s.seq_end}: {s.method}, "
                f"{s.drift_ppm:+.3f} ppm"
            )
    if q.audio_samples is not None:
        ratio = m.nominal_ratio
        lines.append(f"  audio           {q.audio_samples} samples = {q.audio_samples / ratio:.2f} "
                     f"frames × {ratio:g}; trailing {_n(q.trailing_samples)} samples, length "
                     f"mismatch {_n(q.length_mismatch_samples)} samples "
                     f"({q.length_mismatch_frames:+.2f} frames)")  # fmt: skip
    if q.audio_coverage is not None:
        lines.append(f"  coverage        audio for {q.audio_coverage:.1%} of the EMA frames")
    p = result.pulses
    if p is not None and not p.used.all():
        res = p.residual_us(m)[~p.used]
        out = [f"seq {k} ({r:+.1f} µs)" for k, r in zip(p.seq[~p.used], res, strict=True)]
        more = f", and {len(out) - 5} more" if len(out) > 5 else ""
        lines.append(f"  outliers        {', '.join(out[:5])}{more}")
    lines.append(f"  flags           {', '.join(q.flags)}")
    lines += [f"  note            {n}" for n in q.notes]
    return "\n".join(lines)
