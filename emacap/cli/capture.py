"""``emacap capture``: a quick device check that records to AG501-compatible files.

Reads frames from any device URL (see :mod:`emacap.devices.registry`) into a
``.pos`` file, optionally with audio from a sound card into a ``.wav`` file, and
prints the device's statistics at the end.

The capture is one trial of :class:`emacap.acquisition.recorder.Recorder`
(reader threads, bounded queues, a writer thread) into
:class:`~emacap.acquisition.recorder.PosWavSink`, with no pre- or post-roll.
Frames the device lost (seq gaps) are written as NaN samples (through
:class:`emacap.gaps.GapFiller`), so that sample ``i`` of the file is always
device frame ``first_seq + i``, as in a file the AG501 software writes; the
statistics say how many were filled in. ``--seconds S`` stores exactly
``round(S × rate)`` samples: the length is counted on the device's time base,
not the host's clock.

Existing files are protected: an existing ``--out`` or ``--wav`` is refused
without ``--force``, and so is a ``.wav`` that would pair with the new ``.pos``
(same stem, see :func:`emacap.formats.trial.find_wav`) without being written
by this capture; ``--force`` removes that stale ``.wav`` once the device is
open, so old audio never sits beside new frames.

A device whose frame counter lied (stood still, repeated or went back: seq from
arrival order, or a restart, see ``docs/devices.md``) gets its ``device_seq``
provenance step written beside the ``.pos``, which cannot hold it, in
``OUT.capture.json`` (the device, its statistics and the recording's
``RecordingInfo``); an old one beside ``--out`` is removed once the device is open.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .common import add_layout_option

NAME = "capture"
MAX_SECONDS = 24 * 3600.0  #: --seconds, and --frames at the device's rate: at most 24 h
MAX_TIMEOUT_S = 3600.0  #: --timeout: at most an hour without frames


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
                        help="stop when the file holds N samples (at most 24 h of the "
                        "device's frames)")
    length.add_argument("--seconds", type=float, metavar="S",
                        help="record S seconds of device time: round(S x rate) samples, at "
                        "least one, at most 24 h")
    p.add_argument("--out", required=True, metavar="FILE.pos",
                   help="output .pos file (the suffix must be .pos)")
    p.add_argument("--wav", metavar="FILE.wav", help="also record audio to this file")
    p.add_argument("--force", action="store_true",
                   help="overwrite an existing --out/--wav, and remove an old FILE.wav that "
                   "would pair with the new --out")
    p.add_argument("--audio", metavar="DEVICE",
                   help="sound card for --wav, by name or index (default: the system default)")
    p.add_argument("--audio-channels", type=int, default=2, metavar="N",
                   help="audio channels for --wav: 1 (speech) or 2 (speech and sync; default)")
    p.add_argument("--pos-version", default="V002", choices=["V002", "V003"],
                   help=".pos header version (default V002, as the AG501 writes it; V003 "
                   "adds ChannelNames, Device and Generator)")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S",
                   help="fail if the device sends no frames for S seconds (default 5, at "
                   "most 3600)")
    p.add_argument("--json", action="store_true", help="print the statistics as JSON")
    add_layout_option(p)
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
    #: provenance steps the recorder noted (``device_seq``), and where they were written
    steps: list[tuple[str, dict[str, Any]]] = field(default_factory=list)
    sidecar: Path | None = None
    #: the device error that stopped the capture early (reported, then raised)
    failure: Exception | None = field(default=None, repr=False)


def _check_args(args: argparse.Namespace) -> None:
    from ..errors import UsageError

    if args.frames is not None and args.frames < 1:
        raise UsageError(f"--frames: {args.frames} is not a positive number of frames")
    if args.seconds is not None and not args.seconds > 0:
        raise UsageError(f"--seconds: {args.seconds} is not a positive duration")
    if args.seconds is not None and args.seconds > MAX_SECONDS:
        raise UsageError(f"--seconds: {args.seconds:g} s is more than a capture may last "
                         f"({MAX_SECONDS:g} s, 24 h)")
    if not 0 < args.timeout <= MAX_TIMEOUT_S:
        raise UsageError(f"--timeout: {args.timeout} is not a duration in (0, {MAX_TIMEOUT_S:g}] s")
    if args.audio is not None and not args.wav:
        raise UsageError("--audio: give --wav FILE.wav too (where the audio goes)")
    if args.audio_channels not in (1, 2):
        raise UsageError(f"--audio-channels: {args.audio_channels} is not 1 or 2")


def _stale_wav(args: argparse.Namespace) -> Path | None:
    """Check the output paths; the old ``.wav`` that ``--force`` must remove, if any."""
    from ..errors import UsageError
    from ..formats.trial import find_wav

    out = Path(args.out)
    for option, path, suffix in (("--out", out, ".pos"), ("--wav", args.wav, ".wav")):
        if path is None:
            continue
        path = Path(path)
        if path.suffix.lower() != suffix:
            raise UsageError(f"{option}: {path} does not end in {suffix}; capture writes "
                             f"{suffix} (convert it afterwards with emacap convert)")
        if path.is_dir():
            raise UsageError(f"{option}: {path} is a folder, not a {suffix} file")
        if path.exists() and not args.force:
            raise UsageError(f"{option}: {path} exists (use --force to overwrite it)")
    paired = find_wav(out)
    if paired is None or (args.wav and paired.resolve() == Path(args.wav).resolve()):
        return None
    if not args.force:
        raise UsageError(f"--out: {paired} would pair with the new {out.name} although it "
                         f"holds other audio (use --force to remove it, or --wav {paired})")
    return paired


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
    from ..acquisition.recorder import PosWavSink
    from ..devices import open_device
    from ..formats.pos import PosWriter

    _check_args(args)
    stale = _stale_wav(args)
    audio = _audio_capture(args) if args.wav else None
    result = CaptureResult()
    with open_device(args.device) as dev:
        info = dev.info
        rate = info.rate_hz or 0.0
        if not rate > 0:
            from ..errors import DeviceError

            raise DeviceError(f"{args.device}: the device does not say its frame rate")
        _check_length(args, rate)  # before any file is touched
        if stale is not None:
            stale.unlink(missing_ok=True)
        _sidecar(args).unlink(missing_ok=True)  # an old capture's, never beside new frames
        with PosWriter(args.out, info.n_channels, rate, version=args.pos_version,
                       extra_fields=_header_extras(args, info),
                       **_description(args, info)) as pos:
            if audio is None:
                _record(dev, PosWavSink(pos), None, args, result)
            else:
                from ..formats.wav import WavWriter

                with WavWriter(args.wav, 48000, args.audio_channels) as wav:
                    _record(dev, PosWavSink(pos, wav), audio, args, result)
    if result.steps:
        result.sidecar = _write_sidecar(args, dev, result)
    _report(args, dev, result)
    if result.failure is not None:
        raise result.failure  # after the report: what was recorded up to it is on disk
    return 130 if result.interrupted else 0


def _check_length(args: argparse.Namespace, rate_hz: float) -> None:
    """--frames at most 24 h of the device's frames; --seconds at least one frame."""
    from ..errors import UsageError

    if args.frames is not None and args.frames > MAX_SECONDS * rate_hz:
        raise UsageError(f"--frames: {args.frames} frames at {rate_hz:g} Hz is more than a "
                         f"capture may last ({round(MAX_SECONDS * rate_hz)} frames, 24 h)")
    if args.seconds is not None and round(args.seconds * rate_hz) < 1:
        raise UsageError(f"--seconds: {args.seconds:g} s is less than one frame at {rate_hz:g} Hz")


