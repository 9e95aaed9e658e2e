"""``emacap info``: header, channels, duration and per-sensor statistics of a file.

Works on ``.pos`` (with its paired ``.wav``), ``.amp``, ``.wav``, mview ``.mat``,
EST tracks, NDI Wave ``.tsv`` exports and session folders (one summary line per
trial; a session ``emacap record`` wrote is listed from its ``session.json``:
status, frame and sample counts, duration, drops, sync and QA per trial). It shows what the data means as the file describes it (coordinate frame,
sensor names and roles, provenance, text; ``--json``: the whole
:class:`~emacap.recording_info.RecordingInfo` as ``info``). Statistics are
computed in blocks of frames, so a 1-hour memory-mapped file is never loaded
whole.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..kinematics import span_frames, speed
from .common import add_input_options, layout_option, read_input

NAME = "info"
BLOCK_FRAMES = 65536
#: Speeds are central differences over this span (s): frame-to-frame differences
#: would show sensor noise (σ 0.15 mm at 250 Hz alone gives ~50 mm/s, at 1250 Hz
#: ~250 mm/s) instead of movement; 20 ms keeps speech movements (< 15 Hz) intact.
SPEED_SPAN_S = 0.02


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        NAME,
        help="show header, channels, duration and sensor statistics of a file",
        description="Show the header, coordinate frame, channels (names and roles), "
        "provenance, duration and per-sensor statistics (mean/min/max/std of x, y, z in mm, "
        "% NaN dropout, rms, peak speed over 20 ms) of a .pos, .amp, .wav, mview .mat, EST "
        "or NDI Wave .tsv file, or summarise each trial of a session folder.",
    )
    p.add_argument("path", metavar="PATH", help="file or session folder")
    p.add_argument("--json", action="store_true", help="print JSON instead of tables")
    p.add_argument(
        "--verify",
        action="store_true",
        help="of a recorded session: compare every trial file's sha256 with session.json "
        "(default: its size only)",
    )
    add_input_options(p)
    p.set_defaults(func=run)


# --- statistics ---------------------------------------------------------------


def _finite(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


@dataclass
class _Accumulator:
    """Streaming per-channel statistics over blocks of frames (float64 sums)."""

    n_channels: int
    rate_hz: float
    frames: int = 0
    valid: np.ndarray = field(init=False)
    total: np.ndarray = field(init=False)
    total_sq: np.ndarray = field(init=False)
    low: np.ndarray = field(init=False)
    high: np.ndarray = field(init=False)
    rms_sum: np.ndarray = field(init=False)
    rms_n: np.ndarray = field(init=False)
    rms_max: np.ndarray = field(init=False)
    speed_max: np.ndarray = field(init=False)
    span: int = field(init=False)
    tail: np.ndarray | None = None

    def __post_init__(self) -> None:
        c = self.n_channels
        self.valid = np.zeros(c, np.int64)
        self.total = np.zeros((c, 3))
        self.total_sq = np.zeros((c, 3))
        self.low = np.full((c, 3), np.inf)
        self.high = np.full((c, 3), -np.inf)
        self.rms_sum = np.zeros(c)
        self.rms_n = np.zeros(c, np.int64)
        self.rms_max = np.full(c, -np.inf)
        self.speed_max = np.full(c, -np.inf)
        self.span = span_frames(self.rate_hz, SPEED_SPAN_S)

    def add(self, pos: np.ndarray, rms: np.ndarray) -> None:
        """``pos`` (n, ch, 3) mm and ``rms`` (n, ch) of consecutive frames."""
        p = np.asarray(pos, np.float64)
        ok = np.asarray(np.isfinite(p).all(axis=2))
        self.frames += p.shape[0]
        self.valid += ok.sum(axis=0)
        masked = np.where(ok[:, :, None], p, 0.0)
        self.total += masked.sum(axis=0)
        self.total_sq += (masked * masked).sum(axis=0)
        self.low = np.minimum(
            self.low, np.where(ok[:, :, None], p, np.inf).min(axis=0, initial=np.inf)
        )
        self.high = np.maximum(
            self.high, np.where(ok[:, :, None], p, -np.inf).max(axis=0, initial=-np.inf)
        )
        r = np.asarray(rms, np.float64)
        rok = np.isfinite(r)
        self.rms_sum += np.where(rok, r, 0.0).sum(axis=0)
        self.rms_n += rok.sum(axis=0)
        self.rms_max = np.maximum(
            self.rms_max, np.where(rok, r, -np.inf).max(axis=0, initial=-np.inf)
        )
        # Speed across block boundaries too: prepend the previous block's last frames.
        span = self.span
        seq = p if self.tail is None else np.concatenate([self.tail, p])
        if seq.shape[0] > span:
            step = speed(seq, self.rate_hz, span)
            self.speed_max = np.maximum(
                self.speed_max, np.where(np.isfinite(step), step, -np.inf).max(axis=0)
            )
        self.tail = seq[-span:]

    def channel(self, i: int) -> dict[str, Any]:
        n = int(self.valid[i])

        def vec(a: np.ndarray) -> list[float | None]:
            return [_finite(v) if n else None for v in a]

        mean = self.total[i] / n if n else np.full(3, np.nan)
        var = np.maximum(self.total_sq[i] / n - mean * mean, 0.0) if n else np.full(3, np.nan)
        return {
            "mean_mm": vec(mean),
            "min_mm": vec(self.low[i]),
            "max_mm": vec(self.high[i]),
            "std_mm": vec(np.sqrt(var)),
            "nan_percent": 100.0 * (1 - n / self.frames) if self.frames else None,
            "rms_mean": float(self.rms_sum[i] / self.rms_n[i]) if self.rms_n[i] else None,
            "rms_max": _finite(self.rms_max[i]),
            "peak_speed_mm_s": _finite(self.speed_max[i]),
        }


def sensor_stats(
    positions: np.ndarray,
    rms: np.ndarray,
    rate_hz: float,
    wrap: Callable[[Iterable[int], int], Iterable[int]] | None = None,
) -> list[dict[str, Any]]:
    """Per-channel statistics of ``positions`` (n, ch, 3) mm and ``rms`` (n, ch).

    Returns one dict per channel: ``mean_mm``, ``min_mm``, ``max_mm``, ``std_mm``
    (each [x, y, z], over tracked frames), ``nan_percent`` (frames with NaN
    x, y or z), ``rms_mean``, ``rms_max`` and ``peak_speed_mm_s`` (largest
    3-D speed, mm/s, as the central difference over :data:`SPEED_SPAN_S`, so
    that sensor noise does not pass for movement). ``None`` where nothing was
    tracked.
    """
    n, ch = positions.shape[:2]
    acc = _Accumulator(ch, rate_hz)
    starts: Iterable[int] = range(0, n, BLOCK_FRAMES)
    if wrap is not None:
        starts = wrap(starts, math.ceil(n / BLOCK_FRAMES))
    for s in starts:
        acc.add(positions[s : s + BLOCK_FRAMES], rms[s : s + BLOCK_FRAMES])
    return [acc.channel(i) for i in range(ch)]


# --- per-format reports ---------------------------------------------------------


def _progress(desc: str) -> Callable[[Iterable[Any], int], Iterable[Any]]:
    from .common import progress

    return lambda it, total: progress(it, total=total, desc=desc)


def _levels(path: Path, rate: float, n: int, peak: np.ndarray, rms: np.ndarray) -> dict[str, Any]:
    return {
        "path": str(path),
        "channels": int(peak.shape[0]),
        "rate_hz": rate,
        "n_samples": n,
        "duration_s": n / rate,
        "peak": [float(v) for v in peak],
        "rms_dbfs": [20 * math.log10(v) if v > 0 else None for v in rms],
    }


def _audio_summary(samples: np.ndarray, rate: float, path: Path) -> dict[str, Any]:
    """Levels of audio already in memory (mview's AUDIO element)."""
    peak = np.abs(samples).max(axis=0, initial=0.0).astype(np.float64)
    rms = np.sqrt(np.mean(np.square(samples, dtype=np.float64), axis=0)) if len(samples) else peak
    return _levels(path, rate, int(samples.shape[0]), peak, rms)


def _wav_summary(path: Path) -> dict[str, Any]:
    """Levels of a sound file, read block by block (a 1-hour WAV is ~700 MB)."""
    import warnings

    from ..formats.wav import riff_shortfall, wav_info, wav_levels

    rate = wav_info(path)[2]
    short = riff_shortfall(path)
    if short is not None:
        warnings.warn(f"{short}; the levels are of what is there", stacklevel=2)
    peak, rms, n = wav_levels(path, wrap=_progress(f"levels of {path.name}"))
    return _levels(path, rate, n, peak, rms)


def _recording_report(rec: Any, extra: dict[str, Any]) -> dict[str, Any]:
    fb = rec.frames
    stats = sensor_stats(fb.positions, fb.rms, rec.rate_hz, _progress("statistics"))
    chans = [
        {"channel": i + 1, "name": c.name, "role": c.role.value, "description": c.description, **s}
        for i, (c, s) in enumerate(zip(rec.layout.channels, stats, strict=True))
    ]
    info = rec.info
    rep: dict[str, Any] = {
        **extra,
        "layout": rec.layout.name,
        "n_channels": rec.layout.n_channels,
        "rate_hz": rec.rate_hz,
        "n_samples": len(fb),
        "duration_s": rec.duration_s,
        "frame": info.frame.value,
        "channels": chans,
        "info": info.to_dict(),
    }
    if rec.audio is not None and rec.audio_rate_hz:
        rep["audio"] = _audio_summary(rec.audio, rec.audio_rate_hz, Path(rec.source or ""))
    elif rec.metadata.get("audio_path"):
        rep["audio"] = _audio_file_summary(Path(rec.metadata["audio_path"]))
        if rep["audio"] is None:
            del rep["audio"]
    return rep


def _audio_file_summary(path: Path) -> dict[str, Any] | None:
    """:func:`_wav_summary` of the audio beside a positions file, or a warning and None
    when it cannot be read (an empty ``.wav`` left by a crash): the positions are
    still worth describing."""
    import warnings

    from ..errors import FormatError

    try:
        return _wav_summary(path)
    except FormatError as e:
        warnings.warn(f"{e}; described without its audio", stacklevel=2)
        return None


def _report(path: Path, kind: str, args: argparse.Namespace) -> dict[str, Any]:
    base: dict[str, Any] = {"path": str(path), "format": kind}
    if kind == "pos":
        from functools import partial

        from ..formats.trial import read_trial

        # The .wav is summarised block by block from its file, not loaded whole.
        rec = read_input(path, args, reader=partial(read_trial, load_audio=False))
        meta = rec.metadata
        base.update(
            version=meta["pos_version"],
            header=meta["pos_header"],
            header_size=meta["pos_header_size"],
        )
        return _recording_report(rec, base)
    if kind in ("mview", "wave_tsv", "bids", "xdf", "h5"):
        return _recording_report(read_input(path, args), base)
    if kind == "textgrid":
        from ..formats.textgrid import read_textgrid

        tg = read_textgrid(path)  # labels only: shown as the file's header lines
        return {**base, "header": {"span_s": f"{tg.start_s:g} {tg.end_s:g}", "text": tg.text,
                                   "words": " ".join(w.label for w in tg.words),
                                   "phones": str(len(tg.phones))}}  # fmt: skip
    if kind == "est":
        rec = read_input(path, args)
        return _recording_report(rec, {**base, "header": rec.metadata["est_header"]})
    if kind == "amp":
        return _amp_report(path, base, args)
    if kind == "wav":
        return {**base, "audio": _wav_summary(path)}
    raise AssertionError(kind)


def _amp_report(path: Path, base: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    """Header, calibration and amplitude range per channel of an ``.amp`` file."""
    from ..formats import read_amp
    from ..formats.pos import resolve_layout

    a = read_amp(path, lenient=args.lenient)
    lay = resolve_layout(layout_option(args.layout), a.n_channels, path)
    amp = np.asarray(a.data)
    return {
        **base,
        "version": a.header.version,
        "header": {k: v for k, v in a.header.fields.items() if not k.startswith("Calf_")},
        "layout": lay.name,
        "n_channels": a.n_channels,
        "rate_hz": a.rate_hz,
        "n_samples": a.n_samples,
        "duration_s": a.duration_s,
        "channels": [
            {
                "channel": i + 1,
                "name": c.name,
                "role": c.role.value,
                "calibration": a.calibration[i].tolist(),
                "amp_min": float(np.nanmin(amp[:, i])) if a.n_samples else None,
                "amp_max": float(np.nanmax(amp[:, i])) if a.n_samples else None,
                "nan_percent": 100 * float(np.isnan(amp[:, i]).any(axis=1).mean())
                if a.n_samples
                else None,
            }
            for i, c in enumerate(lay.channels)
        ],
    }


def _session_report(folder: Path, args: argparse.Namespace) -> dict[str, Any]:
    from ..errors import FormatError
    from ..formats.carstens import carstens_folder
    from ..sync.device import folder_trial_sync
    from .common import progress

    listed = carstens_folder(folder)  # headers only: frames, audio samples, the device sync
    found = [t.pos for t in listed]
    device = {t.pos: folder_trial_sync(t) for t in listed}
    trials: list[dict[str, Any]] = []
    for t in progress(found, desc="trials"):
        try:
            rep = _report(t, "pos", args)
        except FormatError as e:  # one bad file must not hide the others (a bad option does)
            trials.append({"trial": t.stem, "path": str(t), "error": str(e)})
            continue
        # Dropout of the sensors in use: unused channels are NaN by design.
        used = [c for c in rep["channels"] if c["role"] != "unused"]
        nan = [c["nan_percent"] for c in used if c["nan_percent"] is not None]
        trials.append(
            {
                "trial": t.stem,
                "path": str(t),
                "n_channels": rep["n_channels"],
                "rate_hz": rep["rate_hz"],
                "n_samples": rep["n_samples"],
                "duration_s": rep["duration_s"],
                "audio_duration_s": rep["audio"]["duration_s"] if "audio" in rep else None,
                "nan_percent": sum(nan) / len(nan) if nan else None,
                "layout": rep["layout"],
                **_device_figures(device[t]),
            }
        )
    return {
        "path": str(folder),
        "format": "session",
        "n_trials": len(trials),
        "n_unreadable": sum("error" in t for t in trials),
        "duration_s": sum(t.get("duration_s", 0.0) for t in trials),
        "trials": trials,
    }


def _device_figures(result: Any) -> dict[str, Any]:
    """A trial's audio samples and sync as a session listing shows them: ``device`` with
    its trailing samples and flags for the AG501's own audio, else no sync (None)."""
    if result is None:
        return {"audio_samples": None, "sync": None, "trailing_samples": None, "sync_flags": []}
    q = result.quality
    return {"audio_samples": q.audio_samples, "sync": q.method,
            "trailing_samples": q.trailing_samples,
            "sync_flags": [f for f in q.flags if not f.startswith("sync: ")]}  # fmt: skip


def _sync_cell(t: dict[str, Any]) -> str:
    if not t.get("sync"):
        return "-"
    trailing = t.get("trailing_samples")
    text = t["sync"] + (f" +{trailing}" if trailing is not None else "")
    return text + "".join(f" {f}" for f in t.get("sync_flags", []))


def _recorded_session(path: Path, verify: bool = False) -> dict[str, Any] | None:
    """A recorded session directory (``emacap record``: docs/session-format.md), from its
    manifest, one entry per trial, each trial's files checked against it (their size,
    and with ``verify`` their sha256); None if ``path`` is not one."""
    from ..acquisition.session import MANIFEST, SESSION_FORMAT
    from ..acquisition.verify import verify_trial
    from ..formats.sidecar import read_json

    if not (path.is_dir() and (path / MANIFEST).is_file()):
        return None
    m = read_json(path / MANIFEST)
    if not isinstance(m, dict) or m.get("format") != SESSION_FORMAT:
        return None
    trials = []
    for t in m.get("trials", []):
        counts, quality = t.get("counts") or {}, (t.get("sync") or {}).get("quality") or {}
        trials.append({
            "id": t["id"], "name": t["name"], "kind": t["kind"], "status": t["status"],
            "prompt": t["prompt"]["text"], "frames": counts.get("frames"),
            "audio_samples": counts.get("audio_samples"), "duration_s": counts.get("duration_s"),
            "gaps": counts.get("gaps"), "dropped": sum((counts.get("dropped") or {}).values()),
            "sync": quality.get("method"), "sync_residual_max_us": quality.get("residual_max_us"),
            "sync_error": t.get("sync_error"), "qa": (t.get("qa") or {}).get("status"),
            "notes": t.get("notes", []), "error": t.get("error"),
            "files": verify_trial(path, t, full=verify).to_dict(),
        })  # fmt: skip
    return {"path": str(path), "format": "recorded-session", "subject": m.get("subject"),
            "created": m.get("created"), "device": m.get("device"), "n_trials": len(trials),
            "duration_s": sum(t["duration_s"] or 0.0 for t in trials), "trials": trials,
            "n_damaged": sum(t["files"]["status"] in ("damaged", "missing") for t in trials),
            "verified": "sha256" if verify else "size"}  # fmt: skip


def _recorded_text(rep: dict[str, Any]) -> str:
    out = [f"session   {rep['path']}: subject {rep['subject']}, {rep['n_trials']} trials, "
           f"{rep['duration_s']:.3f} s of EMA"]
    rows = [
        [t["name"], t["kind"], _file_status(t), str(t["frames"] if t["frames"] is not None else "-"),
         str(t["audio_samples"] if t["audio_samples"] is not None else "-"),
         _f(t["duration_s"], ".3f"), str(t["dropped"]),
         t["sync"] or ("none" if t["status"] == "recording" else f"failed ({t['sync_error']})"),
         t["qa"] or "-", t["prompt"][:40]]
        for t in rep["trials"]
    ]  # fmt: skip
    cut = [t["name"] for t in rep["trials"] if t["status"] == "recording"]
    hint = [f"trial {', '.join(cut)} still 'recording': cut off by a crash (its seconds are not "
            f"counted yet); run `emacap recover {rep['path']}` to finish it"] if cut else []
    bad = [f"trial {t['name']}: {t['files']['status']}: "
           + "; ".join(f"{q['path']}: {q['detail']}" for q in t["files"]["problems"])
           for t in rep["trials"] if t["files"]["status"] in ("damaged", "missing")]  # fmt: skip
    return "\n".join(out + _table(rows, ["trial", "kind", "status", "frames", "samples",
                                         "seconds", "dropped", "sync", "qa", "prompt"])
                     + bad + hint)  # fmt: skip


def _file_status(t: dict[str, Any]) -> str:
    """The status column: the manifest's, or ``damaged``/``missing`` when its files are."""
    got = t["files"]["status"]
    return got if got in ("damaged", "missing") else t["status"]


# --- text output ----------------------------------------------------------------


def _f(v: Any, spec: str = ".1f") -> str:
    return "-" if v is None else format(v, spec)


def _table(rows: list[list[str]], header: list[str]) -> list[str]:
    """Aligned columns: the first three (ch, name, role) left, numbers right."""
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]

    def line(r: list[str]) -> str:
        cells = zip(r, widths, strict=True)
        return "  ".join(c.rjust(w) if i > 2 else c.ljust(w) for i, (c, w) in enumerate(cells))

    return [line(header), *(line(r) for r in rows)]


def _text(rep: dict[str, Any]) -> str:
    if rep["format"] == "recorded-session":
        return _recorded_text(rep)
    out = [f"file      {rep['path']}"]
    if rep["format"] == "session":
        out.append(f"session   {rep['n_trials']} trials, {rep['duration_s']:.3f} s of EMA")
        rows = [
            [t["trial"], f"{t['n_channels']}", f"{t['rate_hz']:g}", f"{t['n_samples']}",
             f"{t['duration_s']:.3f}", _f(t["audio_duration_s"], ".3f"),
             _f(t["audio_samples"], "d"), _f(t["nan_percent"]), _sync_cell(t)]
            if "error" not in t else [t["trial"], *["-"] * 8]
            for t in rep["trials"]
        ]  # fmt: skip
        out += _table(rows, ["trial", "ch", "Hz", "frames", "seconds", "audio s", "samples",
                             "NaN%", "sync"])  # fmt: skip
        out += [f"{t['trial']}  unreadable: {t['error']}" for t in rep["trials"] if "error" in t]
        return "\n".join(out)
    version = f" {rep['version']}" if "version" in rep else ""
    out.append(f"format    {rep['format']}{version}")
    from ..formats._describe import KEY_INFO

    sep = " " if rep["format"] == "est" else "="  # as the file writes its header lines
    for i, (k, v) in enumerate(rep.get("header", {}).items()):
        if k == KEY_INFO:  # one long JSON line: the lines below (and --json) show what it says
            v = f"({len(v)} characters of JSON: the description shown below; --json has it all)"
        out.append(f"{'header' if i == 0 else '':10}{k}{sep}{v}")
    if "n_channels" in rep:
        out.append(
            f"channels  {rep['n_channels']} at {rep['rate_hz']:g} Hz, layout {rep['layout']}"
            + (f", {rep['frame']} frame" if rep.get("frame") else "")
        )
        out.append(f"duration  {rep['duration_s']:.3f} s ({rep['n_samples']} samples)")
    out += _info_lines(rep.get("info"))
    a = rep.get("audio")
    if a:
        levels = ", ".join(_f(v, ".1f") for v in a["rms_dbfs"])
        out.append(
            f"audio     {a['channels']} ch at {a['rate_hz']:g} Hz, {a['duration_s']:.3f} s, "
            f"rms {levels} dBFS ({a['path']})"
        )
    chans = rep.get("channels", [])
    if chans and "mean_mm" in chans[0]:
        hdr = ["ch", "name", "role", "mean x", "y", "z", "std x", "y", "z", "min x", "y", "z",
               "max x", "y", "z", "NaN%", "rms mean", "rms max", "peak mm/s"]  # fmt: skip
        rows = [
            [str(c["channel"]), c["name"], c["role"],
             *(_f(v) for key in ("mean_mm", "std_mm", "min_mm", "max_mm") for v in c[key]),
             _f(c["nan_percent"]), _f(c["rms_mean"], ".2f"), _f(c["rms_max"], ".2f"),
             _f(c["peak_speed_mm_s"], ".0f")]
            for c in chans
        ]  # fmt: skip
        out += ["", *_table(rows, hdr)]
    elif chans:
        rows = [
            [str(c["channel"]), c["name"], c["role"], _f(c["amp_min"], ".4g"),
             _f(c["amp_max"], ".4g"), _f(c["nan_percent"]),
             " ".join(f"{v:.4g}" for v in c["calibration"])]
            for c in chans
        ]  # fmt: skip
        out += [
            "",
            *_table(rows, ["ch", "name", "role", "amp min", "amp max", "NaN%", "calibration"]),
        ]
    return "\n".join(out)


def _info_lines(info: dict[str, Any] | None) -> list[str]:
    """Provenance, labels and records of a recording's info, one line each."""
    if not info:
        return []
    out = []
    prov = info["provenance"]
    if prov["sources"]:
        tool = f" ({prov['tool']})" if prov["tool"] else ""
        out.append(f"source    {' <- '.join(prov['sources'])}{tool}")
    for i, step in enumerate(prov["steps"]):
        params = ", ".join(
            f"{k}={v}"
            for k, v in step["params"].items()
            if len(str(v)) <= 40  # no big records
        )
        out.append(
            f"{'steps' if i == 0 else '':10}{step['name']}({params}) {step['tool']}".rstrip()
        )
    if info["text"]:
        out.append(f"text      {info['text']}")
    for key in ("words", "phones"):
        if info[key]:
            labels = " ".join(w["label"] for w in info[key])
            out.append(f"{key:10}{len(info[key])}: {labels[:200]}")
    records = [k for k in ("sync", "calibration") if info[k] is not None]
    if info["sync_channel"] is not None:
        records.append(f"sync pulse on audio channel {info['sync_channel'] + 1}")
    if records:
        out.append(f"records   {', '.join(records)}")
    return out


def run(args: argparse.Namespace) -> int:
    from ..formats import detect_format
    from .common import RECORDING_OPTIONS, option_names, print_json, printable, warnings_as_lines

    path = Path(args.path)
    layout_option(args.layout)  # a bad --layout fails before any file is read
    recorded = _recorded_session(path, verify=args.verify)
    kind = "recorded" if recorded is not None else detect_format(path)
    with warnings_as_lines(NAME), option_names(RECORDING_OPTIONS):
        if recorded is not None:
            rep = recorded
        elif kind == "trials":
            rep = _session_report(path, args)
        else:
            rep = _report(path, kind, args)
    if args.json:
        print_json(rep)
    else:
        print(printable(_text(rep), keep_newlines=True))  # names and prompts are data
    if rep.get("n_damaged"):
        from ..errors import FormatError

        raise FormatError(f"{rep['n_damaged']} of {rep['n_trials']} trials have missing or "
                          "damaged files (see above)", path)  # fmt: skip
    if rep.get("n_unreadable"):
        from ..errors import FormatError

        raise FormatError(f"{rep['n_unreadable']} of {rep['n_trials']} trials unreadable", path)
    return 0
