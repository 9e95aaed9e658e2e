"""Sessions and trials as a BIDS motion dataset (``docs/bids.md``).

:func:`export_bids` writes one: a ``sub-`` per participant, a ``ses-`` per
session, a run per trial, each through :func:`emacap.formats.bids.write_motion`,
with ``dataset_description.json``, ``participants.tsv``, each subject's
``sessions.tsv``, each session's ``scans.tsv`` (``acq_time``: when the trial
started), a ``README`` and the ``.bidsignore`` that names emacap's own files
(the audio, the description record, TextGrids). The positions are written as
recorded (a raw dataset: no head correction).
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ..atomic import write_text_atomic
from ..errors import EmaError, UsageError
from ..formats import read_recording, write_recording
from ..formats.bids import BIDS_VERSION, BIDSIGNORE, BidsName, bids_label, write_motion
from ..formats.sidecar import read_json, write_json
from ..recording_info import MetadataLossWarning, tool_name
from .pool import ordered_map
from .sources import Utterance, list_utterances

__all__ = ["BidsReport", "export_bids"]

Wrap = Callable[[Iterable[dict[str, Any]], int], Iterable[dict[str, Any]]]
#: The task of a session whose protocol names no prompt file, and of single files.
DEFAULT_TASK = "reading"
#: Runs handed to a worker at a time (a run is a whole trial: seconds of text to format).
RUNS_PER_TASK = 2


@dataclass
class BidsReport:
    """What :func:`export_bids` wrote.

    ``skipped`` lists ``{"id", "reason"}`` of the trials left out (unreadable).
    """

    out: str
    subjects: int = 0
    sessions: int = 0
    recordings: int = 0
    skipped: list[dict[str, str]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class _Session:
    """What a session folder's manifest says that the utterances do not."""

    folder: Path
    task: str
    created: str
    started: dict[str, str]
    hardware: dict[str, str]


@dataclass(frozen=True)
class _Run:
    utt: Utterance
    name: BidsName
    acq_time: str
    hardware: dict[str, str]


def _session(folder: Path) -> _Session:
    # a Carstens folder has no manifest: its trials are all there is to say
    m = read_json(folder / "session.json") if (folder / "session.json").exists() else {}
    m = m if isinstance(m, dict) else {}
    protocol = m.get("protocol") if isinstance(m.get("protocol"), dict) else {}
    source = str((protocol or {}).get("source") or "")
    # a prompt file names the task (prompts.txt → prompts); a tool's name does not
    task = bids_label(Path(source).stem, "protocol") if Path(source).suffix.lower() in (
        ".txt", ".csv") and any(c.isalnum() for c in Path(source).stem) else DEFAULT_TASK
    started = {str(t.get("name") or t.get("trial") or ""): str(t.get("started") or "")
               for t in m.get("trials") or [] if isinstance(t, dict)}  # fmt: skip
    dev = m.get("device") if isinstance(m.get("device"), dict) else {}
    hardware = {k: str((dev or {}).get(src)) for k, src in (
        ("ManufacturersModelName", "model"), ("DeviceSerialNumber", "serial"),
        ("Manufacturer", "manufacturer")) if (dev or {}).get(src) not in (None, "", "unknown")}  # fmt: skip
    return _Session(folder.resolve(), task, str(m.get("created") or ""), started, hardware)


def _acq_time(iso: str) -> str:
    """BIDS ``acq_time`` (``YYYY-MM-DDThh:mm:ss[.000000][Z]``) of a manifest's UTC time."""
    return iso if len(iso) >= 19 and iso[10] == "T" else "n/a"


def _session_label(session: str, subject: str) -> str:
    """A session's label: its name without the subject's prefix that ``Session.create_in``
    adds (``P01-20261217T052026`` → ``20261217T052026``)."""
    rest = session[len(subject) + 1:]
    if session.startswith(subject) and session[len(subject):][:1] in ("-", "_") and \
            any(c.isalnum() for c in rest):
        return bids_label(rest, "session")
    return bids_label(session, "session")


