"""``emacap record``: walk through a protocol, recording one trial per prompt into a session.

A session directory (``docs/session-format.md``) is created, or reopened to go
on with the prompts it has no done trial for yet. The folder is locked and
checked first (:func:`~emacap.acquisition.session.claim_session`: new or empty,
or a session of the same subject and protocol; another needs
``--append-to-session``), and the trials a crash left are recovered, before the
device is opened. Each trial goes through
:class:`emacap.acquisition.recorder.Recorder` (pre- and post-roll of 300 ms)
into the session's crash-safe trial file.

Interactive (a terminal): the prompt is shown above a live status line (state,
frames, audio level, dropped frames, sync state, QA warnings from
:class:`emacap.acquisition.monitor.QaMonitor`) and keys drive the session::

    space  start / stop the trial      n  skip this prompt (offered again next run)
    r      retake the last trial       b  mark the last trial bad
    t      a note on the last trial    q  quit (during a trial: q or y again to confirm;
                                          the trial is kept as interrupted)

``--countdown S`` starts each trial S seconds after the start key. ``--gui``
runs the same steps from the operator window (:mod:`emacap.viewer.operator`:
the plan with each prompt's state, a way back to skipped prompts) with the
participant's window full screen on ``--participant-screen N``.

``--auto`` records every prompt for :func:`~emacap.acquisition.recorder.auto_seconds`
of its text with no key presses (the tests and ``make demo``); calibration
trials (biteplate, palate, rest) are recorded there only with ``--calibrate``.
``--device sim://`` brings the simulator's own audio (speech and sync pulses,
:class:`~emacap.acquisition.device_audio.SimAudio`) and ``replay://`` its file's
``.wav``, unless ``--audio`` names a sound card.
"""

from __future__ import annotations

import argparse
import os
import select
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from ..acquisition.control import MAX_COUNTDOWN_S, TrialControl, trial_summary
from .common import add_layout_option, printable

NAME = "record"

