"""``emacap view``: the interactive replay view of a trial or a session, and its pictures.

* ``view PATH`` opens a window (pyqtgraph on PySide6) over a trial file (``.pos``
  with its ``.wav``, mview ``.mat``, EST, NDI Wave ``.tsv``, a session's ``.h5``)
  or a session folder: the midsagittal and coronal views, sensor time series,
  the audio with a level meter, the sensor status table, the trial list;
* ``view PATH --screenshot OUT.png [--time T]`` renders the same window
  offscreen to a PNG and exits (no display needed); an existing PNG is
  replaced only with ``--force``.

The views are :mod:`emacap.viewer` (``docs/viewer.md``).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from ..errors import UsageError
from .common import add_input_options, option_names, read_input

NAME = "view"
_OPTIONS = {"series": "--series", "time_s": "--time", "trial": "--trial", "size": "--size"}


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        NAME,
        help="look at a trial or a session: midsagittal view, tongue contour, audio, QA",
        description="Open the replay view of a trial (.pos with its .wav, mview .mat, EST, NDI "
        "Wave .tsv, a session's .h5) or a session folder: sensors as labelled dots in the "
        "midsagittal plane of the head frame with the tongue contour, lips, jaw and palate, a "
        "coronal view of the lateral sensors, sensor time series, the audio with a level meter, "
        "the sensor status table, each trial's prompt, status, sync and QA. With --screenshot, "
        "render it offscreen to a PNG instead.",
    )
    p.add_argument("path", metavar="PATH", nargs="?", help="trial file or session folder")
    p.add_argument("--device", metavar="URL",
                   help="live view of a device instead (sim://, tcp://HOST:PORT, follow://DIR, ...)")  # fmt: skip
    p.add_argument("--trial", type=int, default=1, metavar="N",
                   help="which trial of a session to show first, 1-based (default 1)")  # fmt: skip
    p.add_argument("--time", dest="time_s", type=float, metavar="T",
                   help="show the frame at T s from the trial's start (default: its first frame); "
                   "live with --screenshot: after T s of the device (default 3)")  # fmt: skip
    p.add_argument("--series", metavar="NAME:AXIS,...",
                   help="sensor coordinates to plot over time, e.g. TT:z,LL:z (default: tongue and lip z)")  # fmt: skip
    p.add_argument("--palate", metavar="PALATE.json",
                   help="palate trace to draw (emacap palate's JSON, occlusal frame; default: "
                   "a session's own, traced from its palate trial)")  # fmt: skip
    p.add_argument("--calibration", metavar="CAL.json",
                   help="session calibration to head-correct device-frame trials (or the "
                   "live frames) with (default: a session's own calibration trials, else each "
                   "trial's own reference sensors)")  # fmt: skip
    p.add_argument("--screenshot", metavar="OUT.png", help="render offscreen to this PNG and exit")
    p.add_argument("--force", action="store_true", help="replace the --screenshot PNG if it exists")
    p.add_argument("--size", default="1400x900", metavar="WxH",
                   help="window size in pixels (default 1400x900)")  # fmt: skip
    add_input_options(p)
    p.set_defaults(func=run)


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UsageError(f"--size: {text!r} is not WIDTHxHEIGHT") from None
    if not (200 <= w <= 8000 and 200 <= h <= 8000):
        raise UsageError(f"--size: {w}x{h} outside 200..8000 pixels a side")
    return w, h


def run(args: argparse.Namespace) -> int:
    size = _size(args.size)
    if (args.path is None) == (args.device is None):
        raise UsageError("give either PATH or --device URL")
    if args.time_s is not None and not (math.isfinite(args.time_s) and args.time_s >= 0):
        raise UsageError(f"--time: {args.time_s:g} is not a time in s (finite, >= 0)")
    out = None
    if args.screenshot is not None:
        out = Path(args.screenshot)
        if out.suffix.lower() != ".png":
            raise UsageError(f"--screenshot: {out} does not end in .png")
    from ..viewer.qtapp import application, grab_png
    from ..viewer.replay import ReplayWindow
    from ..viewer.sources import open_source

    palate = calibration = None
    if args.palate:
        from ..calibration.palate import PalateTrace

        palate = PalateTrace.load(args.palate).contour
    if args.calibration:
        from ..calibration.session import SessionCalibration

        calibration = SessionCalibration.load(args.calibration)
    if args.device is not None:
        from ..viewer.session_calibration import ViewCalibration

        return _live(args, size, out, ViewCalibration(calibration, palate))
    source = open_source(args.path, reader=lambda p: read_input(p, args))
    if not 1 <= args.trial <= len(source.trials):
        raise UsageError(f"--trial: {args.trial} outside 1..{len(source.trials)}")
    if source.read_only:
        print(f"emacap view: {source.path}: {source.read_only}")
    app = application(offscreen=out is not None)
    with option_names(_OPTIONS):
        win = ReplayWindow(source, calibration=calibration, palate=palate, series=args.series)
        win.resize(*size)
        win.trial_list.setCurrentRow(args.trial - 1)
        if win.error is not None:
            raise win.error
        if args.time_s is not None:
            win.set_time(args.time_s)
    if out is not None:
        _check_free(out, args.force)  # after the options the window checks, before the PNG
        w, h = grab_png(win, out)
        print(f"wrote {out} ({w}×{h} px)")
        return 0
    win.show()
    return int(app.exec())


def _check_free(out: Path, force: bool) -> None:
    if out.exists() and not force:
        raise UsageError(f"--screenshot: {out} exists (use --force to overwrite it)")


def _live(args: argparse.Namespace, size: tuple[int, int], out: Path | None, view: Any) -> int:
    import time

    from ..acquisition.device_audio import device_audio
    from ..acquisition.monitor import QaMonitor
    from ..devices.registry import open_device
    from ..viewer.live import DeviceFeed, LiveWindow, viewer_tap
    from ..viewer.qtapp import application, grab_png
    from .common import layout_option

    if out is not None:
        _check_free(out, args.force)
    app = application(offscreen=out is not None)
    device = open_device(args.device)
    try:
        info = device.info
        layout = info.layout(layout_option(args.layout))
        audio = device_audio(device)
        channels = int(getattr(audio, "channels", 1))
        sync = 1 if channels > 1 else None  # the AG501's pulse is the second channel
        arate = float(getattr(audio, "rate_hz", 48000.0))
        tap = viewer_tap(layout, info.rate_hz, audio_rate_hz=arate, audio_channels=channels,
                         sync_channel=sync)  # fmt: skip
        monitor = QaMonitor(layout, info.rate_hz, sync_channel=sync)
        feed = DeviceFeed(device, audio, [tap, monitor]).start()
        try:
            win = LiveWindow(tap, layout, monitor=monitor, title=args.device)
            win.show_calibration(view)  # --calibration's frame, --palate's contour
            win.resize(*size)
            if out is None:
                win.show()
                return int(app.exec())
            win.show()
            deadline = time.monotonic() + (3.0 if args.time_s is None else args.time_s)
            while time.monotonic() < deadline and feed.error is None:
                app.processEvents()
                time.sleep(0.01)
            if feed.error is not None:
                raise feed.error
            win.refresh()
            w, h = grab_png(win, out)
            print(f"wrote {out} ({w}×{h} px)")
            return 0
        finally:
            feed.stop()
            tap.close()
            monitor.close()
    finally:
        device.close()
