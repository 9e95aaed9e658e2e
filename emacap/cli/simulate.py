"""``emacap simulate``: write a simulated AG501-style session, or serve a live simulator.

``--out DIR`` is a session as ``emacap record`` writes it
(:class:`emacap.acquisition.session.Session`, ``docs/session-format.md``):
``session.json`` (subject ``--subject``, default ``sim``; device
``{"url": "sim://?seed=K", "simulator": the SimConfig without its layout}``; a
protocol of one prompt per trial from :data:`PROMPTS`), ``journal.jsonl`` and per
trial ``NNNN`` (from 0001):

* ``trials/NNNN.h5``: the trial file, frames and audio blocks as fed, with the
  sync model (by the pulses) and QA; ``trials/NNNN.pos`` (AG501 V003, device
  frame, layout and :func:`~emacap.simulators.engine.trial_info` plus the
  ``record`` step: provenance with the configuration, sync channel; sample
  index = seq, frames lost by ``--drop-frames`` are NaN rows) and
  ``trials/NNNN.wav`` (speech on channel 1, sync pulses on 2), all with their
  sha256 in the manifest;
* ``trials/NNNN.truth.npz``: the ground truth (:class:`emacap.simulators.GroundTruth`),
  beside the trial's files and not in the manifest (a recorded session has none).

Trial ``i`` (0-based) uses seed ``SEED + i``. ``--biteplate`` puts the biteplate
sensors ``BPF``, ``BPL``, ``BPR`` on the layout's unused channels (Ch14-16 of
``medina2022``) and adds, after the speech trials, the session's calibration
trials in ``calibration/``: a biteplate trial, a palate trace and a rest trial
(:func:`emacap.simulators.session_writer.write_session`, which does the work).

Frames and audio are fed to the session in chunks of
:data:`~emacap.simulators.engine.PROGRESS_CHUNK_S` seconds and flushed to the
trial file chunk by chunk; but the trial's stop reads its file back whole to fit
the sync, run QA and write the copies (about 2 MB per simulated second at
its peak, the audio copied several times), and the ground truth stays in
memory until the trial ends (about 75 kB per second), hence at most
:data:`MAX_SECONDS` per trial. An ``--out`` folder that already holds a session
(``session.json``, ``journal.jsonl``, ``layout.toml`` or trial files, flat or in
``trials/``/``calibration/``) is refused without ``--force``; with ``--force``
that session's files are removed first, so the folder holds one consistent
session.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from ..errors import UsageError

__all__ = ["build_config", "register", "run"]


def __getattr__(name: str) -> Any:
    """``write_session`` and ``PROMPTS``, now in :mod:`emacap.simulators.session_writer`,
    still importable from here (loaded on first use: the CLI starts without numpy)."""
    if name in ("write_session", "PROMPTS"):
        from ..simulators import session_writer

        return getattr(session_writer, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

NAME = "simulate"
DEFAULT_SECONDS = 10.0
#: The longest trial, s: its stop holds the whole trial in memory (a 600 s trial
#: peaks at 1.3 GB resident, docs/simulator.md): 900 s is about 2 GB.
MAX_SECONDS = 900.0
MAX_SERVE_SECONDS = 24 * 3600.0  #: --seconds with --serve: at most 24 h
MAX_TRIALS = 10_000  #: --trials: at most this many


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        NAME,
        help="write a simulated session (as emacap record does, plus ground truth) or serve "
        "a simulator",
        description="Simulate an AG501-style articulograph with speech-like articulation, "
        "head motion, 48 kHz audio with sync pulses, a drifting device clock and injected "
        "faults. Writes a session to --out as emacap record does (session.json, "
        "trials/NNNN.h5, .pos and .wav) with trials/NNNN.truth.npz beside, or streams live "
        "frames with --serve.",
    )
    out = p.add_argument_group("output")
    out.add_argument("--out", metavar="DIR", help="session folder to write")
    out.add_argument("--trials", type=int, default=1, metavar="N",
                     help=f"trials (default 1, at most {MAX_TRIALS})")
    out.add_argument(
        "--seconds",
        type=float,
        metavar="S",
        help=f"seconds per trial (default {DEFAULT_SECONDS:g}, at most {MAX_SECONDS:g}: a "
        "trial is held in memory when it stops); "
        f"with --serve: serve this long (default {DEFAULT_SECONDS:g}, at most "
        f"{MAX_SERVE_SECONDS:g} s, 24 h; 0: until Ctrl-C or SIGTERM)",
    )
    out.add_argument("--subject", default="sim", metavar="ID",
                     help="the session's subject id (default sim)")
    out.add_argument("--force", action="store_true",
                     help="write into an --out folder that already holds a session, replacing it")
    out.add_argument("--json", action="store_true", help="print the session manifest as JSON")
    out.add_argument(
        "--serve",
        metavar="URL",
        help="serve live frames instead of writing files (no --out; record them with "
        "emacap capture): tcp://HOST:PORT, pty, pty://LINK or usb (EMA1 "
        "protocol), ndiwave://HOST:PORT (a simulated NDI Wave) or cs5://HOST:PORT (a "
        "simulated Carstens cs5recorder)",
    )

    sim = p.add_argument_group("simulated device")
    sim.add_argument("--seed", type=int, default=0, metavar="K", help="random seed (default 0)")
    sim.add_argument("--rate", type=float, default=250.0, metavar="HZ", help="frame rate, 100-1250")
    sim.add_argument(
        "--layout", default="medina2022", metavar="LAYOUT", help="built-in name or .toml/.json"
    )
    sim.add_argument("--noise-mm", type=float, default=0.15, metavar="X", help="sensor noise σ, mm")
    sim.add_argument("--no-head-motion", action="store_true", help="keep the head still")
    sim.add_argument("--head-max-deg", type=float, default=10.0, metavar="X", help="nod bound, °")
    sim.add_argument("--head-max-mm", type=float, default=10.0, metavar="X", help="nod bound, mm")
    sim.add_argument("--no-speech", action="store_true", help="rest posture, silent audio")
    sim.add_argument(
        "--biteplate", action="store_true",
        help="biteplate sensors BPF, BPL, BPR on the unused channels, and the session's "
        "calibration trials after the speech trials (calibration/: biteplate, palate, rest)",
    )

    clk = p.add_argument_group("clock and sync")
    clk.add_argument("--drift-ppm", type=float, default=0.0, metavar="X", help="clock drift, ppm")
    clk.add_argument(
        "--offset-ms", type=float, default=0.0, metavar="X", help="audio time of frame 0, ms"
    )
    clk.add_argument(
        "--pulse-period", type=int, metavar="FRAMES", help="frames per sync pulse (default: rate)"
    )
    clk.add_argument(
        "--sync-noise", type=float, default=0.0, metavar="X", help="noise σ on the sync channel"
    )

    flt = p.add_argument_group("faults")
    flt.add_argument(
        "--dropout-rate", type=float, default=0.0, metavar="X", help="per sensor-frame burst start"
    )
    flt.add_argument(
        "--dropout-mode", choices=("nan", "rms"), default="nan", help="NaN or high-rms dropouts"
    )
    flt.add_argument(
        "--drop-frames", type=float, default=0.0, metavar="X", help="per-frame chance of loss"
    )
    flt.add_argument(
        "--loose", metavar="SENSOR:AT_S:MM", help="a sensor comes loose at AT_S s, moving MM mm"
    )
    flt.add_argument(
        "--clock-jump", metavar="AT_S:MS", help="the device clock slips MS ms at AT_S s"
    )
    flt.add_argument(
        "--corrupt-bytes", type=float, default=0.0, metavar="X", help="(--serve) per-byte faults"
    )
    flt.add_argument(
        "--disconnect-every", type=float, metavar="S", help="(--serve) drop the link every S s"
    )
    p.set_defaults(func=run)


def _fields(text: str, option: str, kinds: tuple[type, ...], usage: str) -> list[Any]:
    parts = text.split(":")
    if len(parts) != len(kinds):
        raise UsageError(f"{option}: {text!r} is not {usage}")
    try:
        return [k(v) for k, v in zip(kinds, parts, strict=True)]
    except ValueError:
        raise UsageError(f"{option}: {text!r} is not {usage}") from None


def build_config(args: argparse.Namespace, seed: int | None = None) -> Any:
    """The :class:`~emacap.simulators.SimConfig` the options describe."""
    from ..model import SensorLayout
    from ..simulators.config import ClockJump, FaultConfig, LooseSensor, SimConfig

    loose = None
    if args.loose:
        name, at_s, mm = _fields(args.loose, "--loose", (str, float, float), "SENSOR:AT_S:MM")
        loose = LooseSensor(name, at_s, mm)
    jump = None
    if args.clock_jump:
        at_s, ms = _fields(args.clock_jump, "--clock-jump", (float, float), "AT_S:MS")
        jump = ClockJump(at_s, ms)
    faults = FaultConfig(
        dropout_rate=args.dropout_rate,
        dropout_mode=args.dropout_mode,
        loose_sensor=loose,
        dropped_frame_rate=args.drop_frames,
        corrupt_byte_rate=args.corrupt_bytes,
        disconnect_every_s=args.disconnect_every,
        clock_jump=jump,
    )
    return SimConfig(
        seed=args.seed if seed is None else seed,
        rate_hz=args.rate,
        layout=SensorLayout.load(args.layout),
        noise_mm=args.noise_mm,
        head_motion=not args.no_head_motion,
        head_max_deg=args.head_max_deg,
        head_max_mm=args.head_max_mm,
        clock_offset_s=args.offset_ms * 1e-3,
        clock_drift_ppm=args.drift_ppm,
        pulse_period=args.pulse_period,
        sync_noise=args.sync_noise,
        speech=not args.no_speech,
        biteplate=args.biteplate,
        faults=faults,
    )


def _option_error(e: UsageError) -> UsageError:
    """Name the command-line option for a SimConfig field error."""
    names = {
        "rate_hz": "--rate", "noise_mm": "--noise-mm", "head_max_deg": "--head-max-deg",
        "head_max_mm": "--head-max-mm", "clock_offset_s": "--offset-ms",
        "clock_drift_ppm": "--drift-ppm", "pulse_period": "--pulse-period",
        "sync_noise": "--sync-noise", "seed": "--seed", "faults.dropout_rate": "--dropout-rate",
        "faults.dropped_frame_rate": "--drop-frames", "faults.corrupt_byte_rate": "--corrupt-bytes",
        "faults.disconnect_every_s": "--disconnect-every", "loose_sensor": "--loose",
        "clock_jump": "--clock-jump", "layout": "--layout",
    }  # fmt: skip
    msg = str(e)
    field_name = msg.split(":", 1)[0]
    for key in sorted(names, key=len, reverse=True):
        if field_name == key or field_name.startswith(key + "."):
            return UsageError(f"{names[key]} ({field_name}):{msg.split(':', 1)[1]}")
    return e


def run(args: argparse.Namespace) -> int:
    try:
        config = build_config(args)
    except UsageError as e:
        raise _option_error(e) from None
    if args.serve:
        if args.seconds is not None and not (math.isfinite(args.seconds) and args.seconds >= 0):
            raise UsageError(f"--seconds: {args.seconds:g} is not a duration (0: serve until "
                             "Ctrl-C or SIGTERM)")
        if args.seconds is not None and args.seconds > MAX_SERVE_SECONDS:
            raise UsageError(f"--seconds: {args.seconds:g} s is more than --serve may run "
                             f"({MAX_SERVE_SECONDS:g} s, 24 h)")
        if args.out:
            raise UsageError(f"--out: --serve writes no files, it streams frames to whoever "
                             f"connects; drop --out {args.out} and record with "
                             f"'emacap capture --device URL --out FILE.pos'")
        return _serve(args, config)
    if not args.out:
        raise UsageError("--out: a session folder is required (or --serve URL)")
    if not 1 <= args.trials <= MAX_TRIALS:
        raise UsageError(f"--trials: {args.trials} is not a number of trials in 1..{MAX_TRIALS}")
    seconds = DEFAULT_SECONDS if args.seconds is None else args.seconds
    if not (math.isfinite(seconds) and seconds > 0):
        raise UsageError(f"--seconds: {seconds:g} is not a positive duration")
    if seconds > MAX_SECONDS:
        raise UsageError(f"--seconds: {seconds:g} s is more than the {MAX_SECONDS:g} s a trial may "
                         f"last (it is held in memory when it stops); use more --trials")
    from ..simulators.session_writer import session_seconds, write_session
    from .common import progress_amount

    _warn_events_after_end(config, seconds)
    total = session_seconds(config, args.trials, seconds)
    with progress_amount(total, desc="simulating", unit="s") as advance:
        manifest = write_session(Path(args.out), config, args.trials, seconds,
                                 force=args.force, subject=args.subject, on_progress=advance)
    if args.json:
        from .common import print_json

        print_json(manifest)
    else:
        kinds = [t["kind"] for t in manifest["trials"]]
        cal = [k for k in kinds if k != "speech"]
        also = f", and calibration trials ({', '.join(cal)})" if cal else ""
        print(f"wrote {kinds.count('speech')} trial(s) of {seconds:g} s{also} to {args.out}")
    return 0


def _warn_events_after_end(config: Any, seconds: float) -> None:
    """A fault scheduled after the end of every trial would silently not happen."""
    import sys

    f = config.faults
    for option, event in (("--loose", f.loose_sensor), ("--clock-jump", f.clock_jump)):
        if event is not None and event.at_s >= seconds:
            print(
                f"emacap simulate: warning: {option} at {event.at_s:g} s is after the end of "
                f"each {seconds:g} s trial: it will not happen",
                file=sys.stderr,
            )


def _serve(args: argparse.Namespace, config: Any) -> int:
    import dataclasses

    from ..simulators import EmaSimulator, servers

    # A server may run for hours: ground truth would grow without bound.
    live = dataclasses.replace(config, keep_truth=False)
    seconds = DEFAULT_SECONDS if args.seconds is None else args.seconds
    # servers.serve runs until stopped when given no seconds: that is --seconds 0
    timed = argparse.Namespace(**{**vars(args), "seconds": seconds or None})
    return int(servers.serve(args.serve, EmaSimulator(live), timed))
