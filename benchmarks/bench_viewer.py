"""The live view's redraw time and device→screen latency, fresh and after an hour of input.

Subject: :class:`~emacap.viewer.live.ViewerTap` and
:class:`~emacap.viewer.live.LiveWindow` (offscreen, 1400 × 900 px) fed 16 ch ×
250 Hz in 20 ms blocks (5 frames) and 48 kHz stereo (speech + sync, 960
samples a block) from a simulated trial, looped with a running seq.

- **redraw**: wall time of one ``LiveWindow.refresh()`` (copy the tap's
  window, draw every view, repaint), ms;
- **latency**: from a block's ``host_time_ns`` (stamped when it is put, as a
  device reader stamps it on reception) to the end of the redraw that shows it,
  through the tap's queue and worker, ms. It leaves out the wait for the next
  60 fps tick (at most 16.7 ms);
- both measured over ``--draws`` redraws right after the first ``--warmup`` s
  of input (the same-run baseline), then again after ``--hours`` of input put
  as fast as the tap takes it (with a redraw every 10 s of data on the way),
  and their ratio: the promise is that it stays near 1 (the rings do not grow);
- a second fresh window measured at the end gives the machine's load then
  (a shared machine's load changes over a run): aged / fresh-again near 1 says
  any difference to the start is the machine, not the view.

Replay (:class:`~emacap.viewer.replay.ReplayWindow`, 1400 × 900 offscreen, over
a folder of three simulated 20 s trials with their 48 kHz audio, as ``.pos`` and
``.wav``): wall and main-thread CPU time of

- **step**: one frame on (what Right and the playback timer do), from the call
  to the end of the paint it causes (``processEvents`` until the window is drawn);
- **Page Down**: the next trial read, head-corrected, checked and drawn, the same way;
- the baseline in the same run: a full paint of the unchanged panel (every
  view rendered once, ``QWidget.grab``), the paint a step's changed views stand on.

Goals (issue 17): a step under 16 ms, Page Down under 100 ms.

Whole live frames (``--frames-only``; also run first by default): the blocks
put at real time (50 blocks a second) by a thread into the window's tap and a
:class:`~emacap.acquisition.monitor.QaMonitor` beside it, as ``record --gui``
does; the window's own 60 fps timer drives it for ``--seconds``. A frame is a
``refresh()`` and the paint of every view it changed, until the frame is on
the offscreen surface (the paint events the refresh posted, delivered by the
event loop; an event filter counts them). Reported: fps (frames painted per
second), device→screen latency p50/p99 (the newest block's ``host_time_ns`` to
the end of the paint that shows it) and the main thread's CPU per frame
(``time.thread_time``); the baseline in the same run: an empty
``pg.PlotWidget`` of the window's size painted (``grab``), wall and CPU.
Goals (issue 17): ≥ 60 fps, p99 ≤ 30 ms.

Run: ``.venv/bin/python -m benchmarks bench_viewer`` (or ``python
benchmarks/bench_viewer.py [--hours H] [--draws N] [--seconds S] [--frames-only | --replay-only]``).
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

from PySide6 import QtCore, QtWidgets  # noqa: E402

from emacap.acquisition.monitor import QaMonitor  # noqa: E402
from emacap.acquisition.taps import Tap  # noqa: E402
from emacap.model import AudioBlock, FrameBlock  # noqa: E402
from emacap.simulators import SimConfig, simulate_trial  # noqa: E402
from emacap.viewer.live import LiveWindow, ViewerTap  # noqa: E402
from emacap.viewer.qtapp import application  # noqa: E402

FRAMES, SAMPLES = 5, 960


class Feed:
    """A simulated trial's blocks, looped forever with a running seq."""

    def __init__(self, seconds: float) -> None:
        rec, _ = simulate_trial(SimConfig(seed=2), seconds)
        assert rec.audio is not None
        self.layout, self.rate = rec.layout, rec.rate_hz
        self.pos, self.audio = rec.frames.positions, rec.audio
        self.n_blocks = len(self.pos) // FRAMES
        self.k = 0

    def put(self, *taps: Tap) -> None:
        i = self.k % self.n_blocks
        seq = np.arange(self.k * FRAMES, (self.k + 1) * FRAMES, dtype=np.int64)
        now = time.monotonic_ns()
        zeros = np.zeros((FRAMES, self.pos.shape[1]), np.float32)
        block = FrameBlock(seq, seq * 4_000_000, np.full(FRAMES, now, np.int64),
                           self.pos[i * FRAMES:(i + 1) * FRAMES], np.zeros((FRAMES, self.pos.shape[1], 2), np.float32),
                           zeros, np.zeros(FRAMES, np.uint16))  # fmt: skip
        audio = AudioBlock(self.k * SAMPLES, self.audio[i * SAMPLES:(i + 1) * SAMPLES], 48000.0, host_time_ns=now)
        for tap in taps:
            tap.put_frames(block)
            tap.put_audio(audio)
        self.k += 1


