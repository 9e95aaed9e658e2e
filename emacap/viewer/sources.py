"""What the replay view opens: one trial file, or every trial of a session folder.

A file is anything :func:`emacap.formats.read_recording` reads (``.pos`` with
its ``.wav``, mview ``.mat``, EST, NDI Wave ``.tsv``) or a session's ``.h5``
trial. A folder is a session ``emacap record`` or ``emacap simulate --out``
wrote (``session.json``: every trial with its prompt, status, sync and QA) or a
folder of ``.pos`` trials (a Carstens recording, listed by
:func:`~emacap.formats.carstens.carstens_folder`: the AG501's own mono audio is
on its device-locked clock). Nothing here writes: a session another process is
recording, or one with trials still marked ``recording``, is read through HDF5's
SWMR reader and :attr:`Source.read_only` says why.

The view draws the midsagittal plane of the head frame, so a device-frame trial
is head-corrected for viewing (by the session calibration when given, else by
its own reference sensors at rest); a trial that cannot be is shown as it is,
with :attr:`Trial.frame_note` saying so.
"""

from __future__ import annotations

import errno
import fcntl
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

from ..errors import EmaError, FormatError
from ..model import Recording
from ..recording_info import CoordinateFrame

__all__ = ["Trial", "Source", "open_source", "for_viewing"]


@dataclass
class Trial:
    """One entry of the trial list. ``load`` reads it (on demand: a session is long)."""

    name: str
    load: Callable[[], Recording]
    prompt: str = ""
    status: str = ""
    sync: str = ""
    qa: str = ""
    notes: list[str] = field(default_factory=list)
    frame_note: str = ""

    def summary(self) -> str:
        """One line: name, status, sync and QA (what the trial list shows)."""
        parts = [self.name]
        parts += [p for p in (self.status, self.sync and f"sync {self.sync}", self.qa and f"QA {self.qa}") if p]
        return "  ".join(parts)


@dataclass
class Source:
    """A file or a session folder opened for viewing."""

    path: Path
    trials: list[Trial]
    read_only: str | None = None  #: why the session is opened read-only, or None
    session: bool = False  #: a session folder (``session.json``), with its calibration trials