def _sidecar(args: argparse.Namespace) -> Path:
    return Path(args.out).with_suffix(".capture.json")


def _write_sidecar(args: argparse.Namespace, dev: Any, result: CaptureResult) -> Path:
    """``OUT.capture.json``: the device, its statistics and the recording's provenance."""
    from ..formats.sidecar import write_json
    from ..recording_info import RecordingInfo

    info = RecordingInfo().with_step("capture", {"device": args.device, "samples": result.samples,
                                                 "filled_nan": result.filled})
    for name, params in result.steps:
        info = info.with_step(name, params)
    record = {"pos": Path(args.out).name, "device": dev.info.to_dict(),
              "stats": dev.stats.to_dict(), "info": info.to_dict()}
    return write_json(_sidecar(args), record, overwrite=True)


def _header_extras(args: argparse.Namespace, info: Any) -> dict[str, str] | None:
    """V003 header extras naming the device; V002 stays as the AG501 writes it."""
    if args.pos_version != "V003":
        return None
    from .. import __version__

    device = " ".join(x for x in (info.model, info.serial) if x)
    return {"Device": device or args.device, "Generator": f"emacap {__version__} capture"}


def _description(args: argparse.Namespace, info: Any) -> dict[str, Any]:
    """The layout (the one rule: ``--layout``, else the device's names and roles) and
    the frame the device sends, for a V003 header, or for V002 when ``--layout`` asks
    for names (it cannot hold them and says so once)."""
    if args.pos_version != "V003" and args.layout is None and info.frame == "device":
        return {}
    from ..recording_info import CoordinateFrame, RecordingInfo
    from .common import layout_option, option_names

    with option_names({"layout": "--layout"}):
        layout = info.layout(layout_option(args.layout))
    return {"layout": layout, "info": RecordingInfo(frame=CoordinateFrame(info.frame))}