def _settle(tap: ViewerTap) -> None:
    while tap.pending:
        time.sleep(0.0002)


def measure(app: object, win: LiveWindow, tap: ViewerTap, feed: Feed, draws: int) -> tuple[np.ndarray, np.ndarray]:
    redraw, latency = [], []
    for _ in range(draws):
        feed.put(tap)
        _settle(tap)
        win.refresh()
        app.processEvents()  # type: ignore[attr-defined]
        redraw.append(win.redraw_ms[-1])
        latency.append(win.latencies_ms[-1])
    return np.array(redraw), np.array(latency)


class PaintCount(QtCore.QObject):
    """Counts the paint events of the widgets it is installed on (the views' viewports)."""

    def __init__(self, widgets: list[QtWidgets.QWidget]) -> None:
        super().__init__()
        self.n = 0
        for w in widgets:
            w.installEventFilter(self)

    def eventFilter(self, watched: QtCore.QObject, event: QtCore.QEvent) -> bool:  # noqa: N802 - Qt's name
        if event.type() is QtCore.QEvent.Type.Paint:
            self.n += 1
        return False


def _painted(app: Any, count: PaintCount) -> None:
    """Deliver what the refresh posted until a pass paints nothing more (the scenes'
    updates are queued, the views' paints they cause posted after them)."""
    for _ in range(4):
        before = count.n
        app.processEvents()
        if count.n == before:
            return


