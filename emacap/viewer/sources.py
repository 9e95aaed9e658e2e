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
import mmap
import os
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import EmaError, FormatError
from ..model import FrameBlock, Recording
from ..recording_info import CoordinateFrame
from .headframe import ViewFrame

__all__ = ["Trial", "Source", "Viewed", "open_source", "for_viewing"]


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


@dataclass(frozen=True)
class Viewed:
    """A trial as the replay view keeps it: what it draws, and nothing else.

    Attributes
    ----------
    frame : ViewFrame
        The trial in the frame the head views draw
        (:func:`~emacap.viewer.headframe.view_frame`: occlusal or anatomical head
        frame, frames whose references do not fit drawn with the last good head
        pose, marked). ``frame.recording.frames.positions`` ((n, ch, 3) float32,
        mm) is memory of its own, never a view of the file's map, so the file is
        let go once the trial is open; the coil angles and rms are not kept (NaN,
        and the extra values 0: broadcasts that take no memory).
    qa : QaReport
        The trial's QA (:func:`emacap.calibration.qa.qa_report`) of the positions
        drawn, taken before the rms was let go.
    """

    frame: ViewFrame
    qa: Any

    @property
    def recording(self) -> Recording:
        return self.frame.recording

    @property
    def note(self) -> str:
        """The frame shown and how it was reached (the details panel's line)."""
        return self.frame.note


#: Frames taken from the file at a time; its pages are let go after each block.
BLOCK_FRAMES = 16384


def for_viewing(rec: Recording, calibration: Any = None) -> Viewed:
    """``rec`` as the replay view draws it, with its QA, keeping only the positions
    (:class:`Viewed`).

    ``calibration`` is a :class:`~emacap.calibration.session.SessionCalibration`
    or None (then the trial's own reference sensors, if it has three, define the
    head frame). A device-frame trial is head-corrected
    :data:`BLOCK_FRAMES` at a time (:func:`~emacap.calibration.correction.plan_correction`,
    equal to the whole-trial correction within float32 rounding) and the file's
    pages are let go after each block: a 1-hour 16-channel ``.pos`` keeps its
    positions (0.43 x the file) and never holds the file and its corrected copy
    at once. The frame drawn is :func:`~emacap.viewer.headframe.view_frame`'s.
    """
    from ..calibration.qa import qa_report
    from .headframe import view_frame

    view = _streamed(rec, calibration) or _kept(view_frame(rec, calibration))
    qa = qa_report(view.recording)
    frames = view.recording.frames
    # the rms was for the QA: what the view keeps is what it draws
    frames = replace(frames, rms=np.broadcast_to(np.float32(np.nan), frames.rms.shape))
    return Viewed(replace(view, recording=replace(view.recording, frames=frames)), qa)


def _streamed(rec: Recording, calibration: Any) -> ViewFrame | None:
    """A device-frame trial with three references in the frame ``view_frame`` draws it
    in, head-corrected a block at a time from its file; None for any other trial,
    or one whose correction fails (``view_frame`` says why)."""
    from ..calibration.correction import plan_correction
    from ..calibration.pose import reference_pose
    from .headframe import anatomical_frame, frame_name, hold_pose

    refs = list(rec.layout.references)
    if rec.frame is not CoordinateFrame.DEVICE or (calibration is None and len(refs) < 3):
        return None
    try:
        if calibration is not None:  # its own frame, which its palate is traced in too
            refs = calibration.channels_in(rec.layout, rec.source or "recording")
            pose, occlusal, how = calibration.reference_pose, calibration.occlusal, "session calibration"
        else:
            pose = reference_pose(rec.frames, refs, rec.rate_hz, source=rec.source)
            occlusal = anatomical_frame([rec.layout.names[c] for c in refs], pose.positions)
            how = "the trial's references"
        plan = plan_correction(rec, refs, pose, occlusal=occlusal, rotate_angles=False)
    except EmaError:
        return None
    target = pose.positions if occlusal is None else occlusal.transform.apply(pose.positions)
    f = rec.frames
    n, ch = f.positions.shape[:2]
    pos, rms, flags = np.empty((n, ch, 3), np.float32), np.empty((n, ch), np.float32), f.flags.copy()
    held, tracked = np.zeros(n, bool), np.zeros((n, len(refs)), bool)
    last = None
    _let_go(f.positions)  # what the plan's whole-trial pass left resident
    for a, block in zip(range(0, n, BLOCK_FRAMES), plan.blocks(BLOCK_FRAMES), strict=True):
        b = a + len(block)
        block, held[a:b], last = hold_pose(f[a:b], block, refs, target, last)
        pos[a:b], flags[a:b], rms[a:b] = block.positions, block.flags, f.rms[a:b]
        tracked[a:b] = np.isfinite(f.positions[a:b, refs]).all(axis=2)
        _let_go(f.positions)
    name = frame_name(occlusal)
    note = f"{name} (head-corrected by {how})"
    if held.any():
        note += f"; {int(held.sum())} frames with the last good head pose"
    shown = replace(rec, frames=_drawn(f, pos, rms, flags), metadata=plan.metadata, info=plan.info)
    return ViewFrame(shown, name, occlusal is not None, note, held,
                     tuple(rec.layout.names[c] for c in refs), tracked)  # fmt: skip


def _kept(view: ViewFrame) -> ViewFrame:
    """``view`` with its positions and rms in memory of their own, copied a block at a
    time from the file (its pages let go after each), and nothing else per channel."""
    f = view.recording.frames
    n, ch = f.positions.shape[:2]
    own = f.positions.flags.owndata
    pos = f.positions if own else np.empty((n, ch, 3), np.float32)
    rms = np.empty((n, ch), np.float32)
    _let_go(f.positions)
    for a in range(0, n, BLOCK_FRAMES):
        b = min(n, a + BLOCK_FRAMES)
        if not own:
            pos[a:b] = f.positions[a:b]
        rms[a:b] = f.rms[a:b]
        _let_go(f.positions)
    return replace(view, recording=replace(view.recording, frames=_drawn(f, pos, rms, f.flags)))


def _drawn(f: FrameBlock, positions: np.ndarray, rms: np.ndarray, flags: np.ndarray) -> FrameBlock:
    """``f``'s timing with these positions, rms and flags; no angles (NaN) nor extra
    values (0), as broadcasts that take no memory."""
    n, ch = positions.shape[:2]
    return FrameBlock(f.seq, f.device_time_ns, f.host_time_ns, positions,
                      np.broadcast_to(np.float32(np.nan), (n, ch, 2)), rms, flags,
                      np.broadcast_to(np.float32(0), (n, ch)))  # fmt: skip


def _let_go(a: np.ndarray) -> None:
    """Drop the resident pages of the file map under ``a``, if it is a view of one.

    The kernel reads them again from the file when they are touched, so a pass
    over a long mapped file holds a block of it at a time, not all of it; an
    array in memory is left as it is.
    """
    base: Any = a
    while base is not None and not isinstance(base, mmap.mmap):
        base = getattr(base, "base", None)
    advice = getattr(mmap, "MADV_DONTNEED", None)
    if base is not None and advice is not None:
        base.madvise(advice)
