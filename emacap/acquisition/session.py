"""The recording session: a directory, its manifest, its journal and its trials.

``Session.create`` makes a session directory and ``Session.open`` reopens one;
either holds the directory's lock (:class:`~emacap.acquisition.lock.SessionLock`)
until :meth:`Session.close`, so a second recorder is refused. Every change
(a trial started, stopped, marked, a note) is one journal event (fsynced) and
one atomic rewrite of ``session.json`` through
:func:`emacap.formats.sidecar.write_json`. The format is ``docs/session-format.md``
and ``session.schema.json``.

A trial is recorded through :meth:`Session.start_trial`, which returns an
:class:`ActiveTrial`: the live pipeline feeds it ``FrameBlock``s and
``AudioBlock``s as they come and calls :meth:`ActiveTrial.stop`, which
finalizes the trial file (sync, QA, ``.pos``/``.wav`` copies, sha256) and records
it. A write failure (a full disk) stops the trial: it is recorded
``interrupted`` with the error, the session stays usable, earlier trials are
not touched. A trial still ``recording`` in a session no process holds was cut
by a crash: :func:`emacap.acquisition.recovery.recover_session` finishes it.

A recorder starts with :func:`claim_session`: it takes the folder's lock and
checks the folder (new or empty, or a session of the same subject and
protocol, else refused) before anything else, in particular before the device
is opened, finishes what a crash left (the library's recovery), and then
creates or opens the session under the lock it holds. While a session is used
as a context manager, SIGTERM and SIGHUP raise :class:`Interrupted` (a
``KeyboardInterrupt``) as Ctrl-C does, so the open trial is stopped as
``interrupted`` by the same cleanup.
"""

from __future__ import annotations

import os
import re
import signal
import threading
import unicodedata
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import EmaError, FormatError, SessionError, UsageError
from ..formats.sidecar import read_json, write_json
from ..model import AudioBlock, FrameBlock, SensorLayout
from ..recording_info import RecordingInfo, tool_name
from .journal import Journal, utc_now
from .lock import LOCK_NAME, SessionLock
from .protocol import PlannedTrial, Protocol, TrialKind
from .storage import TrialWriter, finalize_trial

__all__ = [
    "SESSION_FORMAT",
    "STATUSES",
    "AudioSettings",
    "TrialRecord",
    "Session",
    "ActiveTrial",
    "SessionClaim",
    "Interrupted",
    "claim_session",
    "interrupt_on_signals",
    "safe_id",
]

SESSION_FORMAT = "emacap-session"
SESSION_FORMAT_VERSION = 1
MANIFEST = "session.json"
JOURNAL = "journal.jsonl"
#: ``recording`` while the trial is open; the rest once it is closed.
STATUSES = ("recording", "ok", "bad", "retake", "interrupted", "recovered")
#: What an operator may mark a closed trial as.
MARKS = ("ok", "bad", "retake")
#: The statuses whose prompt is done: a resumed session does not offer it again.
DONE = ("ok", "bad")
#: The signals that stop a recording as Ctrl-C does (:func:`interrupt_on_signals`).
STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


class Interrupted(KeyboardInterrupt):
    """A stop signal (SIGTERM, SIGHUP) raised where Ctrl-C raises ``KeyboardInterrupt``.

    ``signal`` is its name (``"SIGTERM"``), ``signum`` its number.
    """

    def __init__(self, signum: int) -> None:
        self.signum = int(signum)
        self.signal = signal.Signals(signum).name
        super().__init__(self.signal)