def _recorder_pid(folder: Path) -> str | None:
    """The pid of a recorder holding ``folder``'s session lock, or None if nobody does."""
    from ..acquisition.lock import LOCK_NAME

    lock = folder / LOCK_NAME
    try:
        fd = os.open(lock, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        # a shared lock conflicts only with the recorder's exclusive one, and leaves the file as it is
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    except OSError as e:
        if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
            return None
        return os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "unknown"
    finally:
        os.close(fd)


def _sync_text(t: dict[str, Any]) -> str:
    quality = (t.get("sync") or {}).get("quality") or {}
    if quality:
        res = quality.get("residual_max_us")
        return f"{quality.get('method', '?')}" + (f", max residual {res:.1f} µs" if res is not None else "")
    return f"none ({t['sync_error']})" if t.get("sync_error") else ""


def _recorded_session(folder: Path, manifest: dict[str, Any]) -> Source:
    from ..acquisition.session import TrialRecord
    from ..acquisition.storage import read_trial_file
    from ..acquisition.verify import verify_trial

    trials = []
    recording = []
    live = _recorder_pid(folder) is not None
    for t in manifest.get("trials", []):
        try:
            h5 = folder / TrialRecord.from_dict(t).h5
            check = verify_trial(folder, t)  # sizes only: a session is long
        except (KeyError, TypeError, ValueError) as e:
            raise FormatError(f"malformed trial in the session manifest ({e})", folder) from None

        def load(h5: Path = h5, check: Any = check) -> Recording:
            if not check.ok:  # a damaged file is named, never handed to HDF5
                raise FormatError(f"trial {check.name}: {check.to_text()}", folder)
            return read_trial_file(h5, check_length=not live).to_recording()

        if t["status"] == "recording":
            recording.append(t["name"])
        trials.append(Trial(
            f"{t['name']} {t['kind']}", load, t["prompt"]["text"],
            t["status"] if check.ok else check.to_text(), _sync_text(t),
            (t.get("qa") or {}).get("status") or "", list(t.get("notes") or []),
        ))  # fmt: skip
    pid = _recorder_pid(folder)
    why = None
    if pid is not None:
        why = f"being recorded (pid {pid}): read-only, SWMR read"
    elif recording:
        why = f"half-written (trial {', '.join(recording)} not finished): read-only, SWMR read"
    return Source(folder, trials, why, session=True)


def _carstens_source(folder: Path, reader: Callable[[Path], Recording]) -> Source:
    """A folder of ``.pos`` trials (Carstens' recorder: NNNN.pos + NNNN.wav, no
    session.json), listed by :func:`~emacap.formats.carstens.carstens_folder`; the
    AG501's own audio is shown on its device-locked clock."""
    from ..formats.carstens import carstens_folder
    from ..sync.device import folder_trial_sync

    try:
        listed = carstens_folder(folder)
    except FormatError:
        raise FormatError("no trials in this folder (no session.json of emacap record, no .pos "
                          "files)", folder) from None  # fmt: skip
    trials = []
    for t in listed:
        result = folder_trial_sync(t)
        sync = ""
        if result is not None:
            q = result.quality
            sync = q.method + (f", {q.trailing_samples} trailing samples"
                               if q.trailing_samples is not None else "")  # fmt: skip
            sync += "".join(f", {f}" for f in q.flags[1:])
        trials.append(Trial(t.stem, partial(_with_device_sync, reader, t.pos), sync=sync,
                            notes=[t.error] if t.error else []))  # fmt: skip
    return Source(folder, trials)


def _with_device_sync(reader: Callable[[Path], Recording], path: Path) -> Recording:
    """``reader(path)`` with the device-locked sync record when its audio is the AG501's
    own and it carries no sync record (so the view plays it on the right clock)."""
    from ..sync.align import synchronize_recording
    from ..sync.device import recording_is_device_recorded

    rec = reader(path)
    if rec.info.sync is None and recording_is_device_recorded(rec) and len(rec.frames):
        rec = synchronize_recording(rec).attach_to(rec)
    return rec


def open_source(path: str | os.PathLike[str], *, reader: Callable[[Path], Recording]) -> Source:
    """Open a trial file or a session folder.

    Parameters
    ----------
    path : path
        A file, a trial stem (``session/0003``) or a folder.
    reader : callable
        Reads one positions file (``read_recording`` with the caller's layout
        and leniency); ``.h5`` trials are read by
        :func:`emacap.acquisition.storage.read_trial_file`.

    Raises
    ------
    FormatError
        Not a file any reader knows, or a folder with no trials in it.
    """
    from ..acquisition.session import MANIFEST, SESSION_FORMAT
    from ..acquisition.storage import read_trial_file
    from ..formats.sidecar import read_json

    p = Path(path)
    if p.is_dir():
        if (p / MANIFEST).is_file():
            m = read_json(p / MANIFEST)
            if isinstance(m, dict) and m.get("format") == SESSION_FORMAT:
                return _recorded_session(p, m)
        return _carstens_source(p, reader)
    if p.suffix.lower() == ".h5":
        # a truncated file is one line (not HDF5's endless retries), unless a recorder grows it
        data = read_trial_file(p, check_length=_recorder_pid(p.parent.parent) is None)
        why = "half-written (still recording): read-only, SWMR read" if data.state == "recording" else None
        return Source(p, [Trial(p.stem, data.to_recording, status=data.state)], why)
    return Source(p, [Trial(p.stem if p.suffix else p.name, partial(reader, p))])


def for_viewing(rec: Recording, calibration: Any = None) -> tuple[Recording, str]:
    """``rec`` in the head (or occlusal) frame if it can be, and a note on the frame shown.

    ``calibration`` is a :class:`~emacap.calibration.session.SessionCalibration`
    or None (then the trial's own reference sensors, if it has three, define the
    head frame).
    """
    if rec.frame is not CoordinateFrame.DEVICE:
        return rec, f"{rec.frame.value} frame"
    from ..calibration.headcorr import correct_recording
    from ..calibration.pose import reference_pose

    refs = rec.layout.references
    try:
        if calibration is not None:
            out = calibration.correct(rec)
        elif len(refs) < 3:
            return rec, f"device frame (not head-corrected: {len(refs)} reference sensors, 3 needed)"
        else:
            pose = reference_pose(rec.frames, refs, rec.rate_hz, source=rec.source)
            out = correct_recording(rec, refs, pose)
    except EmaError as e:
        return rec, f"device frame (not head-corrected: {e})"
    how = "session calibration" if calibration is not None else "the trial's references"
    return out, f"{out.frame.value} frame (head-corrected by {how})"