def _plan(utts: Sequence[Utterance], sessions: Sequence[_Session]) -> list[_Run]:
    """Each utterance's BIDS name, acquisition time and device."""
    runs: list[_Run] = []
    seen: dict[tuple[str, str, str, int], str] = {}
    loose: dict[tuple[str, str], int] = {}
    for u in utts:
        path = Path(u.path).resolve()
        ses = next((s for s in sessions if path.is_relative_to(s.folder)), None)
        sub = bids_label(u.subject, "subject")
        label = _session_label(u.session, u.subject)
        if ses is not None and u.trial.isdigit():
            run = int(u.trial)
        else:
            run = loose[(sub, label)] = loose.get((sub, label), 0) + 1
        task = ses.task if ses else DEFAULT_TASK
        key = (sub, label, task, run)
        if key in seen:
            raise UsageError(f"sources: {seen[key]} and {u.path} would both be "
                             f"sub-{sub} ses-{label} task-{task} run-{run}")  # fmt: skip
        seen[key] = u.path
        runs.append(_Run(u, BidsName(sub, task, label, run=run),
                         _acq_time(ses.started.get(u.trial, "")) if ses else "n/a",
                         ses.hardware if ses else {}))  # fmt: skip
    return runs


def _check_out(out: Path, force: bool) -> None:
    """Refuse an ``out`` that is not empty unless ``force``, and one that holds no BIDS
    dataset (``dataset_description.json``) even with it."""
    from .staging import holds_files

    if out.exists() and not out.is_dir():
        raise UsageError(f"out: {out} is a file, not a dataset folder")
    if not holds_files(out):
        return
    if not force:
        raise UsageError(f"out: {out} is not empty; force=True replaces the dataset in it")
    if not (out / "dataset_description.json").is_file():
        raise UsageError(f"out: {out} holds no dataset_description.json: not a BIDS dataset, "
                         "so it is never replaced, not even with force=True; choose a new "
                         "or empty folder")  # fmt: skip


def _tsv(path: Path, header: Sequence[str], rows: Iterable[Sequence[str]]) -> None:
    write_text_atomic(path, "".join("\t".join(r) + "\n" for r in [header, *rows]))


def _write_run(run: _Run, out: Path, textgrid: bool) -> dict[str, Any]:
    """Write one run; ``{"id", "file"}`` or ``{"id", "skipped"}``."""
    try:
        rec = read_recording(run.utt.path, layout=run.utt.layout)
        if run.utt.text and not rec.info.text:
            rec.info = rec.info.replace(text=run.utt.text)
        (out / run.name.folder).mkdir(parents=True, exist_ok=True)
        write_motion(out / run.name.motion_tsv, rec, hardware=run.hardware)
        if textgrid and len(rec.frames):
            with warnings.catch_warnings():  # a TextGrid holds only labels: of course
                warnings.simplefilter("ignore", MetadataLossWarning)
                write_recording(out / run.name.folder / f"{run.name.stem}_labels.TextGrid", rec)
    except EmaError as e:
        return {"id": run.utt.id, "skipped": str(e)}
    return {"id": run.utt.id, "file": run.name.motion_tsv.as_posix()}


def export_bids(
    sources: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    *,
    statuses: Sequence[str] = ("ok",),
    force: bool = False,
    textgrid: bool = False,
    progress: Wrap | None = None,
    workers: int | None = None,
    layout: str | None = None,
) -> BidsReport:
    """Export ``sources`` as a BIDS motion dataset (BIDS 1.9) in ``out``.

    Parameters
    ----------
    sources : sequence of path
        Session folders (trials with a status in ``statuses``; calibration trials
        are left out), ``.pos`` trials, mview ``.mat`` files
        (:func:`~emacap.export.sources.list_utterances`).
    out : path
        The dataset folder: new, empty, or (with ``force``) a BIDS dataset. It is
        written into a temporary folder beside it and swapped in once complete
        (:mod:`emacap.export.staging`): a failed export leaves ``out`` as it was.
    statuses : sequence of str
        Trial statuses to export from session folders.
    force : bool
        Replace a BIDS dataset (a folder with ``dataset_description.json``); a
        folder that is not one is never replaced.
    textgrid : bool
        Also write each run's labels (prompt, words, phones) as
        ``<stem>_labels.TextGrid`` beside it (listed in ``.bidsignore``).
    progress : callable, optional
        ``progress(results, total)`` wraps the iterator of finished runs.
    workers : int, optional
        Processes writing the runs, 1 … 512 (default: the CPU count); 1 writes them
        in this process. The dataset is the same bytes either way.
    layout : str, optional
        A sensor layout (built-in name or file) to read every source with.

    Returns
    -------
    BidsReport

    Raises
    ------
    UsageError
        ``out`` is not empty (without ``force``), two sources map to the same
        subject, session, task and run, or no trial could be written.
    SessionError
        A session holds no trial with a wanted status.
    """
    from .corpus import check_statuses, check_workers
    from .staging import staged, swap_in

    check_workers(workers)
    check_statuses(tuple(statuses))
    names = [os.fspath(p) for p in sources]
    if not names:
        raise UsageError("sources: nothing to export")
    utts = list_utterances(names, statuses, layout)
    sessions = [_session(Path(n)) for n in names if Path(n).is_dir()]
    runs = _plan(utts, sessions)
    dest = Path(out)
    _check_out(dest, force)
    with staged(dest) as work:
        report = _write_dataset(work / "dataset", names, runs, sessions, textgrid, progress,
                                workers)  # fmt: skip
        swap_in(work / "dataset", dest, work)
    report.out = str(dest)
    return report