@contextmanager
def interrupt_on_signals(
    signals: tuple[int, ...] = STOP_SIGNALS, on_signal: Callable[[int], None] | None = None,
) -> Iterator[None]:
    """Within the block, ``signals`` raise :class:`Interrupted` (or call ``on_signal``
    with the number, for an event loop that must stop by itself).

    After the first, the signals are ignored until the block ends, so its cleanup
    (the open trial finalized as ``interrupted``) is not cut by a second one.
    Outside the main thread (where Python cannot set handlers) it does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, _frame: Any) -> None:
        for s in signals:
            signal.signal(s, signal.SIG_IGN)
        if on_signal is not None:
            on_signal(signum)
            return
        raise Interrupted(signum)

    old = {s: signal.signal(s, handler) for s in signals}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def safe_id(text: str, what: str = "subject") -> str:
    """``text`` made safe for a file name: letters, digits, ``-`` and ``_`` only.

    NFKC-normalized; every other run of characters (``/``, ``..``, spaces, NUL)
    becomes one ``_``; leading and trailing ``_``/``-`` go; at most 64 characters.
    So ``../../etc`` is ``etc`` and can never leave the directory it is put in.

    Raises
    ------
    UsageError
        Nothing usable is left; the message names ``what``.
    """
    norm = unicodedata.normalize("NFKC", str(text))
    out = re.sub(r"[^A-Za-z0-9_-]+", "_", norm.encode("ascii", "ignore").decode())
    out = out.strip("_-")[:64].strip("_-")
    if not out:
        raise UsageError(f"{what}: {text!r} has no letters or digits to name files with")
    return out


@dataclass(frozen=True)
class AudioSettings:
    """The audio a session records: nominal rate (Hz), channels, which carries the sync."""

    rate_hz: float = 48000.0
    channels: int = 2
    sync_channel: int | None = 1  #: 0-based; None: no sync channel (host-time sync)
    device: str | None = None

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise UsageError(f"rate_hz={self.rate_hz}: must be positive")
        if self.channels < 1:
            raise UsageError(f"channels={self.channels}: must be at least 1")
        if self.sync_channel is not None and not 0 <= self.sync_channel < self.channels:
            raise UsageError(
                f"sync_channel={self.sync_channel}: not one of the {self.channels} channels (0-based)"
            )

    def to_dict(self) -> dict[str, Any]:
        return {"rate_hz": self.rate_hz, "channels": self.channels,
                "sync_channel": self.sync_channel, "device": self.device}  # fmt: skip

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> AudioSettings:
        sc = d.get("sync_channel")
        return cls(float(d["rate_hz"]), int(d["channels"]), None if sc is None else int(sc),
                   d.get("device"))  # fmt: skip


@dataclass
class TrialRecord:
    """One trial of the manifest (``session.json``'s ``trials[i]``).

    ``started``/``stopped`` are UTC ISO 8601 times; ``files`` lists
    ``{"path" (relative to the session), "bytes", "sha256"}``; ``sync`` is the
    :meth:`~emacap.sync.result.SyncResult.to_dict` record (``None`` with
    ``sync_error`` saying why); ``qa`` the QA report's ``to_dict()``.
    """

    id: int
    kind: TrialKind
    prompt: PlannedTrial
    status: str = "recording"
    started: str | None = None
    stopped: str | None = None
    notes: list[str] = field(default_factory=list)
    retake_of: int | None = None
    sync: dict[str, Any] | None = None
    sync_error: str | None = None
    qa: dict[str, Any] | None = None
    counts: dict[str, Any] = field(default_factory=dict)
    files: list[dict[str, Any]] = field(default_factory=list)
    error: str | None = None
    subject: str | None = None  #: who was recorded, if not the session's subject

    @property
    def name(self) -> str:
        """``NNNN``, the trial's file stem."""
        return f"{self.id:04d}"

    @property
    def folder(self) -> str:
        """``trials`` or, for calibration trials, ``calibration``."""
        return "calibration" if self.kind.is_calibration else "trials"

    @property
    def h5(self) -> str:
        return f"{self.folder}/{self.name}.h5"

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id, "name": self.name, "kind": self.kind.value,
            "prompt": self.prompt.to_dict(), "status": self.status,
            "started": self.started, "stopped": self.stopped, "notes": list(self.notes),
            "retake_of": self.retake_of, "sync": self.sync, "sync_error": self.sync_error,
            "qa": self.qa, "counts": dict(self.counts), "files": list(self.files),
            "error": self.error, **({} if self.subject is None else {"subject": self.subject}),
        }  # fmt: skip

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrialRecord:
        if d["status"] not in STATUSES:
            raise ValueError(f"status {d['status']!r} is not one of {', '.join(STATUSES)}")
        return cls(
            int(d["id"]), TrialKind(d["kind"]), PlannedTrial.from_dict(d["prompt"]),
            str(d["status"]), d.get("started"), d.get("stopped"),
            [str(n) for n in d.get("notes") or []], d.get("retake_of"), d.get("sync"),
            d.get("sync_error"), d.get("qa"), dict(d.get("counts") or {}),
            [dict(f) for f in d.get("files") or []], d.get("error"), d.get("subject"),
        )  # fmt: skip