def live_frames(app: Any, feed: Feed, seconds: float, fps: float = 60.0) -> dict[str, float]:
    """The whole-frame entry (module docstring): fps, latency to the surface, CPU a frame."""
    import pyqtgraph as pg

    base = pg.PlotWidget()
    base.resize(1400, 900)
    base.show()
    app.processEvents()
    bw, bc = [], []
    for _ in range(30):
        t0, c0 = time.perf_counter(), time.thread_time()
        base.grab()
        bw.append(time.perf_counter() - t0)
        bc.append(time.thread_time() - c0)
    base.close()
    tap = ViewerTap(feed.layout.n_channels, feed.rate, sync_channel=1, max_blocks=4096)
    monitor = QaMonitor(feed.layout, feed.rate, sync_channel=1)
    win = LiveWindow(tap, feed.layout, monitor=monitor)
    win._timer.stop()  # ticks below, as its 60 fps timer would, so that each frame's end is seen
    win.resize(1400, 900)
    win.show()
    app.processEvents()
    count = PaintCount([w.viewport() for w in win.findChildren(QtWidgets.QAbstractScrollArea)] + [win])
    stop = threading.Event()

    def pump() -> None:  # real time: a block every 20 ms, on a deadline (no drift)
        t = time.perf_counter()
        while not stop.is_set():
            feed.put(tap, monitor)
            t += FRAMES / feed.rate
            time.sleep(max(0.0, t - time.perf_counter()))

    thread = threading.Thread(target=pump, daemon=True)
    thread.start()
    tick = 1.0 / fps
    t_end = time.perf_counter() + seconds + 6.0  # 6 s to fill the window and fit the views
    measuring_from = t_end - seconds
    lat, cpu, wall, paints = [], [], [], 0
    frames, n_frames, t_first = 0, 0, 0.0
    next_tick = time.perf_counter()
    while time.perf_counter() < t_end:
        now = time.perf_counter()
        if now < next_tick:
            time.sleep(next_tick - now)
        next_tick = max(next_tick + tick, time.perf_counter())  # a late frame is not made up for
        p0, t0, c0 = count.n, time.perf_counter(), time.thread_time()
        v = win.refresh()
        _painted(app, count)
        done_ns = time.monotonic_ns()
        if v is None or t0 < measuring_from:
            continue
        if not n_frames:
            t_first = t0
        n_frames += 1
        frames += count.n > p0
        paints += count.n - p0
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
        lat.append((done_ns - v.newest_host_ns) / 1e6)
    span = time.perf_counter() - t_first
    stop.set()
    thread.join()
    win.close()
    tap.close()
    monitor.close()
    w, c, la = 1e3 * np.array(wall), 1e3 * np.array(cpu), np.array(lat)
    out = {"fps": frames / span, "lat50": float(np.median(la)), "lat99": float(np.percentile(la, 99)),
           "wall": float(np.median(w)), "cpu": float(np.median(c)), "base_wall": 1e3 * float(np.median(bw)),
           "base_cpu": 1e3 * float(np.median(bc))}  # fmt: skip
    ok = out["fps"] >= 60 * 0.98 and out["lat99"] <= 30
    print(f"live frames, 1400x900 offscreen, QA monitor on, {seconds:g} s at a {fps:g} fps tick, "
          f"load {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores:")
    print(f"  {out['fps']:5.1f} fps ({frames} frames painted of {n_frames} ticks, {paints / max(n_frames, 1):.1f} "
          f"paint events a frame); device->screen latency p50 {out['lat50']:.1f} ms, p99 {out['lat99']:.1f} ms")
    print(f"  a frame (refresh + paint to the surface) {out['wall']:.1f} ms wall, {out['cpu']:.1f} ms main-thread "
          f"CPU (medians); baseline, an empty 1400x900 plot painted: {out['base_wall']:.1f} ms wall, "
          f"{out['base_cpu']:.1f} ms CPU; frame/baseline CPU {out['cpu'] / out['base_cpu']:.1f}x")
    print(f"  goals >= 60 fps and p99 <= 30 ms: {'met' if ok else 'NOT met'}")  # fmt: skip
    return out


