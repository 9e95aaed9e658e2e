"""``emacap simulate``: write a simulated AG501-style session, or serve a live simulator.

Files (``--out DIR``), per trial ``NNNN`` (from 0001):

* ``NNNN.pos``: AG501 V003 positions (device frame), with the header extras
  ``Generator`` and ``Seed`` and the description of the layout and
  :func:`~emacap.simulators.engine.trial_info` (``ChannelNames``, roles, frame,
  provenance with the configuration, sync channel); sample index = seq (frames lost
  by ``--drop-frames`` are NaN rows, filled by :class:`emacap.gaps.GapFiller`);
* ``NNNN.wav``: 2-channel 16-bit audio, speech on channel 1, sync pulses on 2;
* ``NNNN.truth.npz``: the ground truth (:class:`emacap.simulators.GroundTruth`);

plus ``layout.toml`` and ``session.json`` (layout, simulator configuration,
per-trial ground-truth summary; written by :func:`emacap.formats.sidecar.write_json`).
Trial ``i`` (0-based) uses seed ``SEED + i``.

Frames and audio stream to disk in chunks of
:data:`~emacap.simulators.engine.PROGRESS_CHUNK_S` seconds, so their memory is
bounded; the ground truth stays in memory until its trial ends (about 75 kB
per simulated second at 250 Hz), hence at most :data:`MAX_SECONDS` per trial.
An ``--out`` folder that already holds a session (``session.json``,
``layout.toml`` or trial files) is refused without ``--force``; with
``--force`` the trials of the old manifest that the new session does not write
again are removed, so the folder holds one consistent session.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from .. import __version__
from ..errors import UsageError

NAME = "simulate"
DEFAULT_SECONDS = 10.0
#: The longest trial, s: the ground truth of a trial is held in memory until it is
#: written (about 75 kB per second at 250 Hz and 16 channels: 270 MB for an hour).
MAX_SECONDS = 3600.0


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        NAME,
        help="write a simulated session (.pos + .wav + ground truth) or serve a simulator",
        description="Simulate an AG501-style articulograph with speech-like articulation, "
        "head motion, 48 kHz audio with sync pulses, a drifting device clock and injected "
        "faults. Writes NNNN.pos, NNNN.wav and NNNN.truth.npz per trial plus session.json "
        "to --out, or streams live frames with --serve.",
    )
    out = p.add_argument_group("output")
    out.add_argument("--out", metavar="DIR", help="session folder to write")
    out.add_argument("--trials", type=int, default=1, metavar="N", help="trials (default 1)")
    out.add_argument(
        "--seconds",
        type=float,
        metavar="S",
        help=f"seconds per trial (default {DEFAULT_SECONDS:g}, at most {MAX_SECONDS:g}: frames "
        "and audio stream to disk, the ground truth is held until the trial ends); "
        "with --serve: serve this long",
    )
    out.add_argument("--force", action="store_true",
                     help="write into an --out folder that already holds a session, replacing it")
    out.add_argument("--json", action="store_true", help="print the session manifest as JSON")
    out.add_argument(
        "--serve",
        metavar="URL",
        help="serve live frames instead of writing files (no --out; record them with "
        "emacap capture): tcp://HOST:PORT, pty, pty://LINK or usb (EMA1 "
        "protocol), or ndiwave://HOST:PORT (a simulated NDI Wave)",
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
        "--biteplate", action="store_true", help="biteplate sensors on the unused channels"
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
        if args.out:
            raise UsageError(f"--out: --serve writes no files, it streams frames to whoever "
                             f"connects; drop --out {args.out} and record with "
                             f"'emacap capture --device URL --out FILE.pos'")
        return _serve(args, config)
    if not args.out:
        raise UsageError("--out: a session folder is required (or --serve URL)")
    if args.trials < 1:
        raise UsageError(f"--trials: {args.trials} is not a number of trials >= 1")
    seconds = DEFAULT_SECONDS if args.seconds is None else args.seconds
    if not (math.isfinite(seconds) and seconds > 0):
        raise UsageError(f"--seconds: {seconds:g} is not a positive duration")
    if seconds > MAX_SECONDS:
        raise UsageError(f"--seconds: {seconds:g} s is more than the {MAX_SECONDS:g} s a trial may "
                         f"last (its ground truth is held in memory); use more --trials")
    _warn_events_after_end(config, seconds)
    manifest = write_session(Path(args.out), config, args.trials, seconds, force=args.force)
    if args.json:
        from .common import print_json

        print_json(manifest)
    else:
        n = manifest["trials"]
        print(f"wrote {len(n)} trial(s) of {seconds:g} s to {args.out}")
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
    return int(servers.serve(args.serve, EmaSimulator(live), args))


#: What makes a folder a session already (besides trial files).
_SESSION_FILES = ("session.json", "layout.toml")
_TRIAL_SUFFIXES = (".pos", ".wav", ".truth.npz")


def write_session(
    out: Path, config: Any, trials: int, seconds: float, *, force: bool = False
) -> dict[str, Any]:
    """Simulate ``trials`` trials into ``out``; returns the manifest (also ``session.json``).

    Trial ``i`` uses ``config`` with seed ``config.seed + i``. A folder that already
    holds a session is refused unless ``force``; then the old manifest's trials
    that are not written again are removed.
    """
    from ..formats.sidecar import write_json
    from .common import progress_amount

    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} is a file, not a session folder")
    stems = [f"{i + 1:04d}" for i in range(trials)]
    found = _session_files(out)
    if found and not force:
        raise UsageError(f"--out: {out} already holds a session ({found[0]}; use --force "
                         f"to replace it)")
    out.mkdir(parents=True, exist_ok=True)
    stale = _old_trial_files(out, stems) if force else []
    config.layout.save(out / "layout.toml")
    entries = []
    with progress_amount(trials * seconds, desc="simulating", unit="s") as advance:
        for i, stem in enumerate(stems):
            cfg = config.replace(seed=config.seed + i)
            entries.append(_write_trial(out, stem, cfg, seconds, advance))
    for path in stale:
        path.unlink(missing_ok=True)
    manifest = {
        "generator": f"emacap {__version__} simulate",
        "layout": config.layout.to_dict(),
        "config": {k: v for k, v in config.to_dict().items() if k != "layout"},
        # 0-based, like RecordingInfo.sync_channel (`sync check --sync-channel` counts from 1)
        "sync_channel": 1,
        "trials": entries,
    }
    write_json(out / "session.json", manifest)
    return manifest


def _session_files(out: Path) -> list[str]:
    """The names in ``out`` that belong to a session (sorted), if it exists."""
    if not out.is_dir():
        return []
    return sorted(p.name for p in out.iterdir()
                  if p.name in _SESSION_FILES or p.name.endswith(_TRIAL_SUFFIXES))


def _old_trial_files(out: Path, stems: list[str]) -> list[Path]:
    """Files of the old manifest's trials that a new session of ``stems`` leaves behind."""
    from ..errors import FormatError
    from ..formats.sidecar import read_json

    path = out / "session.json"
    if not path.is_file():
        return []
    try:
        old = read_json(path)
    except FormatError:
        return []  # not a manifest we wrote: nothing is known to be ours
    trials = old.get("trials") if isinstance(old, dict) else None
    keep = set(stems)
    stale = []
    for entry in trials if isinstance(trials, list) else []:
        if not isinstance(entry, dict) or entry.get("trial") in keep:
            continue
        for key in ("pos", "wav", "truth"):
            name = entry.get(key)
            # names only, inside the folder: a manifest must not reach elsewhere
            if isinstance(name, str) and name == Path(name).name and name.endswith(_TRIAL_SUFFIXES):
                stale.append(out / name)
    return stale