class Session:
    """An open session directory (see the module docstring). Use as a context manager."""

    def __init__(self, directory: Path, manifest: dict[str, Any], lock: SessionLock) -> None:
        self.directory = directory
        self._lock = lock
        self._m = manifest
        self.layout = SensorLayout.from_dict(manifest["layout"], str(directory / MANIFEST))
        self.audio = AudioSettings.from_dict(manifest["audio"])
        self.protocol = None if manifest.get("protocol") is None else Protocol.from_dict(
            manifest["protocol"]
        )
        self.trials = [TrialRecord.from_dict(t) for t in manifest.get("trials", [])]
        self.journal = Journal(directory / JOURNAL)
        self.active: ActiveTrial | None = None
        #: who the trials started now record (another subject appended, else None)
        self.recording_subject: str | None = None
        self._signals: Any = None

    # --- creating and opening ------------------------------------------
    @classmethod
    def create(
        cls,
        directory: str | os.PathLike[str],
        *,
        subject: str,
        layout: SensorLayout,
        rate_hz: float = 250.0,
        audio: AudioSettings | None = None,
        operator: str = "",
        notes: str = "",
        device: Mapping[str, Any] | None = None,
        protocol: Protocol | None = None,
        lock: SessionLock | None = None,
    ) -> Session:
        """Make a new session in ``directory`` (created if missing; must not hold one).

        Parameters
        ----------
        subject:
            The participant's id, kept verbatim in the manifest; its file-safe
            form (:func:`safe_id`) is ``subject_id``.
        layout:
            The sensor layout every trial records.
        rate_hz:
            Nominal EMA frame rate, Hz.
        device:
            What the device says about itself (URL, model, serial), as JSON values.
        lock:
            The directory's lock, already held (:meth:`SessionClaim.create`); the
            session releases it when closed.
        """
        if not rate_hz > 0:
            raise UsageError(f"rate_hz={rate_hz}: must be positive")
        sid = safe_id(subject)
        d = Path(directory)
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise SessionError(f"session {d}: cannot create the directory: {e.strerror}") from None
        lock = lock or SessionLock(d)
        try:
            if (d / MANIFEST).exists():
                raise SessionError(f"session {d}: already holds a session ({MANIFEST}); open it")
            for sub in ("trials", "calibration"):
                (d / sub).mkdir(exist_ok=True)
            manifest = {
                "format": SESSION_FORMAT, "format_version": SESSION_FORMAT_VERSION,
                "tool": tool_name(), "created": utc_now(),
                "subject": str(subject), "subject_id": sid, "operator": str(operator),
                "notes": [notes] if notes else [], "device": dict(device or {}),
                "layout": layout.to_dict(), "rate_hz": float(rate_hz),
                "audio": (audio or AudioSettings()).to_dict(),
                "protocol": None if protocol is None else protocol.to_dict(),
                "protocols": [] if protocol is None else [_protocol_entry(protocol, subject)],
                "trials": [],
            }  # fmt: skip
            session = cls(d, manifest, lock)
            session._save()
            session.journal.append("session_created", subject=str(subject), subject_id=sid)
        except BaseException:
            lock.release()
            raise
        return session

    @classmethod
    def create_in(cls, parent: str | os.PathLike[str], *, subject: str, **kw: Any) -> Session:
        """:meth:`create` in ``parent/SUBJECT-YYYYMMDDTHHMMSS``, the subject made file-safe."""
        stamp = utc_now()[:19].replace("-", "").replace(":", "")
        return cls.create(Path(parent) / f"{safe_id(subject)}-{stamp}", subject=subject, **kw)

    @classmethod
    def open(
        cls,
        directory: str | os.PathLike[str],
        *,
        lock: SessionLock | None = None,
        subject: str | None = None,
        protocol: Protocol | None = None,
    ) -> Session:
        """Reopen an existing session (to record more trials, mark trials, recover).

        ``lock`` is the directory's lock if already held (:meth:`SessionClaim.open`).
        ``subject`` and ``protocol`` are who and what the trials recorded now
        are (checked by :func:`claim_session`): another subject is kept on each
        new trial and in ``subjects``, a protocol not used before is added to
        ``protocols``.

        Raises
        ------
        SessionError
            Another process holds the session, or there is none in ``directory``.
        FormatError
            ``session.json`` is not a session manifest.
        """
        d = Path(directory)
        if not (d / MANIFEST).is_file():
            raise SessionError(f"session {d}: no {MANIFEST} in it")
        lock = lock or SessionLock(d)
        try:
            m = read_json(d / MANIFEST)
            if not isinstance(m, dict) or m.get("format") != SESSION_FORMAT:
                raise FormatError(f"not an {SESSION_FORMAT} manifest", d / MANIFEST)
            try:
                session = cls(d, m, lock)
            except (KeyError, TypeError, ValueError) as e:
                raise FormatError(f"malformed session manifest ({e})", d / MANIFEST) from None
            session.journal.append("session_opened")
            session._note_use(subject, protocol)
        except BaseException:
            lock.release()
            raise
        return session

    def close(self) -> None:
        """Stop an open trial as ``interrupted``, then release the journal and the lock."""
        try:
            if self.active is not None:
                self.active.stop("interrupted", note="the session was closed during the trial")
            if self._lock.held:
                self.journal.append("session_closed")
        finally:
            self.journal.close()
            self._lock.release()

    def __enter__(self) -> Session:
        self._signals = interrupt_on_signals()
        self._signals.__enter__()
        return self

    def __exit__(self, exc_type: Any, exc: BaseException | None, tb: Any) -> None:
        try:
            if self.active is not None and isinstance(exc, KeyboardInterrupt):
                why = exc.signal if isinstance(exc, Interrupted) else "Ctrl-C"
                self.active.stop("interrupted", note=f"{why} during the trial")
        finally:
            try:
                self.close()
            finally:
                if self._signals is not None:
                    self._signals.__exit__(None, None, None)
                    self._signals = None

    def _note_use(self, subject: str | None, protocol: Protocol | None) -> None:
        """Keep who and what a reopened session records now (see :meth:`open`)."""
        changed = False
        if subject is not None and str(subject) != self.subject:
            self.recording_subject = str(subject)
            subjects = self._m.setdefault("subjects", [self.subject])
            if str(subject) not in subjects:
                subjects.append(str(subject))
                changed = True
        if protocol is not None:
            used = self._m.setdefault(
                "protocols", [] if self.protocol is None else [_protocol_entry(self.protocol, self.subject)]
            )
            if not any(u.get("sha256") == protocol.sha256 and u.get("source") == protocol.source
                       for u in used):  # fmt: skip
                used.append(_protocol_entry(protocol, subject or self.subject))
                changed = True
        if changed:
            self._save()
            self.journal.append("session_appended", subject=subject,
                                protocol=None if protocol is None else protocol.source,
                                sha256=None if protocol is None else protocol.sha256)  # fmt: skip

    def todo(self, plan: list[PlannedTrial]) -> list[PlannedTrial]:
        """The planned trials this session has no done trial of (status ``ok`` or ``bad``):
        what a resumed recording still records. A trial cut by a crash, interrupted
        or recovered does not count, so its prompt is offered again."""
        done = [t.prompt for t in self.trials if t.status in DONE]
        out = []
        for p in plan:
            if p in done:
                done.remove(p)
            else:
                out.append(p)
        return out

    # --- the manifest --------------------------------------------------
    @property
    def subject(self) -> str:
        return str(self._m["subject"])

    @property
    def subject_id(self) -> str:
        return str(self._m["subject_id"])

    @property
    def rate_hz(self) -> float:
        return float(self._m["rate_hz"])

    def to_dict(self) -> dict[str, Any]:
        """The manifest, as ``session.json`` holds it."""
        return {**self._m, "trials": [t.to_dict() for t in self.trials]}

    def _save(self) -> None:
        try:
            # a trial per line: rewritten after every trial, so the cost counts
            # (0.5 s indented at 1000 trials, 0.1 s so)
            write_json(self.directory / MANIFEST, self.to_dict(), flat_depth=2)
        except OSError as e:
            raise SessionError(f"session {self.directory}: cannot write {MANIFEST}: {e.strerror}") from None

    def trial(self, trial_id: int) -> TrialRecord:
        for t in self.trials:
            if t.id == trial_id:
                return t
        raise UsageError(f"trial_id: no trial {trial_id} in session {self.directory}")

    def _check_open(self) -> None:
        if not self._lock.held:
            raise SessionError(f"session {self.directory}: closed")

    # --- trials --------------------------------------------------------
    def start_trial(
        self,
        planned: PlannedTrial | str,
        *,
        retake_of: int | None = None,
        flush_interval_s: float = 0.25,
        info: RecordingInfo | None = None,
    ) -> ActiveTrial:
        """Open the next trial's file and record it as ``recording``.

        Parameters
        ----------
        planned:
            The protocol's trial (:meth:`Protocol.plan`), or a prompt text for an
            unplanned speech trial.
        retake_of:
            The id of the trial this one records again; that trial is marked ``retake``.
        info:
            What the source already says about the trial (a simulator's provenance);
            the prompt, the sync channel and the ``record`` step are added to it.
        """
        self._check_open()
        if self.active is not None:
            raise SessionError(f"session {self.directory}: trial {self.active.record.id} is still recording")
        if isinstance(planned, str):
            planned = PlannedTrial(TrialKind.SPEECH, "", planned)
        if retake_of is not None:
            self.trial(retake_of)
        tid = max((t.id for t in self.trials), default=0) + 1
        rec = TrialRecord(tid, planned.kind, planned, started=utc_now(), retake_of=retake_of,
                          subject=self.recording_subject)  # fmt: skip
        base = info if info is not None else RecordingInfo()
        info = base.replace(text=planned.text, sync_channel=self.audio.sync_channel).with_step(
            "record", {"session": self.subject_id, "trial": tid, "kind": planned.kind.value,
                       "device": self._m.get("device", {}).get("url")},
        )  # fmt: skip
        writer = TrialWriter(
            self.directory / rec.h5, self.layout, rate_hz=self.rate_hz,
            audio_rate_hz=self.audio.rate_hz, audio_channels=self.audio.channels, info=info,
            flush_interval_s=flush_interval_s,
        )  # fmt: skip
        self.trials.append(rec)
        if retake_of is not None:
            self.trial(retake_of).status = "retake"
        self._save()
        self.journal.append("trial_started", trial=tid, kind=planned.kind.value,
                            prompt_id=planned.prompt_id, retake_of=retake_of)  # fmt: skip
        self.active = ActiveTrial(self, rec, writer)
        return self.active

    def set_status(self, trial_id: int, status: str, note: str | None = None) -> TrialRecord:
        """Mark a closed trial ``ok``, ``bad`` or ``retake`` (with an optional note)."""
        self._check_open()
        if status not in MARKS:
            raise UsageError(f"status: {status!r}, expected one of {', '.join(MARKS)}")
        t = self.trial(trial_id)
        if t.status == "recording":
            raise SessionError(f"trial {trial_id} is still recording; stop it first")
        old, t.status = t.status, status
        if note:
            t.notes.append(note)
        self._save()
        self.journal.append("status", trial=trial_id, status=status, was=old, note=note)
        return t

    def add_note(self, text: str, trial_id: int | None = None) -> None:
        """A note on the session, or on trial ``trial_id``."""
        self._check_open()
        if trial_id is None:
            self._m.setdefault("notes", []).append(str(text))
        else:
            self.trial(trial_id).notes.append(str(text))
        self._save()
        self.journal.append("note", trial=trial_id, text=str(text))