KEYS = "space start/stop  n skip  r retake  b bad  t note  q quit"
AUTO_GIVE_UP_S = 30.0  #: --auto: seconds without frames after which a lost device ends the run
MAX_AUTO_SECONDS = 600.0  #: --auto-seconds: at most 10 min per prompt (and at least one frame)
MAX_TIMEOUT_S = 3600.0  #: --timeout: at most an hour
MAX_GAP_S = 60.0  #: --max-gap: at most a minute


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        NAME,
        help="record a session: one trial per prompt of a protocol, interactive or --auto",
        description="Record a session from a device URL: every prompt of --protocol (a text "
        "file, one prompt per line, or a CSV id,text[,rate]) becomes a trial in --out "
        "(session.json, journal, crash-safe HDF5 trial files, .pos/.wav copies). Keys: "
        + KEYS
        + ". --auto records each prompt for a time estimated from its length.",
    )
    p.add_argument(
        "--device", required=True, metavar="URL", help="device URL, e.g. sim:// or tcp://HOST:7501"
    )
    p.add_argument(
        "--audio",
        metavar="DEVICE",
        help="sound card, by name or index (speech on 1, sync on 2); sim:// brings "
        "its own audio when this is not given",
    )
    p.add_argument("--protocol", required=True, metavar="FILE", help="prompt list (.txt or .csv)")
    p.add_argument("--subject", required=True, metavar="ID", help="participant id")
    p.add_argument("--operator", default="", metavar="NAME", help="who records")
    p.add_argument(
        "--out",
        required=True,
        metavar="SESSION_DIR",
        help="session directory: a new or empty folder, or a session of the same "
        "subject and protocol to go on with",
    )
    p.add_argument(
        "--append-to-session",
        action="store_true",
        help="record into an existing session of another subject or protocol (each "
        "trial keeps its subject; the manifest lists every protocol used)",
    )
    add_layout_option(p)
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--auto", action="store_true", help="record every prompt with no key presses")
    mode.add_argument(
        "--gui",
        action="store_true",
        help="the operator window (and the participant's prompt window, for a "
        "second screen) instead of the terminal: same keys, live QA banner",
    )
    p.add_argument(
        "--font-size",
        type=int,
        default=48,
        metavar="PT",
        help="with --gui: the participant window's prompt size (default 48; + and - "
        "change it; a prompt too long for it is shown smaller, never clipped)",
    )
    p.add_argument(
        "--participant-screen",
        type=int,
        metavar="N",
        help="with --gui: show the participant window full screen on screen N (from "
        "0); default: on the second screen if there is one, else as a window",
    )
    p.add_argument(
        "--countdown",
        type=float,
        default=0.0,
        metavar="S",
        help=f"count down S seconds (at most {MAX_COUNTDOWN_S:g}) between the start key "
        "and each trial's start, on the participant's screen with --gui (default 0)",
    )
    p.add_argument(
        "--auto-seconds",
        type=float,
        metavar="S",
        help="with --auto: record each trial for S seconds instead of the time "
        "estimated from its prompt (at least one frame, at most 600)",
    )
    p.add_argument(
        "--calibrate",
        action="store_true",
        help="with --auto: record the calibration trials (biteplate, palate, rest) too",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=5.0,
        metavar="S",
        help="a device that sends no frames for S seconds (default 5, at most 3600), "
        "or fails, is "
        "reopened with backoff (DEVICE LOST on the status line); --auto gives up "
        f"after {AUTO_GIVE_UP_S:g} s without frames",
    )
    p.add_argument(
        "--max-gap",
        type=float,
        default=0.5,
        metavar="S",
        help="a trial whose device frames have a hole (restart, silence, reconnect) "
        "longer than S seconds (at most 60) is kept as interrupted (default 0.5); "
        "shorter holes "
        "are NaN rows with a note",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..acquisition import Protocol
    from ..acquisition.protocol import TrialKind
    from ..devices import open_device
    from ..errors import UsageError

    if args.auto_seconds is not None and not 0 < args.auto_seconds <= MAX_AUTO_SECONDS:
        raise UsageError(
            f"--auto-seconds: {args.auto_seconds} is not a duration in "
            f"(0, {MAX_AUTO_SECONDS:g}] s (a prompt's trial: at most 10 min)"
        )
    if not 0 < args.timeout <= MAX_TIMEOUT_S:
        raise UsageError(f"--timeout: {args.timeout} is not a duration in (0, {MAX_TIMEOUT_S:g}] s")
    if not 0 <= args.max_gap <= MAX_GAP_S:
        raise UsageError(f"--max-gap: {args.max_gap} is not a duration in [0, {MAX_GAP_S:g}] s")
    if not 0 <= args.countdown <= MAX_COUNTDOWN_S:
        raise UsageError(
            f"--countdown: {args.countdown} is not a duration in [0, {MAX_COUNTDOWN_S:g}] s"
        )
    if not Path(args.protocol).is_file():
        raise UsageError(f"--protocol: {args.protocol} is not a file")
    if args.gui:
        _check_display(args)
    calibration = (TrialKind.BITEPLATE, TrialKind.PALATE, TrialKind.REST)
    protocol = Protocol.from_file(args.protocol, calibration=calibration)
    from ..acquisition.session import Interrupted

    try:
        # the lock and the folder first: a refused session has opened no device
        with _claim(args, protocol) as claim, open_device(args.device) as dev:
            return _record(args, claim, dev, protocol)
    except Interrupted as e:
        print(f"emacap record: stopped by {e.signal}; the open trial is kept as interrupted",
              file=sys.stderr)  # fmt: skip
        return 128 + e.signum


def _check_display(args: argparse.Namespace) -> None:
    """--gui: the display, --font-size and --participant-screen refused before the
    session folder or the device is touched."""
    from ..errors import UsageError
    from ..viewer.participant import MAX_PT, MIN_PT, participant_screen
    from ..viewer.qtapp import application
    from .common import option_names

    if not MIN_PT <= args.font_size <= MAX_PT:
        raise UsageError(f"--font-size: {args.font_size} pt is not between {MIN_PT} and {MAX_PT}")
    application(offscreen=False)
    with option_names({"participant_screen": "--participant-screen"}):
        participant_screen(args.participant_screen)


def _claim(args: argparse.Namespace, protocol: Any) -> Any:
    """The session folder locked and checked (and a crash's trials recovered)."""
    from ..acquisition.session import claim_session
    from .common import option_names

    with option_names({"directory": "--out", "subject": "--subject", "protocol": "--protocol",
                       "append_to_session": "--append-to-session"}):  # fmt: skip
        claim = claim_session(args.out, subject=args.subject, protocol=protocol,
                              append_to_session=args.append_to_session)  # fmt: skip
    for r in claim.recovered:
        print(f"emacap record: {printable(r.to_text())} (left by an earlier run)", flush=True)
    return claim


def _record(args: argparse.Namespace, claim: Any, dev: Any, protocol: Any) -> int:
    from ..acquisition.recorder import Recorder

    rate = dev.info.rate_hz or 0.0
    if args.auto_seconds is not None and rate > 0 and round(args.auto_seconds * rate) < 1:
        from ..errors import UsageError

        raise UsageError(
            f"--auto-seconds: {args.auto_seconds:g} s is less than one frame at "
            f"{dev.info.rate_hz:g} Hz"
        )
    layout = _layout(args, dev)
    audio, settings = _audio(args, dev)
    session = _session(args, claim, dev, layout, settings)
    with session:
        from ..acquisition.monitor import QaMonitor

        monitor = QaMonitor(layout, dev.info.rate_hz, sync_channel=settings.sync_channel)
        taps: list[Any] = [monitor]
        if args.gui:  # the operator's live view of the frames (emacap.viewer.live)
            from ..viewer.live import viewer_tap

            taps.append(viewer_tap(layout, dev.info.rate_hz, audio_rate_hz=settings.rate_hz,
                                   audio_channels=settings.channels,
                                   sync_channel=settings.sync_channel))  # fmt: skip
        with Recorder(
            dev,
            audio,
            taps=taps,
            frame_timeout_s=args.timeout,
            max_gap_s=args.max_gap,
            reconnect_timeout_s=AUTO_GIVE_UP_S if args.auto else None,
        ) as rec:
            plan = protocol.plan()  # interactive: the whole plan, the done prompts shown done
            if args.auto:
                return _auto(session, rec, session.todo(plan), args.calibrate, args.auto_seconds)
            control = TrialControl(session, rec, plan, countdown_s=args.countdown)
            if args.gui:
                return _gui(session, control, monitor, taps[-1], args)
            return Console(control, monitor).run()


def _layout(args: argparse.Namespace, dev: Any) -> Any:
    from .common import layout_option, option_names

    with option_names({"layout": "--layout"}):
        return dev.info.layout(layout_option(args.layout))


def _audio(args: argparse.Namespace, dev: Any) -> tuple[Any, Any]:
    """The audio source and the session's AudioSettings."""
    from ..acquisition import AudioSettings
    from ..acquisition.device_audio import device_audio

    own = device_audio(dev) if args.audio is None else None
    if own is not None:
        sync = 1 if own.channels > 1 else None
        return own, AudioSettings(own.rate_hz, own.channels, sync, dev.info.protocol or "device")
    if args.audio is None:
        return None, AudioSettings(48000.0, 1, None, None)
    from .capture import _audio_capture

    capture = _audio_capture(argparse.Namespace(audio=args.audio, audio_channels=2))
    return capture, AudioSettings(48000.0, 2, 1, str(args.audio))


def _session(args: argparse.Namespace, claim: Any, dev: Any, layout: Any, audio: Any) -> Any:
    from ..errors import UsageError

    out = Path(args.out)
    if claim.exists:
        session = claim.open()
        if session.layout.n_channels != layout.n_channels:
            session.close()
            raise UsageError(
                f"--out: {out} records {session.layout.n_channels} channels, the "
                f"device {layout.n_channels}"
            )
        return session
    device = {"url": args.device, "model": dev.info.model, "serial": dev.info.serial}
    return claim.create(layout=layout, rate_hz=dev.info.rate_hz, audio=audio,
                        operator=args.operator, device=device)  # fmt: skip


def _auto(session: Any, rec: Any, todo: list[Any], calibrate: bool, seconds: float | None) -> int:
    from ..acquisition.recorder import auto_seconds, record_trial
    from ..devices.sim import cue_subject

    failed = 0
    for planned in todo:
        if planned.kind.is_calibration and not calibrate:
            continue
        _await_device(rec)
        cue_subject(rec.device, planned.kind.value)  # a simulated subject does what it asks
        r = record_trial(session, rec, planned, seconds=seconds or auto_seconds(planned.text))
        failed += r.status == "interrupted"
        print(trial_summary(r), flush=True)
        if rec.failure is not None or rec.ended:  # the device is gone: no trial can follow
            why = rec.failure or "the device ended"
            print(f"emacap record: stopped after trial {r.id}: {why}", file=sys.stderr)
            return 1
    return 1 if failed else 0


def _await_device(rec: Any) -> None:
    """While the device is lost, wait (saying so once) for it to come back or be given up."""
    said = False
    while rec.status().outage and rec.failure is None and not rec.ended:
        if not said:
            print(
                f"emacap record: device lost ({rec.status().outage}); waiting for it",
                file=sys.stderr,
                flush=True,
            )
            said = True
        time.sleep(0.1)


def _gui(session: Any, control: Any, monitor: Any, tap: Any, args: argparse.Namespace) -> int:
    """Run the session from the operator window until it is closed (``q``), with the
    live view of ``tap`` (in the session calibration's frame once there is one, with
    the palate once it is recorded) and the participant's prompt window."""
    from PySide6 import QtCore

    from ..acquisition.session import interrupt_on_signals
    from ..viewer.live import LiveWindow
    from ..viewer.operator import OperatorWindow, ParticipantWindow
    from ..viewer.qtapp import application

    app = application(offscreen=False)  # made, and the screen checked, by _check_display
    app.setQuitOnLastWindowClosed(True)  # q closes the operator window, which ends the run
    participant = ParticipantWindow(font_pt=args.font_size)
    live = LiveWindow(tap, session.layout, monitor=monitor, title=str(session.directory))
    window = OperatorWindow(control, monitor, participant, live=live)
    participant.show_on(args.participant_screen)
    live.show()
    window.show()
    window.activateWindow()  # the keys go to the operator, never to the prompt screen

    def stop(_signum: int) -> None:  # SIGTERM/SIGHUP: Qt's loop would swallow the exception
        window._quit_asked = True
        window.close()

    with interrupt_on_signals(on_signal=stop):
        app.exec()
    participant.close()
    # pyqtgraph's items must go with their C++ widgets, in Qt's order, not whenever
    # Python collects the window (a LabelItem then lays out half destroyed)
    live.deleteLater()
    app.sendPostedEvents(None, QtCore.QEvent.Type.DeferredDelete)
    statuses = [t["status"] for t in session.to_dict()["trials"]]
    counts = ", ".join(f"{statuses.count(s)} {s}" for s in sorted(set(statuses)))
    print(f"{session.directory}: {len(statuses)} trial(s){': ' + counts if counts else ''}")
    print(f"plan: {control.plan.summary()}")
    return 0


def active_warnings(monitor: Any) -> list[str]:
    """The monitor's warnings that are not cleared yet, by what they are about."""
    live: dict[tuple[Any, Any, Any], str] = {}
    for w in monitor.warnings():
        key = (w.kind, w.sensor, w.channel)
        if w.cleared:
            live.pop(key, None)
        else:
            live[key] = w.message
    return list(live.values())


class Console:
    """The interactive loop: keys in, prompt and status line out (on a terminal).

    The session steps are :class:`~emacap.acquisition.control.TrialControl`'s, as in
    the operator window; this class only maps keys and prints.
    """

    def __init__(self, control: TrialControl, monitor: Any) -> None:
        self.rec, self.monitor = control.recorder, monitor
        self.control = control
        control.on_change = self._say
        self._quitting = False  # q was pressed during a trial: the next key confirms

    def run(self) -> int:
        fd = sys.stdin.fileno()
        old = None
        if os.isatty(fd):
            import termios
            import tty

            old = termios.tcgetattr(fd)
            tty.setcbreak(fd)
        note = "quit during the trial"
        try:
            self._say(f"keys: {KEYS}")
            self._show_prompt()
            while True:
                ready, _, _ = select.select([fd], [], [], 0.2)
                if ready:
                    key = os.read(fd, 1).decode(errors="replace")
                    if not key or not self._key(key, fd, old):
                        break
                self.control.tick()  # a counted-down trial starts when due
                self._status()
        except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM/SIGHUP (session.Interrupted)
            note = f"{getattr(e, 'signal', 'Ctrl-C')} during the trial"
            raise
        finally:
            self.control.close(note)  # a trial still running is kept as interrupted
            if old is not None:
                import termios

                termios.tcsetattr(fd, termios.TCSADRAIN, old)
            sys.stdout.write("\n")
        return 0

    def _say(self, text: str) -> None:
        sys.stdout.write("\r\x1b[K" + printable(text, keep_newlines=True) + "\n")
        sys.stdout.flush()

    def _status(self) -> None:
        line = printable(self.rec.status().line(active_warnings(self.monitor)))
        # one row, never wrapped: a wrapped line scrolls the screen at every redraw
        line = line[: max(1, shutil.get_terminal_size().columns - 1)]
        sys.stdout.write("\r\x1b[K" + line)
        sys.stdout.flush()

    def _show_prompt(self) -> None:
        c = self.control
        if c.current is None:
            self._say(f"no prompt left to do ({c.plan.summary()}): r retake, b bad, t note, q quit")
            return
        retake = "" if c.retake_of is None else f" (retake of trial {c.retake_of})"
        self._say(
            f"[{(c.plan.cursor or 0) + 1}/{len(c.plan)}] {c.current.kind.value}: {c.current.text}{retake}"
        )

    def _key(self, key: str, fd: int, old: Any) -> bool:
        c = self.control
        steps = {" ": c.toggle, "n": c.next, "r": c.retake, "b": c.mark_bad}
        if self._quitting:
            self._quitting = False
            if key in "qQyY":
                return False
            self._say("not quitting: the trial goes on")
            return True
        if key == "q":
            if not c.recording:
                return False
            self._quitting = True
            self._say("a trial is recording: q (or y) again quits and keeps it as interrupted; "
                      "any other key goes on")  # fmt: skip
            return True
        if key in steps:
            was_recording = c.recording
            steps[key]()
            stopped = was_recording and not c.recording
            if stopped or key in "nr":  # another prompt is next
                self._show_prompt()
        elif key == "t":
            if c.recording:
                self._say("stop the trial first (space)")
            else:
                self._note(fd, old)
        return True

    def _note(self, fd: int, old: Any) -> None:
        last = self.control.last
        sys.stdout.write("\r\x1b[Knote" + ("" if last is None else f" on trial {last.id}") + ": ")
        sys.stdout.flush()
        if old is not None:
            import termios

            termios.tcsetattr(fd, termios.TCSADRAIN, old)  # the line is typed and edited
        try:
            text = _read_line(fd)
        finally:
            if old is not None:
                import tty

                tty.setcbreak(fd)
        self.control.note(text)


def _read_line(fd: int, timeout_s: float = 120.0) -> str:
    """A line from ``fd`` (raw reads: stdin's buffer would hold the keys after it)."""
    out = b""
    deadline = time.monotonic() + timeout_s
    while not out.endswith(b"\n") and time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], 0.2)
        if ready:
            ch = os.read(fd, 1)
            if not ch:
                break
            out += ch
    return out.decode(errors="replace")