def _write_trial(
    out: Path, stem: str, cfg: Any, seconds: float, advance: Any
) -> dict[str, Any]:
    """Stream one simulated trial into ``.pos``, ``.wav`` and its truth; its manifest entry."""
    from ..formats.pos import PosWriter
    from ..formats.wav import WavWriter
    from ..gaps import GapFiller
    from ..simulators import EmaSimulator
    from ..simulators.engine import PROGRESS_CHUNK_S, trial_info

    extra = {"Generator": f"emacap {__version__} simulate", "Seed": str(cfg.seed)}
    sim = EmaSimulator(cfg)
    seq_indexed = GapFiller(expected_seq=0)  # sample index = seq: lost frames are NaN rows
    with PosWriter(out / f"{stem}.pos", cfg.layout.n_channels, cfg.rate_hz, version="V003",
                   extra_fields=extra, layout=cfg.layout, info=trial_info(cfg)) as pos, \
            WavWriter(out / f"{stem}.wav", cfg.audio_rate_hz, 2) as wav:  # fmt: skip
        for frames, audio, chunk_s in sim.trial_chunks(seconds, PROGRESS_CHUNK_S):
            pos.write(seq_indexed(frames))
            wav.write(audio)
            advance(chunk_s)
    truth = sim.truth
    truth.save(out / f"{stem}.truth.npz")
    return {
        "trial": stem,
        "pos": f"{stem}.pos",
        "wav": f"{stem}.wav",
        "truth": f"{stem}.truth.npz",
        "seed": cfg.seed,
        "seconds": seconds,
        "truth_summary": truth.summary(),
    }