class ActiveTrial:
    """A trial being recorded: feed it blocks, then :meth:`stop` it.

    Attributes
    ----------
    record : TrialRecord
        Its manifest entry (``status`` is ``recording`` until stopped).
    writer : TrialWriter
        The trial file.
    """

    def __init__(self, session: Session, record: TrialRecord, writer: TrialWriter) -> None:
        self.session = session
        self.record = record
        self.writer = writer
        self.dropped: dict[str, int] = {}

    def write_frames(self, block: FrameBlock) -> None:
        """Store EMA frames (seq holes filled with NaN frames)."""
        self._guarded(self.writer.write_frames, block)

    def write_audio(self, block: AudioBlock) -> None:
        """Store an audio block with its stamps."""
        self._guarded(self.writer.write_audio, block)

    def flush_if_due(self) -> None:
        """Flush if the flush interval has passed (a writer thread calls it when idle)."""
        self._guarded(lambda _: self.writer.flush_if_due(), None)

    def note_dropped(self, where: str, count: int) -> None:
        """Count ``count`` frames or blocks dropped upstream at ``where`` (a queue, a tap)."""
        self.dropped[where] = self.dropped.get(where, 0) + int(count)

    def note_step(self, name: str, params: dict[str, Any]) -> None:
        """A provenance step for the trial's info (the recorder's ``device_seq``)."""
        self.writer.note_step(name, params)

    def _guarded(self, write: Any, arg: Any) -> None:
        try:
            write(arg)
        except SessionError as e:
            self._failed(str(e))
            raise

    def _failed(self, error: str) -> None:
        """Record the trial ``interrupted`` by a write failure; the session goes on."""
        r, s = self.record, self.session
        r.status, r.stopped, r.error = "interrupted", utc_now(), error
        r.counts = {"frames": self.writer.n_frames, "audio_samples": self.writer.n_samples,
                    "dropped": dict(self.dropped)}  # fmt: skip
        s.active = None
        try:
            s._save()
            s.journal.append("trial_failed", trial=r.id, error=error)
        except SessionError:
            pass  # the disk that failed the trial may refuse these too; the trial error is raised

    def stop(self, status: str = "ok", note: str | None = None) -> TrialRecord:
        """Close and finalize the trial file and record the trial as ``status``.

        ``status`` is ``ok``, ``bad``, ``retake`` or ``interrupted``. The sync
        model, QA report, counts and the files with their sha256 go into the
        manifest.
        """
        if status not in (*MARKS, "interrupted"):
            raise UsageError(f"status: {status!r}, expected one of ok, bad, retake, interrupted")
        if self.session.active is not self:
            raise SessionError(f"trial {self.record.id} is not recording")
        try:
            self.writer.close()
            fin = finalize_trial(self.writer.path, dropped=self.dropped, root=self.session.directory)
        except (EmaError, OSError) as e:
            msg = str(e) if isinstance(e, EmaError) else f"{self.writer.path}: {e.strerror}"
            self._failed(msg)
            raise SessionError(msg) from None
        r = self.record
        r.status, r.stopped = status, utc_now()
        r.sync, r.sync_error, r.qa, r.counts, r.files = (
            fin.sync, fin.sync_error, fin.qa, fin.counts, fin.files
        )
        if note:
            r.notes.append(note)
        self.session.active = None
        self.session._save()
        self.session.journal.append(
            "trial_stopped", trial=r.id, status=status, frames=fin.counts["frames"],
            files={f["path"]: f["sha256"] for f in fin.files},
        )  # fmt: skip
        return r