def _write_dataset(root: Path, names: list[str], runs: list[_Run], sessions: list[_Session],
                   textgrid: bool, progress: Wrap | None, workers: int | None) -> BidsReport:  # fmt: skip
    """The dataset in ``root`` (the staging folder)."""
    root.mkdir()
    n_workers = workers if workers is not None else (os.cpu_count() or 1)
    done = {r["id"]: r for r in ordered_map(_write_run, (runs, [root] * len(runs),
                                                         [textgrid] * len(runs)),
                                            n_workers, RUNS_PER_TASK, progress)}  # fmt: skip
    kept = [run for run in runs if "file" in done[run.utt.id]]
    skipped = [{"id": r["id"], "reason": r["skipped"]} for r in done.values() if "skipped" in r]
    if not kept:
        why = "; ".join(f"{k['id']}: {k['reason']}" for k in skipped[:5])
        raise UsageError(f"sources: no trial could be written ({why})")
    _write_tables(root, kept, sessions)
    write_json(root / "dataset_description.json", {
        "Name": "EMA recordings: " + ", ".join(sorted({Path(n).name for n in names}))[:200],
        "BIDSVersion": BIDS_VERSION,
        "DatasetType": "raw",
        "GeneratedBy": [{"Name": "emacap", "Version": tool_name().split()[-1],
                         "Description": "emacap export --format bids"}],
    })  # fmt: skip
    write_text_atomic(root / ".bidsignore", BIDSIGNORE)
    write_text_atomic(root / "README", _README)
    subjects = {r.name.subject for r in kept}
    return BidsReport(str(root), len(subjects), len({(r.name.subject, r.name.session) for r in kept}),
                      len(kept), skipped)  # fmt: skip


def _write_tables(root: Path, runs: Sequence[_Run], sessions: Sequence[_Session]) -> None:
    """participants.tsv, each subject's sessions.tsv, each session's scans.tsv."""
    by_sub: dict[str, dict[str | None, list[_Run]]] = {}
    for r in runs:
        by_sub.setdefault(r.name.subject, {}).setdefault(r.name.session, []).append(r)
    _tsv(root / "participants.tsv", ("participant_id",), [(f"sub-{s}",) for s in sorted(by_sub)])
    created = {s.folder: s.created for s in sessions}
    for sub, by_ses in by_sub.items():
        ses_rows = []
        for ses, rs in sorted(by_ses.items(), key=lambda kv: str(kv[0])):
            folder = root / f"sub-{sub}" / f"ses-{ses}"
            _tsv(folder / f"sub-{sub}_ses-{ses}_scans.tsv", ("filename", "acq_time"),
                 [(r.name.motion_tsv.relative_to(f"sub-{sub}", f"ses-{ses}").as_posix(), r.acq_time)
                  for r in sorted(rs, key=lambda r: r.name.stem)])  # fmt: skip
            path = Path(rs[0].utt.path).resolve()
            when = next((c for f, c in created.items() if path.is_relative_to(f)), "")
            ses_rows.append((f"ses-{ses}", _acq_time(when)))
        _tsv(root / f"sub-{sub}" / f"sub-{sub}_sessions.tsv", ("session_id", "acq_time"), ses_rows)


_README = """\
EMA (electromagnetic articulography) recordings, exported by emacap as BIDS motion
data: one tracking system (tracksys-EMA) per run, one run per trial. Positions are
in mm in the frame each channels.tsv names (reference_frame), the two angles of each
sensor in degrees (the articulograph's phi and theta), rms in device units. Each
*_events.tsv holds its run's prompt, words and phones (trial_type prompt, word,
phone; onset in seconds from the run's first sample).

Beside each *_motion.tsv, listed in .bidsignore because BIDS has no name for them:
*_audio.wav (the trial's audio; channel 1 speech, channel 2 the device's sync pulse
when recorded) and *_emacap.json (the sensor layout with roles, the coordinate frame,
provenance, prompt and labels, sync and calibration records). emacap reads the
dataset back (emacap.formats.bids_dataset.read_bids).
"""