def _record(dev: Any, sink: Any, audio: Any, args: argparse.Namespace,
            result: CaptureResult) -> None:
    """One trial of the library's recorder, no pre- or post-roll, ``limit`` samples long."""
    from ..acquisition.recorder import Recorder

    start = time.monotonic()
    # Seconds count on the device's time base: S seconds are round(S × rate) samples.
    limit = args.frames if args.seconds is None else round(args.seconds * dev.info.rate_hz)
    # no reopening: the device's own reconnect (tcp, serial, usb, ndiwave) runs, and no
    # frames for --timeout, or an error it does not mend, ends the capture
    recorder = Recorder(dev, audio, preroll_s=0.0, postroll_s=0.0, frame_timeout_s=args.timeout,
                        reconnect_timeout_s=0.0)
    recorder.begin(sink, frames=limit)  # before start: no frame is read beyond the limit
    with recorder:
        try:
            _wait(recorder, limit, dev.info.rate_hz)
            stats = recorder.end(postroll=False)
        except KeyboardInterrupt:
            result.interrupted = True
            stats = recorder.end(postroll=False)
    result.samples, result.filled, result.first_seq = sink.samples, sink.filled, stats.first_seq
    result.audio_samples, result.audio_overflows = sink.audio_samples, sink.audio_overflows
    result.ended, result.failure = stats.ended, stats.failure
    result.steps = list(getattr(sink, "steps", []))
    result.seconds = time.monotonic() - start


def _wait(recorder: Any, limit: int, rate_hz: float) -> None:
    """Wait for the trial to end by itself, with a progress bar of its device time."""
    from .common import progress_amount

    done = 0
    with progress_amount(limit, desc="capture", unit="frame") as advance:
        while not recorder.wait(0.1):
            span = min(limit, round(recorder.status().seconds * rate_hz))
            advance(span - done)
            done = span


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
        "provenance": None if result.sidecar is None else str(result.sidecar),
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
    for _, params in result.steps:
        print(f"seq       {params['note']}; recorded in {result.sidecar}")
    if result.interrupted:
        print("capture interrupted", file=sys.stderr)