def _protocol_entry(protocol: Protocol, subject: str) -> dict[str, Any]:
    """``protocols[i]`` of the manifest: a prompt list a session recorded from."""
    return {"source": protocol.source, "sha256": protocol.sha256, "first_used": utc_now(),
            "subject": str(subject), "prompts": len(protocol.prompts)}  # fmt: skip


class SessionClaim:
    """A session folder locked and checked before anything else is opened
    (:func:`claim_session`); :meth:`create` or :meth:`open` hands the lock to the
    :class:`Session`, :meth:`release` gives it back."""

    def __init__(self, directory: Path, lock: SessionLock, manifest: dict[str, Any] | None,
                 subject: str, protocol: Protocol | None, made: bool) -> None:  # fmt: skip
        self.directory = directory
        self.lock: SessionLock | None = lock
        self.manifest = manifest  #: the existing session's manifest, None for a new one
        self.subject = subject
        self.protocol = protocol
        self.recovered: list[Any] = []  #: what the recovery on claiming finished
        self._made = made

    @property
    def exists(self) -> bool:
        return self.manifest is not None

    def _take(self) -> SessionLock:
        if self.lock is None:
            raise SessionError(f"session {self.directory}: the claim was already used")
        lock, self.lock = self.lock, None
        return lock

    def create(self, **kw: Any) -> Session:
        """:meth:`Session.create` in the claimed (new) folder, with its subject and protocol."""
        return Session.create(self.directory, subject=self.subject, protocol=self.protocol,
                              lock=self._take(), **kw)  # fmt: skip

    def open(self) -> Session:
        """:meth:`Session.open` of the claimed session, recording its subject and protocol."""
        return Session.open(self.directory, lock=self._take(), subject=self.subject,
                            protocol=self.protocol)  # fmt: skip

    def release(self) -> None:
        """Give the lock back (a new folder this claim made, still empty, is removed)."""
        if self.lock is not None:
            self.lock.release()
            self.lock = None
            if self._made and self.manifest is None:
                try:
                    (self.directory / LOCK_NAME).unlink()
                    self.directory.rmdir()
                except OSError:
                    pass

    def __enter__(self) -> SessionClaim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _folder_state(d: Path) -> dict[str, Any] | None:
    """The manifest of the session in ``d``, None if ``d`` is missing or empty.

    Raises UsageError (``directory``) for anything else: a file, a folder holding
    other things, a ``session.json`` that is no emacap session.
    """
    if not d.exists():
        return None
    if not d.is_dir():
        raise UsageError(f"directory: {d} is a file, not a session folder")
    if not (d / MANIFEST).is_file():
        other = sorted(p.name for p in d.iterdir() if p.name != LOCK_NAME)
        if not other:
            return None
        shown = ", ".join(other[:3]) + (", ..." if len(other) > 3 else "")
        raise UsageError(f"directory: {d} is not an emacap session and not empty (it holds "
                         f"{shown}); give a new folder")  # fmt: skip
    try:
        m = read_json(d / MANIFEST)
    except FormatError as e:
        raise UsageError(f"directory: {d} is not an emacap session ({e})") from None
    if not isinstance(m, dict) or m.get("format") != SESSION_FORMAT:
        raise UsageError(f"directory: {d / MANIFEST} is not an {SESSION_FORMAT} manifest; "
                         "give a new folder")  # fmt: skip
    return m


