"""Which utterances a source holds: :func:`list_utterances`.

A source is one of

* a session folder as ``emacap record`` writes it (``session.json`` with the
  trials' ``files``: the ``trials/NNNN.pos`` + ``.wav`` copies; calibration trials
  skipped), or as ``emacap simulate`` writes it (``session.json`` listing
  ``NNNN.pos`` + ``NNNN.wav`` trials); trials whose ``status`` is not among the
  wanted ones are left out (a trial without a status is ``ok``);
* a Carstens folder (``NNNN.pos`` + ``NNNN.wav`` as the AG501's own recorder
  writes them, no ``session.json``: :func:`~emacap.formats.carstens.carstens_folder`),
  every trial an utterance of one session whose first trial with its references
  all tracked gives the head frame;
* one ``.pos`` trial (with its ``.wav`` beside it);
* one mview ``.mat`` file.

This is the one place that knows source layouts; the writer only sees
:class:`Utterance` records.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from ..errors import FormatError, SessionError, UsageError
from ..formats.carstens import carstens_folder, is_carstens_folder
from ..formats.sidecar import read_json

__all__ = ["Utterance", "list_utterances", "utterance_id"]

#: Haskins file names begin with the speaker (``F01_B01_S01_R01_N.mat``).
_HASKINS_SPEAKER = re.compile(r"^([FM]\d+)_")


@dataclass(frozen=True)
class Utterance:
    """One trial to export (plain values, so it crosses process boundaries).

    Attributes
    ----------
    id : str
        Corpus id: file-name safe, unique within an export.
    path : str
        The positions file (``.pos`` or mview ``.mat``).
    subject, session, trial : str
        Who, which session, which trial of it.
    text : str or None
        The prompt, when the source lists it (else the recording's ``info.text``).
    status : str
        The trial's status in its session (``ok`` for single files).
    calibration : str or None
        The session calibration file (:meth:`SessionCalibration.load`), if any.
    references : tuple of str
        Without a calibration: the session's trials, in order, of which the first
        whose references are all present and tracked gives every trial of the
        session one head frame (a bad first trial does not decide the session).
        Empty for single files, which use their own references.
    session_dir : str or None
        The session folder: its calibration trials, when it has any, give the
        calibration before ``reference`` does
        (:func:`~emacap.acquisition.session_calibration.calibrate_from_trials`,
        as the viewer draws the session).
    layout : str or None
        The sensor layout to read the trial with (a built-in name or a layout
        file, the ``--layout`` given), else the file's own.
    """

    id: str
    path: str
    subject: str
    session: str
    trial: str
    text: str | None = None
    status: str = "ok"
    calibration: str | None = None
    references: tuple[str, ...] = ()
    session_dir: str | None = None
    layout: str | None = None


def utterance_id(*parts: str) -> str:
    """``parts`` joined by ``_``; anything but letters, digits, ``_``, ``-`` and ``.`` is ``-``."""
    return "_".join(re.sub(r"[^A-Za-z0-9._-]+", "-", p).strip("-.") or "x" for p in parts)


def list_utterances(
    sources: Iterable[str | Path], statuses: Sequence[str] = ("ok",), layout: str | None = None
) -> list[Utterance]:
    """The utterances of ``sources``, sorted by id.

    Parameters
    ----------
    sources : iterable of path
        Session folders, ``.pos`` trials, mview ``.mat`` files.
    statuses : sequence of str
        Trial statuses to take from session folders.
    layout : str, optional
        A layout (built-in name or file) every utterance is read with.

    Raises
    ------
    SessionError
        A session folder has no trial with a wanted status.
    UsageError
        A source does not exist or is of another kind (naming ``sources``), or
        two sources give the same id.
    """
    out: list[Utterance] = []
    for src in sources:
        p = Path(src)
        if p.is_dir() and is_carstens_folder(p):
            out.extend(_carstens(p))
        elif p.is_dir():
            out.extend(_session(p, tuple(statuses)))
        elif p.is_file() and p.suffix.lower() in (".pos", ".mat"):
            out.append(_single_file(p))
        elif p.is_file():
            raise UsageError(f"sources: {p} is neither a .pos trial, an mview .mat nor a session folder")
        else:
            raise UsageError(f"sources: {p} does not exist")
    if layout is not None:
        out = [replace(u, layout=layout) for u in out]
    seen: dict[str, Utterance] = {}
    for u in out:
        if u.id in seen:
            raise UsageError(f"sources: {seen[u.id].path} and {u.path} both give the id {u.id!r}")
        seen[u.id] = u
    return sorted(out, key=lambda u: u.id)


def _single_file(p: Path) -> Utterance:
    m = _HASKINS_SPEAKER.match(p.name)
    folder = p.resolve().parent.name
    subject = m.group(1) if m else folder
    return Utterance(utterance_id(p.stem), str(p), subject, folder, p.stem)


def _carstens(folder: Path) -> list[Utterance]:
    """Every trial of a Carstens folder; the first one with its references tracked
    gives the head frame."""
    name = folder.resolve().name
    trials = carstens_folder(folder)
    references = tuple(str(t.pos) for t in trials)
    return [Utterance(utterance_id(name, t.stem), str(t.pos), name, name, t.stem,
                      references=references) for t in trials]  # fmt: skip


def _session(folder: Path, statuses: tuple[str, ...]) -> list[Utterance]:
    manifest_path = folder / "session.json"
    if not manifest_path.is_file():
        raise UsageError(f"sources: {folder} is a folder without session.json, not a session")
    manifest = read_json(manifest_path)
    trials = manifest.get("trials") if isinstance(manifest, dict) else None
    if not isinstance(trials, list):
        raise FormatError("session manifest: no 'trials' list", manifest_path)
    name = folder.resolve().name
    subject = str(manifest.get("subject") or name)
    calibration = manifest.get("calibration")
    cal_path = str(folder / calibration) if isinstance(calibration, str) else None
    # Calibration trials (biteplate, palate, rest) of a recorded session are no utterances.
    speech = [e for e in trials if not (isinstance(e, dict) and e.get("kind", "speech") != "speech")]
    references = tuple(str(folder / _trial_pos(e, manifest_path)) for e in speech
                       if cal_path is None and _usable(e))  # fmt: skip
    found: list[Utterance] = []
    others: dict[str, int] = {}
    for entry in speech:
        pos = _trial_pos(entry, manifest_path)
        status = str(entry.get("status", "ok"))
        if status not in statuses:
            others[status] = others.get(status, 0) + 1
            continue
        trial = str(entry.get("trial") or entry.get("name") or Path(pos).stem)
        text = _text(entry)
        found.append(
            Utterance(utterance_id(name, trial), str(folder / pos), subject, name, trial,
                      text, status, cal_path, references, str(folder))  # fmt: skip
        )
    if not found:
        held = ", ".join(f"{n} {s}" for s, n in sorted(others.items())) or "no trials"
        raise SessionError(
            f"session {folder}: no trial with status {' or '.join(statuses)} ({held})"
        )
    return found


def _usable(entry: Any) -> bool:
    """A trial that may give the session's head frame: one not superseded or half
    recorded (``bad`` trials may still hold a good reference pose)."""
    return not isinstance(entry, dict) or entry.get("status", "ok") not in (
        "recording", "interrupted", "retake")


def _trial_pos(entry: Any, manifest_path: Path) -> str:
    """The trial's ``.pos``: ``pos`` of a simulated session's entry, or the ``.pos``
    copy among a recorded session's ``files`` (``docs/session-format.md``)."""
    if isinstance(entry, dict):
        if isinstance(entry.get("pos"), str):
            return str(entry["pos"])
        for f in entry.get("files") or []:
            path = f.get("path") if isinstance(f, dict) else None
            if isinstance(path, str) and path.endswith(".pos"):
                return path
    raise FormatError("session manifest: a trial without its 'pos' file", manifest_path)


def _text(entry: dict[str, Any]) -> str | None:
    for key in ("text", "prompt"):
        if isinstance(entry.get(key), str):
            return str(entry[key])
        if isinstance(entry.get(key), dict) and isinstance(entry[key].get("text"), str):
            return str(entry[key]["text"])  # a recorded session's prompt record
    return None