def replay(app: object, steps: int) -> None:
    """The replay entry (module docstring): step and Page Down to the surface, vs a full paint."""
    from emacap.formats import read_recording, write_recording
    from emacap.viewer.replay import ReplayWindow
    from emacap.viewer.sources import open_source

    with tempfile.TemporaryDirectory(prefix="emacap-bench-replay-") as tmp:
        for k in range(3):
            rec, _ = simulate_trial(SimConfig(seed=11 + k), 20.0)
            write_recording(Path(tmp) / f"{k + 1:04d}.pos", rec)
        win = ReplayWindow(open_source(tmp, reader=read_recording))
        win.resize(1400, 900)
        win.show()
        app.processEvents()  # type: ignore[attr-defined]

        def timed(action: Callable[[], object], n: int) -> tuple[np.ndarray, np.ndarray]:
            wall, cpu = [], []
            for _ in range(n):
                t0, c0 = time.perf_counter(), time.thread_time()
                action()
                app.processEvents()  # type: ignore[attr-defined]  # the paint it caused
                wall.append(time.perf_counter() - t0)
                cpu.append(time.thread_time() - c0)
            return 1e3 * np.array(wall), 1e3 * np.array(cpu)

        win.set_time(5.0)  # a full 5 s trace window behind the cursor
        base = timed(win.panel.grab, steps)
        step = timed(lambda: win.step_frames(1), steps)
        page = timed(lambda: win.trial_list.setCurrentRow((win.trial_list.currentRow() + 1) % 3), 12)
        win.close()

    def row(name: str, t: tuple[np.ndarray, np.ndarray], goal: float | None) -> str:
        wall, cpu = np.median(t[0]), np.median(t[1])
        verdict = "" if goal is None else ("  ok" if wall < goal else f"  OVER {goal:g} ms")
        return (f"  {name:<10} {wall:7.2f} ms wall (p95 {np.percentile(t[0], 95):7.2f}), "
                f"{cpu:7.2f} ms CPU; {wall / np.median(base[0]):5.2f}x the full paint{verdict}")  # fmt: skip

    print(f"replay, 3 x 20 s trials, 1400x900 offscreen, load {os.getloadavg()[0]:.1f}; medians:")
    print(row("full paint", base, None))
    print(row("step", step, 16.0))
    print(row("Page Down", page, 100.0))


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_viewer")
    ap.add_argument("--hours", type=float, default=1.0, help="input between the two measurements")
    ap.add_argument("--draws", type=int, default=200, help="redraws per measurement")
    ap.add_argument("--warmup", type=float, default=6.0, help="s of input before the first (fills the 5 s window)")
    ap.add_argument("--seconds", type=float, default=20.0, help="s of whole live frames measured")
    only = ap.add_mutually_exclusive_group()
    only.add_argument("--replay-only", action="store_true", help="only the replay entry")
    only.add_argument("--frames-only", action="store_true", help="only the whole live frames")
    args = ap.parse_args(argv)
    app = application(offscreen=True)
    if args.replay_only:
        replay(app, args.draws)
        return 0
    feed = Feed(20.0)
    live_frames(app, feed, args.seconds)
    if args.frames_only:
        return 0
    per_s = int(feed.rate / FRAMES)

    def fresh() -> tuple[ViewerTap, LiveWindow]:
        tap = ViewerTap(feed.layout.n_channels, feed.rate, sync_channel=1, max_blocks=4096)
        win = LiveWindow(tap, feed.layout)
        win._timer.stop()  # the benchmark draws when it measures, not on a timer
        win.resize(1400, 900)
        win.show()
        app.processEvents()
        for _ in range(int(args.warmup * per_s)):
            feed.put(tap)
        _settle(tap)
        return tap, win

    tap, win = fresh()
    r0, l0 = measure(app, win, tap, feed, args.draws)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    total = int(args.hours * 3600 * per_s)
    t0 = time.perf_counter()
    for n in range(total):
        feed.put(tap)
        if n % (10 * per_s) == 0:
            _settle(tap)
            win.refresh()
            app.processEvents()
        if tap.pending > 2048:
            _settle(tap)
    _settle(tap)
    wall = time.perf_counter() - t0
    r1, l1 = measure(app, win, tap, feed, args.draws)
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    assert tap.dropped.frames == 0 and tap.errors == 0, (tap.dropped, tap.last_error)
    v = tap.view()
    assert v.missing == 0 and len(v.times) == 1250, (v.missing, len(v.times))
    tap.close()
    win.close()
    # a second fresh window now: the machine's load at the end, to tell growth from noise
    tap2, win2 = fresh()
    r2, l2 = measure(app, win2, tap2, feed, args.draws)
    tap2.close()

    def row(name: str, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> str:
        return (f"  {name:<8} fresh {np.median(a):6.2f} (p95 {np.percentile(a, 95):5.2f}) ms, "
                f"after {args.hours:g} h {np.median(b):6.2f} (p95 {np.percentile(b, 95):5.2f}) ms, "
                f"fresh again {np.median(c):6.2f} ms; after/fresh {np.median(b) / np.median(a):4.2f}, "
                f"after/fresh again {np.median(b) / np.median(c):4.2f}")  # fmt: skip

    print(f"{args.draws} redraws each, 1400x900 offscreen; {args.hours:g} h of 16 ch x 250 Hz + 48 kHz stereo "
          f"put in {wall:.0f} s ({args.hours * 3600 / wall:.0f}x real time)")  # fmt: skip
    print(row("redraw", r0, r1, r2))
    print(row("latency", l0, l1, l2))
    print(f"  max RSS {rss0:.0f} MB at the start, {rss1:.0f} MB after; {v.frames} frames seen, none missing")
    replay(app, args.draws)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