def claim_session(
    directory: str | os.PathLike[str],
    *,
    subject: str,
    protocol: Protocol | None = None,
    append_to_session: bool = False,
    recover: bool = True,
) -> SessionClaim:
    """Lock and check a folder to record a session into, before the device is opened.

    The folder must be new (or empty), or hold an emacap session of ``subject``
    recorded from the same ``protocol`` (the same planned trials); another
    subject or protocol is refused unless ``append_to_session``. A session held
    by another recorder is refused by its lock (:class:`SessionLock`), and nothing
    in the folder is touched. With ``recover``, the trials a crash left
    (``recording``, or ``interrupted`` with no files) are finished by
    :func:`emacap.acquisition.recovery.recover_session` first, as ``emacap
    recover`` would; the claim's :attr:`SessionClaim.recovered` lists them.

    Raises
    ------
    SessionError
        Another recorder holds the folder, or its lock cannot be made.
    UsageError
        ``directory`` is not a session nor empty, or ``subject`` / ``protocol``
        differ from the session's (the message names ``append_to_session``).
    """
    d = Path(directory)
    _folder_state(d)  # refused before anything is written into a foreign folder
    made = not d.exists()
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise SessionError(f"session {d}: cannot create the directory: {e.strerror}") from None
    lock = SessionLock(d)
    claim = SessionClaim(d, lock, None, str(subject), protocol, made)
    try:
        claim.manifest = m = _folder_state(d)  # again, under the lock
        if m is not None and not append_to_session:
            _check_same(d, m, str(subject), protocol)
        if m is not None and recover and _needs_recovery(m):
            from .recovery import recover_session  # recovery imports this module

            lock.release()  # the recovery takes the lock itself; a recorder in between wins
            claim.lock = None
            claim.recovered = recover_session(d)
            claim.lock = SessionLock(d)
            claim.manifest = _folder_state(d)
    except BaseException:
        claim.release()
        raise
    return claim


def _needs_recovery(m: Mapping[str, Any]) -> bool:
    return any(t.get("status") == "recording" or (t.get("status") == "interrupted" and not t.get("files"))
               for t in m.get("trials") or [])  # fmt: skip


def _check_same(d: Path, m: Mapping[str, Any], subject: str, protocol: Protocol | None) -> None:
    if subject != str(m.get("subject")):
        raise UsageError(f"subject: {subject!r} is not the subject of session {d} "
                         f"({m.get('subject')!r}); append_to_session records it there anyway")  # fmt: skip
    if protocol is None or m.get("protocol") is None:
        return
    try:
        old = Protocol.from_dict(m["protocol"])
    except (KeyError, TypeError, ValueError):
        raise FormatError("malformed protocol in the session manifest", d / MANIFEST) from None
    if not old.same_plan(protocol):
        what = ("has changed since" if protocol.source == old.source else
                f"asks for other trials than {old.source}, the prompt list of")
        raise UsageError(f"protocol: {protocol.source or 'this protocol'} {what} session {d}; "
                         "append_to_session records it there anyway")  # fmt: skip
