"""``emacap capture``: a quick device check that records to AG501-compatible files.

Reads frames from any device URL (see :mod:`emacap.devices.registry`) into a
``.pos`` file, optionally with audio from a sound card into a ``.wav`` file, and
prints the device's statistics at the end.

Frames the device lost (seq gaps) are written as NaN samples, so that sample
``i`` of the file is always device frame ``first_seq + i``, as in a file the
AG501 software writes; the statistics say how many were filled in.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

NAME = "capture"


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        NAME,
        help="record from a device to .pos (and .wav) and print its statistics",
        description="Record frames from a device URL (sim://, serial://, tcp://, usb://, "
        "ndiwave://, replay://, lsl://) to an AG501-compatible .pos file, optionally with "
        "audio from a sound card to a .wav file, and print the device's statistics "
        "(frames, gaps, CRC errors, skipped bytes, reconnects). Lost frames are written "
        "as NaN samples so the file keeps the device's time base.",
    )
    p.add_argument("--device", required=True, metavar="URL", help="device URL, e.g. tcp://127.0.0.1:7501")
    length = p.add_mutually_exclusive_group(required=True)
    length.add_argument("--frames", type=int, metavar="N",
                        help="stop when the file holds N samples")
    length.add_argument("--seconds", type=float, metavar="S", help="record for S seconds")
    p.add_argument("--out", required=True, metavar="FILE.pos", help="output .pos file")
    p.add_argument("--wav", metavar="FILE.wav", help="also record audio to this file")
    p.add_argument("--audio", metavar="DEVICE",
                   help="sound card for --wav, by name or index (default: the system default)")
    p.add_argument("--audio-channels", type=int, default=2, metavar="N",
                   help="audio channels for --wav: 1 (speech) or 2 (speech and sync; default)")
    p.add_argument("--pos-version", default="V002", choices=["V002", "V003"],
                   help=".pos header version (default V002, as the AG501 writes it; V003 "
                   "adds ChannelNames, Device and Generator)")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S",
                   help="fail if the device sends no frames for S seconds (default 5)")
    p.add_argument("--json", action="store_true", help="print the statistics as JSON")
    p.set_defaults(func=run)


@dataclass
class CaptureResult:
    """What a capture wrote; ``filled`` samples are NaN stand-ins for lost frames."""

    samples: int = 0
    filled: int = 0
    first_seq: int | None = None
    audio_samples: int = 0
    audio_overflows: int = 0
    seconds: float = 0.0
    interrupted: bool = False
    ended: bool = False  #: a finite source (replay) ran out first
    #: the device error that stopped the capture early (reported, then raised)
    failure: Exception | None = field(default=None, repr=False)


def _check_args(args: argparse.Namespace) -> None:
    from ..errors import UsageError

    if args.frames is not None and args.frames < 1:
        raise UsageError(f"--frames: {args.frames} is not a positive number of frames")
    if args.seconds is not None and not args.seconds > 0:
        raise UsageError(f"--seconds: {args.seconds} is not a positive duration")
    if args.timeout <= 0:
        raise UsageError(f"--timeout: {args.timeout} is not a positive duration")
    if args.audio is not None and not args.wav:
        raise UsageError("--audio: give --wav FILE.wav too (where the audio goes)")
    if args.audio_channels not in (1, 2):
        raise UsageError(f"--audio-channels: {args.audio_channels} is not 1 or 2")


def _audio_capture(args: argparse.Namespace) -> Any:
    """An AudioCapture for ``--audio`` (a name, or an index when it is a number)."""
    from ..errors import DeviceNotAvailableError

    try:
        from ..devices.audio import AudioCapture
    except ImportError as e:
        raise DeviceNotAvailableError(
            f"--wav: audio capture is not available ({e}); install PortAudio and sounddevice"
        ) from None
    device: str | int | None = args.audio
    if isinstance(device, str) and device.isdigit():
        device = int(device)
    return AudioCapture(device=device, rate_hz=48000, channels=args.audio_channels)


def run(args: argparse.Namespace) -> int:
    from ..devices import open_device
    from ..formats.pos import PosWriter

    _check_args(args)
    audio = _audio_capture(args) if args.wav else None
    result = CaptureResult()
    with open_device(args.device) as dev:
        info = dev.info
        rate = info.rate_hz or 0.0
        if not rate > 0:
            from ..errors import DeviceError

            raise DeviceError(f"{args.device}: the device does not say its frame rate")
        with PosWriter(args.out, info.n_channels, rate, version=args.pos_version,
                       extra_fields=_header_extras(args, info)) as pos:
            if audio is None:
                _record(dev, pos, None, None, args, result)
            else:
                from ..formats.wav import WavWriter

                with WavWriter(args.wav, 48000, args.audio_channels) as wav, audio:
                    _record(dev, pos, audio, wav, args, result)
    _report(args, dev, result)
    if result.failure is not None:
        raise result.failure  # after the report: what was recorded up to it is on disk
    return 130 if result.interrupted else 0


def _header_extras(args: argparse.Namespace, info: Any) -> dict[str, str] | None:
    """V003 header extras naming the sensors and the device; V002 stays as the AG501 writes it."""
    if args.pos_version != "V003":
        return None
    from .. import __version__

    device = " ".join(x for x in (info.model, info.serial) if x)
    return {"ChannelNames": ",".join(info.sensor_names), "Device": device or args.device,
            "Generator": f"emacap {__version__} capture"}


def _record(dev: Any, pos: Any, audio: Any, wav: Any, args: argparse.Namespace,
            result: CaptureResult) -> None:
    """The capture loop: frames to ``pos`` (gaps filled with NaN), audio to ``wav``."""
    from ..errors import DeviceError, DeviceTimeoutError
    from .common import progress

    start = time.monotonic()
    last_data = start
    limit = args.frames

    def blocks() -> Any:
        nonlocal last_data
        while limit is None or result.samples < limit:
            now = time.monotonic()
            if args.seconds is not None and now - start >= args.seconds:
                return
            if dev.ended:
                result.ended = True
                return
            block = dev.read(timeout=0.1)
            if audio is not None:
                _drain_audio(audio, wav, result)
            if block is None:
                if time.monotonic() - last_data > args.timeout:
                    raise DeviceTimeoutError(f"{args.device}: no frames for {args.timeout:g} s")
                continue
            last_data = time.monotonic()
            yield block

    try:
        for block in progress(blocks(), desc="capture"):
            _write_block(pos, block, result, limit)
            pos.flush()
    except KeyboardInterrupt:
        result.interrupted = True
    except DeviceError as e:  # a lost link that did not come back, a silent device
        result.failure = e
    if audio is not None:
        _drain_audio(audio, wav, result)
    result.seconds = time.monotonic() - start


def _write_block(pos: Any, block: Any, result: CaptureResult, limit: int | None) -> None:
    """Append ``block``, with NaN samples for the frames missing before each of its frames."""
    seq = block.seq
    if result.first_seq is None:
        result.first_seq = int(seq[0])
    # Sample index each frame belongs at; a device restart (seq going back) is appended as is.
    at = np.maximum(seq - result.first_seq, 0)
    data = block.to_pos_array()
    out: list[np.ndarray] = []
    cursor = result.samples
    for i in range(len(block)):
        missing = int(at[i]) - cursor
        if missing > 0:
            hole = np.full((missing, block.n_channels, 7), np.nan, np.float32)
            out.append(hole)
            result.filled += missing
            cursor += missing
        out.append(data[i : i + 1])
        cursor += 1
    arr = np.concatenate(out) if len(out) > 1 else data
    if limit is not None:
        arr = arr[: max(0, limit - result.samples)]
    pos.write(arr)
    result.samples += len(arr)


def _drain_audio(audio: Any, wav: Any, result: CaptureResult) -> None:
    while (block := audio.read(timeout=0)) is not None:
        wav.write(block)
        result.audio_samples += len(block)
        result.audio_overflows += int(bool(block.overflow))


def _report(args: argparse.Namespace, dev: Any, result: CaptureResult) -> None:
    from .common import print_json

    stats = dev.stats.to_dict()
    summary: dict[str, Any] = {
        "device": dev.info.to_dict(),
        "out": args.out,
        "samples": result.samples,
        "filled_nan": result.filled,
        "first_seq": result.first_seq,
        "seconds": round(result.seconds, 3),
        "interrupted": result.interrupted,
        "error": None if result.failure is None else str(result.failure),
        "source_ended": result.ended,
        "stats": stats,
    }
    if args.wav:
        summary["wav"] = {"path": args.wav, "samples": result.audio_samples,
                          "overflows": result.audio_overflows}
    if args.json:
        print_json(summary)
        return
    info = dev.info
    print(f"device    {args.device}: {info.model} {info.serial}".rstrip())
    print(f"          {info.n_channels} channels at {info.rate_hz:g} Hz")
    print(f"wrote     {args.out}: {result.samples} samples "
          f"({result.filled} lost frames written as NaN) in {result.seconds:.2f} s"
          + ("; the source ended" if result.ended else ""))
    if args.wav:
        print(f"wrote     {args.wav}: {result.audio_samples} audio samples, "
              f"{result.audio_overflows} overflow(s)")
    print("stats     " + ", ".join(f"{k} {v}" for k, v in stats.items()))
    if result.interrupted:
        print("capture interrupted", file=sys.stderr)
