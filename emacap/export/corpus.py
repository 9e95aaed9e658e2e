"""Write a training corpus: :func:`export_corpus` (layout: ``docs/corpus-format.md``).

Each utterance is exported by :func:`export_utterance`, a plain function of an
:class:`~emacap.export.sources.Utterance` and the :class:`ExportSettings`, run
in a process pool (fixed chunks, results in id order) or on a Dask cluster
(:mod:`emacap.export.distributed`; results put in id order), so a worker holds
one utterance at a time. The main process then assigns the splits, gathers the
train statistics and writes the manifest, the lists, ``stats.json`` and, last,
``corpus.json``. Nothing written depends on the time, the machine or the pool:
running the same export again gives the same bytes.
"""

from __future__ import annotations

import functools
import json
import os
import re
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..errors import EmaError, UsageError
from ..formats.sidecar import read_json, to_jsonable, write_json
from ..recording_info import CoordinateFrame
from ..sensors import ChannelRole, SensorLayout
from ..sync.resample import METHODS
from .files import save_npy, save_wav
from .moments import Moments
from .pool import ordered_map
from .sources import Utterance, list_utterances
from .split import GROUP_BY, assign_splits
from .timing import samples_per_frame

__all__ = [
    "FORMAT_VERSION",
    "MEDINA2022_LANDMARKS",
    "EMA_SHAPES",
    "ExportSettings",
    "ExportReport",
    "ExportFrameWarning",
    "Moments",
    "export_corpus",
    "export_utterance",
]

FORMAT_VERSION = 1
#: The landmarks of Medina et al. (2022), in their order.
MEDINA2022_LANDMARKS: tuple[str, ...] = ("TD", "TB", "BR", "BL", "TT", "UL", "LC", "LL", "LI", "LJ")
#: ``3d``: ``(n_frames, L, 3)``; ``flat``: ``(n_frames, 3 L)``, landmark-major.
EMA_SHAPES: tuple[str, ...] = ("3d", "flat")
#: Utterances per task handed to a worker: fixed, so the work never depends on the pool.
CHUNK = 8
#: What happens to frames where a landmark is NaN (lost): ``keep`` (counted in the
#: manifest, noted), ``skip`` the utterance, ``interpolate`` linearly in time.
NAN_POLICIES: tuple[str, ...] = ("keep", "skip", "interpolate")
#: The highest corpus audio rate, Hz (the highest rate audio interfaces record at).
MAX_AUDIO_RATE_HZ = 192000.0
#: The most worker processes an export starts.
MAX_WORKERS = 512
#: Seeds of the split are 0 … 2**32 - 1.
MAX_SEED = 2**32 - 1

FRAME_DESCRIPTIONS = {
    CoordinateFrame.DEVICE: "the articulograph's own axes; head motion not removed",
    CoordinateFrame.HEAD: "head frame: the device axes at the reference sensors' pose at rest "
    "(head motion removed)",
    CoordinateFrame.OCCLUSAL: "occlusal frame: origin at the upper incisor, x anterior along "
    "the occlusal plane's midline, z up (biteplate calibration)",
    CoordinateFrame.NORMPOS: "Carstens NormPos: x forward, y left, z up, from the reference sensors",
}


class ExportFrameWarning(UserWarning):
    """Sources exported in a frame other than the one asked for (device-frame data
    exported without head correction)."""


@dataclass(frozen=True)
class ExportSettings:
    """How a corpus is made (stored in ``corpus.json``); defaults follow Medina et al. 2022.

    Attributes
    ----------
    audio_rate_hz : float
        Corpus audio rate, Hz (16000).
    frame_rate_hz : float
        Frames per second (50: 20 ms frames); must divide ``audio_rate_hz``.
    landmarks : tuple of str, optional
        Sensor names (or aliases) exported, in this order, found by name in each
        trial. Default: Medina et al.'s ten where the sources' layout has them
        all, else its articulators (:meth:`for_layout`).
    ema_resample : str
        ``nearest`` (the paper), ``linear`` or ``polyphase``.
    train_fraction : float
        Share of utterances in the train split (0.8).
    seed : int
        Seed of the split.
    group_by : str
        ``text``, ``trial`` or ``subject`` (:mod:`emacap.export.split`).
    head_correct : bool
        Head-correct device-frame sources (the session's calibration, else a
        reference pose from its first trial with its references tracked; a single
        file: its own references),
        with the calibration's default filters. ``False`` exports positions as they are.
    ema_shape : str
        ``3d`` or ``flat`` (:data:`EMA_SHAPES`).
    audio_subtype : str
        libsndfile subtype of the wav files (``PCM_16``).
    statuses : tuple of str
        Trial statuses taken from sessions.
    max_mismatch_s : float
        EMA and audio durations differing by more than this skip the trial, s.
    textgrid : bool
        Also write ``textgrid/<id>.TextGrid``: the prompt and, where the source
        has them, words and phones, on the corpus audio's time axis.
    nan : str
        Frames where a landmark is NaN (a sensor lost): ``keep`` them (the
        default; counted in the manifest's ``qa.nan_frames`` and ``corpus.json``,
        and noted), ``skip`` the utterance (with the count as its reason) or
        ``interpolate`` them linearly in time (held at the nearest tracked value
        before the first and after the last; counted in ``qa.interpolated_frames``).
        A landmark lost in every frame skips the utterance under ``interpolate``.

    Bounds: ``0 < audio_rate_hz <= 192000`` (:data:`MAX_AUDIO_RATE_HZ`),
    ``frame_rate_hz`` at most each source's EMA rate (checked per source),
    ``0 < train_fraction <= 1``, ``0 <= seed <= 2**32 - 1``, ``statuses`` among
    the session's trial statuses.
    """

    audio_rate_hz: float = 16000.0
    frame_rate_hz: float = 50.0
    landmarks: tuple[str, ...] | None = None
    ema_resample: str = "nearest"
    train_fraction: float = 0.8
    seed: int = 0
    group_by: str = "text"
    head_correct: bool = True
    ema_shape: str = "3d"
    audio_subtype: str = "PCM_16"
    statuses: tuple[str, ...] = ("ok",)
    max_mismatch_s: float = 1.0
    textgrid: bool = False
    nan: str = "keep"

    def __post_init__(self) -> None:
        if self.landmarks is not None:
            object.__setattr__(self, "landmarks", tuple(self.landmarks))
        object.__setattr__(self, "statuses", tuple(self.statuses))
        if not 0 < self.audio_rate_hz <= MAX_AUDIO_RATE_HZ:
            raise UsageError(f"audio_rate_hz: {self.audio_rate_hz:g} Hz is not within "
                             f"0 < rate <= {MAX_AUDIO_RATE_HZ:g} Hz")  # fmt: skip
        if not self.frame_rate_hz > 0:
            raise UsageError(f"frame_rate_hz: {self.frame_rate_hz:g} frames/s must be > 0")
        samples_per_frame(self.audio_rate_hz, self.frame_rate_hz)
        if float(self.audio_rate_hz) != int(self.audio_rate_hz):
            raise UsageError(f"audio_rate_hz: {self.audio_rate_hz:g} is not a whole number of Hz")
        if self.landmarks is not None and (
            not self.landmarks or len(set(self.landmarks)) != len(self.landmarks)
        ):
            raise UsageError(f"landmarks: {list(self.landmarks)}: give distinct names")
        for name, value, choices in (("ema_resample", self.ema_resample, METHODS),
                                     ("group_by", self.group_by, GROUP_BY),
                                     ("ema_shape", self.ema_shape, EMA_SHAPES),
                                     ("nan", self.nan, NAN_POLICIES)):  # fmt: skip
            if value not in choices:
                raise UsageError(f"{name}: {value!r}: choose one of {', '.join(choices)}")
        if not 0.0 < self.train_fraction <= 1.0:
            raise UsageError(f"train_fraction: {self.train_fraction:g} is not within "
                             "0 < fraction <= 1")  # fmt: skip
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or \
                not 0 <= self.seed <= MAX_SEED:
            raise UsageError(f"seed: {self.seed!r} is not a whole number within 0..{MAX_SEED}")
        check_statuses(self.statuses)
        if not self.max_mismatch_s >= 0:
            raise UsageError(f"max_mismatch_s: {self.max_mismatch_s:g} must be >= 0")

    @property
    def samples_per_frame(self) -> int:
        return samples_per_frame(self.audio_rate_hz, self.frame_rate_hz)

    def check_ema_rate(self, rate_hz: float, source: str) -> None:
        """Refuse a frame rate above the EMA rate ``rate_hz`` of ``source`` (frames
        would repeat samples: no information, only size)."""
        if self.frame_rate_hz > rate_hz * (1 + 1e-9):
            raise UsageError(f"frame_rate_hz: {self.frame_rate_hz:g} frames/s is above the "
                             f"{rate_hz:g} Hz EMA rate of {source}; at most {rate_hz:g}")  # fmt: skip

    @property
    def landmark_names(self) -> tuple[str, ...]:
        """The landmarks: as given, else Medina et al.'s."""
        return MEDINA2022_LANDMARKS if self.landmarks is None else self.landmarks

    def for_layout(self, layout: SensorLayout, source: str) -> tuple[ExportSettings, str | None]:
        """These settings with the landmarks fixed for sources of ``layout``, and a
        note when they are not Medina et al.'s.

        Given landmarks stay. Without, Medina et al.'s ten where ``layout`` has them
        all (by name or alias), else the layout's articulators in channel order (a
        lab's own set of sensors: the unused channels are no landmarks).
        """
        if self.landmarks is not None:
            return self, None
        found = {n: layout.find(n) for n in MEDINA2022_LANDMARKS}
        missing = [n for n, i in found.items()
                   if i is None or layout.channels[i].role is ChannelRole.UNUSED]  # fmt: skip
        if not missing:
            return replace(self, landmarks=MEDINA2022_LANDMARKS), None
        own = tuple(layout.names[i] for i in layout.articulators)
        if not own:
            raise UsageError(f"landmarks: the layout of {source} has no articulator sensors")
        note = (f"landmarks: the layout of {source} lacks {', '.join(missing)} of the "
                f"medina2022 landmarks; its articulators {', '.join(own)} are exported "
                "(landmarks chooses others)")  # fmt: skip
        return replace(self, landmarks=own), note

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["landmarks"] = list(self.landmark_names)
        d["statuses"] = list(self.statuses)
        return d


def check_statuses(statuses: Sequence[str]) -> None:
    """Refuse trial statuses a session does not know (``statuses`` names them)."""
    from ..acquisition.session import STATUSES

    bad = [st for st in statuses if st not in STATUSES]
    if not statuses or bad:
        raise UsageError(f"statuses: {', '.join(map(repr, bad)) or 'none given'}: choose "
                         f"among {', '.join(STATUSES)}")  # fmt: skip


def check_workers(workers: int | None) -> None:
    """Refuse a worker count outside ``1 … MAX_WORKERS`` (``workers`` names it)."""
    if workers is not None and not 1 <= workers <= MAX_WORKERS:
        raise UsageError(f"workers: {workers} is not within 1..{MAX_WORKERS}")


@dataclass
class ExportReport:
    """What an export did: counts, skipped utterances with their reasons, notes."""

    out: str
    exported: int
    train: int
    test: int
    frames: int
    skipped: list[dict[str, str]] = field(default_factory=list)
    notes: list[dict[str, str]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# --- one utterance -------------------------------------------------------------------


def _speaking_rate(stem: str) -> str | None:
    """Haskins file names end in the speaking rate: ``_N`` normal, ``_F`` fast."""
    m = re.search(r"_([NF])$", stem)
    return {"N": "normal", "F": "fast"}[m.group(1)] if m else None


def _landmark_indices(layout: Any, landmarks: Sequence[str], path: str) -> list[int]:
    """The landmarks' channels in this trial's layout, by name (or alias), never by
    position. A landmark the layout lacks is a usage error; one that is silent in
    this trial (``unused``) skips the trial."""
    from ..errors import FormatError
    from ..sensors import ChannelRole

    found = {n: layout.find(n) for n in landmarks}
    missing = [n for n, i in found.items() if i is None]
    if missing:
        raise UsageError(
            f"landmarks: {', '.join(missing)} not in the layout {layout.name!r} of {path}; "
            f"it has {', '.join(layout.names)}"
        )
    idx = [int(i) for i in found.values() if i is not None]
    silent = [f"{n} (Ch{i + 1})" for n, i in zip(landmarks, idx, strict=True)
              if layout.channels[i].role is ChannelRole.UNUSED]  # fmt: skip
    if silent:
        raise FormatError(f"landmark {', '.join(silent)} is unused in this trial (no signal)",
                          path)  # fmt: skip
    return idx


def export_utterance(utt: Utterance, settings: ExportSettings, out: str) -> dict[str, Any]:
    """Export one utterance into ``out/audio`` and ``out/ema``.

    Returns
    -------
    dict
        ``{"id", "entry", "moments", "frame", "notes"}`` for the manifest, or
        ``{"id", "skipped": reason}`` when the trial cannot be exported (unreadable,
        no audio, durations differing by more than ``max_mismatch_s``).

    Raises
    ------
    UsageError
        A landmark is not in the layout, or a head-corrected source is to be
        corrected again (``head_correct=True``).
    """
    try:
        return _export_utterance(utt, settings, Path(out))
    except UsageError:
        raise
    except EmaError as e:
        return {"id": utt.id, "skipped": f"{type(e).__name__}: {e}"}


def _read_first(utt: Utterance) -> Any:
    """A source as it is read for its layout and rate (its frames memory-mapped, its
    audio not read): a ``Recording``."""
    from ..formats import read_recording
    from ..formats.trial import read_trial

    if Path(utt.path).suffix.lower() == ".pos":
        return read_trial(utt.path, layout=utt.layout, load_audio=False)
    return read_recording(utt.path, layout=utt.layout)


def _export_utterance(utt: Utterance, s: ExportSettings, out: Path) -> dict[str, Any]:
    from ..calibration.session import calibrate_session
    from ..clock_model import ClockModel
    from ..formats import read_recording
    from ..formats.pos import device_header
    from ..sync.device import device_sync, recording_is_device_recorded, skip_reason
    from ..sync.resample import resample_audio
    from ..sync.result import SyncResult
    from .timing import ema_on_frames, plan_frames

    if Path(utt.path).suffix.lower() == ".pos":
        from ..formats.trial import read_trial

        rec = read_trial(utt.path, layout=utt.layout, load_audio=False)
        source_audio, audio_rate = _read_speech_source(rec.metadata.get("audio_path"), utt.path)
    else:
        rec = read_recording(utt.path, layout=utt.layout)
        source_audio, audio_rate = rec.audio, rec.audio_rate_hz
    if source_audio is None or not audio_rate or len(source_audio) == 0:
        return {"id": utt.id, "skipped": f"{utt.path}: no audio"}
    if len(rec.frames) < 2:
        return {"id": utt.id, "skipped": f"{utt.path}: fewer than 2 EMA samples"}
    s.check_ema_rate(rec.rate_hz, utt.path)
    sync = SyncResult.from_recording(rec)
    if sync is None and recording_is_device_recorded(rec, source_audio.shape[1]):
        # the AG501's own audio: the device-locked map, unless the .wav is not its own
        first, last = int(rec.frames.seq[0]), int(rec.frames.seq[-1])
        sync = device_sync(last - first + 1, rec.rate_hz, audio_rate, len(source_audio),
                           seq_start=first)  # fmt: skip
        if skip_reason(sync):
            return {"id": utt.id, "skipped": f"{utt.path}: {skip_reason(sync)}"}
    idx = _landmark_indices(rec.layout, s.landmark_names, utt.path)
    source_frame = rec.info.frame
    if s.head_correct:
        if source_frame.head_corrected:
            raise UsageError(f"sources: {utt.path} is already in the {source_frame.value} "
                             "frame; export it with head_correct=False")
        cal = _session_calibration(utt.calibration, utt.session_dir, utt.references,
                                   utt.layout)[0]  # fmt: skip
        if cal is None:  # a single file: its own references at rest
            if len(rec.layout.references) < 3:
                raise UsageError(f"sources: {utt.path} has {len(rec.layout.references)} "
                                 "reference sensor(s), head correction needs 3; export it "
                                 "with head_correct=False")  # fmt: skip
            cal = calibrate_session(rec, rec.layout.references)
        # a corpus holds no coil angles (rotating them costs a fifth of the correction)
        # and only the landmarks: mapping and filtering the other sensors too cost
        # the export about a tenth of its time
        rec = cal.correct(rec, rotate_angles=False, channels=idx)
    notes: list[str] = []
    ema_s = len(rec.frames) / rec.rate_hz
    audio_s = len(source_audio) / audio_rate
    if abs(ema_s - audio_s) > s.max_mismatch_s:
        return {"id": utt.id, "skipped": f"EMA lasts {ema_s:.3f} s, audio {audio_s:.3f} s: "
                f"more than max_mismatch_s={s.max_mismatch_s:g} apart"}  # fmt: skip
    seq = rec.frames.seq
    if sync is not None:
        model = sync.model.with_audio_rate(audio_rate)
        sync_summary = {"assumed": False, "method": model.method, "offset_s": model.offset_s,
                        "drift_ppm": model.drift_ppm(), "segments": len(model.segments)}  # fmt: skip
        if sync.quality.trailing_samples is not None:
            sync_summary["trailing_samples"] = sync.quality.trailing_samples
    else:
        model = ClockModel.nominal(rec.rate_hz, audio_rate, seq_start=int(seq[0]))
        sync_summary = {"assumed": True, "method": "nominal", "offset_s": 0.0, "drift_ppm": 0.0,
                        "segments": 1,
                        "note": "no sync model: EMA sample 0 taken at audio time 0"}  # fmt: skip
    speech = source_audio[:, _speech_channel(source_audio.shape[1], rec.info.sync_channel)]
    if audio_rate != s.audio_rate_hz:
        speech = resample_audio(speech, audio_rate, s.audio_rate_hz)
    t0, t1 = (float(t) for t in model.time_s(np.array([seq[0], seq[-1]])))
    plan = plan_frames(len(speech), s.audio_rate_hz, s.frame_rate_hz, t0, t1)
    if plan.n_frames <= 0:
        return {"id": utt.id, "skipped": "no frame lies within both the EMA and the audio"}
    if plan.first_frame:
        notes.append(f"EMA starts {t0:.3f} s into the audio: the first {plan.first_frame} "
                     "frame(s) of audio cut")
    cut_s = (len(speech) - plan.audio_slice.stop) / s.audio_rate_hz
    if abs(ema_s - audio_s) >= 1.0 / s.frame_rate_hz:
        notes.append(f"EMA {ema_s:.3f} s, audio {audio_s:.3f} s: trimmed to {plan.n_frames} "
                     f"frames ({cut_s:.3f} s of audio cut at the end)")
    ema = ema_on_frames(rec.frames.positions[:, idx], seq, model, plan, s.frame_rate_hz,
                        s.ema_resample)  # fmt: skip
    ema, interpolated, nan_reason = _apply_nan_policy(ema, s, notes)
    if nan_reason is not None:
        return {"id": utt.id, "skipped": f"{utt.path}: {nan_reason}"}
    audio = speech[plan.audio_slice]
    clipped = _clipped_samples(audio, s.audio_subtype, notes)
    save_wav(out / "audio" / f"{utt.id}.wav", audio, s.audio_rate_hz, s.audio_subtype)
    save_npy(out / "ema" / f"{utt.id}.npy",
              ema.reshape(len(ema), -1) if s.ema_shape == "flat" else ema)  # fmt: skip
    cal_record = rec.info.calibration or {}
    text = utt.text if utt.text is not None else rec.info.text
    if s.textgrid:
        from ..formats.textgrid import write_textgrid

        # labels count from the first EMA sample (audio time t0); the corpus audio
        # from its first frame
        write_textgrid(out / "textgrid" / f"{utt.id}.TextGrid", rec.info.replace(text=text or ""),
                       plan.n_frames / s.frame_rate_hz,
                       offset_s=t0 - plan.first_frame / s.frame_rate_hz)  # fmt: skip
    entry = {
        "id": utt.id,
        "subject": utt.subject,
        "session": utt.session,
        "trial": utt.trial,
        "text": text or None,
        "rate": _speaking_rate(utt.trial),
        "duration_s": plan.n_frames / s.frame_rate_hz,
        "n_frames": plan.n_frames,
        "n_audio": len(audio),
        "split": None,
        "source": utt.path,
        "source_header": device_header(rec.info) or None,
        "audio_start_s": plan.first_frame / s.frame_rate_hz,
        "sync": sync_summary,
        "qa": {
            "nan_frames": int(np.isnan(ema).any(axis=(1, 2)).sum()),
            "interpolated_frames": interpolated,
            "clipped_samples": clipped,
            "corrected_fraction": cal_record.get("corrected_fraction"),
            "head_invalid_cause": cal_record.get("head_invalid_cause"),
        },
        "notes": notes,
    }
    return {"id": utt.id, "entry": entry, "moments": Moments.of(ema), "frame": rec.info.frame.value}


def _apply_nan_policy(ema: np.ndarray, s: ExportSettings,
                      notes: list[str]) -> tuple[np.ndarray, int, str | None]:  # fmt: skip
    """``ema`` ``(n_frames, L, 3)`` after ``s.nan``, the frames interpolated, and the
    reason to skip the utterance (or None); a note for NaN frames kept or filled."""
    lost = np.isnan(ema).any(axis=2)  # (n_frames, L)
    bad = lost.any(axis=1)
    n_bad = int(bad.sum())
    if not n_bad:
        return ema, 0, None
    names = [n for n, hit in zip(s.landmark_names, lost.any(axis=0), strict=True) if hit]
    what = (f"{n_bad} of {len(ema)} frames hold NaN (landmark(s) {', '.join(names)} "
            "not tracked)")  # fmt: skip
    if s.nan == "skip":
        return ema, 0, f"{what}; nan=skip"
    if s.nan == "keep":
        notes.append(f"{what}: kept as NaN (nan=keep)")
        return ema, 0, None
    never = [n for n, hit in zip(s.landmark_names, lost.all(axis=0), strict=True) if hit]
    if never:
        return ema, 0, f"{what}; {', '.join(never)} never tracked: nothing to interpolate"
    t = np.arange(len(ema))
    out = ema.copy()
    for li in np.flatnonzero(lost.any(axis=0)):
        ok = ~lost[:, li]
        for a in range(3):
            out[~ok, li, a] = np.interp(t[~ok], t[ok], ema[ok, li, a])
    notes.append(f"{what}: interpolated linearly (nan=interpolate)")
    return out, n_bad, None


def _clipped_samples(audio: np.ndarray, subtype: str, notes: list[str]) -> int:
    """Samples beyond full scale that an integer ``subtype`` clips (noted when any)."""
    if not subtype.upper().startswith("PCM") or not len(audio):
        return 0
    n = int(np.count_nonzero(np.abs(audio) > 1.0))
    if n:
        notes.append(f"{n} of {len(audio)} audio samples ({100 * n / len(audio):.1f} %) beyond "
                     f"full scale clipped by the {subtype} conversion (audio_subtype FLOAT "
                     "keeps them)")  # fmt: skip
    return n


@functools.lru_cache(maxsize=4)
def _session_calibration(calibration: str | None, session_dir: str | None,
                         references: tuple[str, ...], layout: str | None = None
                         ) -> tuple[Any, tuple[str, ...], str | None]:  # fmt: skip
    """The session calibration every trial of a session is corrected with, notes on
    where it came from, and the trial of ``references`` it came from (cached: a
    worker corrects many trials of one session).

    The session's calibration file; else one made from its calibration trials (the
    viewer's); else the reference pose of the first of ``references`` (the
    session's trials, in order) whose reference sensors are all present and
    tracked. ``None``: each trial is corrected with its own references, so a
    trial that cannot be names its own cause."""
    from ..acquisition.session_calibration import calibrate_from_trials
    from ..calibration.session import SessionCalibration, calibrate_session
    from ..errors import CalibrationError
    from ..formats import read_recording
    from ..formats.sidecar import read_json

    if calibration:
        return SessionCalibration.load(calibration), (), None
    notes: list[str] = []
    if session_dir:
        folder = Path(session_dir)
        try:
            cal = calibrate_from_trials(folder, read_json(folder / "session.json"))
        except EmaError as e:
            cal = None
            notes.append(f"the calibration trials give no calibration ({e}); the head frame "
                         "is taken from a speech trial")  # fmt: skip
        if cal is not None:
            return cal, tuple(notes), None
    causes = []
    for path in references:
        try:
            ref = read_recording(path, layout=layout)
            if len(ref.layout.references) < 3:
                raise CalibrationError(f"{len(ref.layout.references)} reference sensor(s), "
                                       "head correction needs 3")  # fmt: skip
            cal = calibrate_session(ref, ref.layout.references)
        except EmaError as e:
            causes.append(f"{Path(path).name}: {e}")
            continue
        if causes:
            notes.append(f"head frame from {Path(path).name}, the first trial with its "
                         f"references tracked (not {'; '.join(causes)})")  # fmt: skip
        return cal, tuple(notes), path
    if references:
        notes.append("no trial has its references tracked: each trial is corrected with "
                     f"its own ({'; '.join(causes)})")  # fmt: skip
    return None, tuple(notes), None


def _read_speech_source(wav: str | None, pos: str) -> tuple[np.ndarray | None, float | None]:
    """A trial's ``.wav`` as :func:`~emacap.formats.wav.read_wav` gives it, ``(n, channels)``
    float32 full scale ±1, but 16-bit files read as integers and scaled here: libsndfile's
    conversion of every channel to float costs 1.3 ms per 4.7 s stereo trial, against
    0.3 ms, and ``x / 32768`` is exact, so the samples are the same. An unreadable file
    is a warning, as :func:`~emacap.formats.trial.read_trial` has it."""
    import soundfile as sf

    if wav is None:
        return None, None
    try:
        with sf.SoundFile(wav) as f:
            if f.subtype == "PCM_16":
                samples = f.read(dtype="int16", always_2d=True).astype(np.float32)
                samples *= np.float32(1.0 / 32768.0)
            else:
                samples = f.read(dtype="float32", always_2d=True)
            return samples, float(f.samplerate)
    except (sf.LibsndfileError, RuntimeError, OSError) as e:
        warnings.warn(f"{wav}: cannot read audio: {e}; reading {Path(pos).name} without audio",
                      stacklevel=3)  # fmt: skip
        return None, None


def _speech_channel(n_channels: int, sync_channel: int | None) -> int:
    """The first audio channel that is not the sync pulse's."""
    for c in range(n_channels):
        if c != sync_channel:
            return c
    return 0


# --- the corpus ----------------------------------------------------------------------

Wrap = Callable[[Iterable[dict[str, Any]], int], Iterable[dict[str, Any]]]


def _run(utts: Sequence[Utterance], settings: ExportSettings, out: Path, force: bool,
         workers: int, wrap: Wrap | None, scheduler: object | None) -> list[dict[str, Any]]:  # fmt: skip
    """Every utterance's result, in the order of ``utts`` (id order); ``out`` (the
    staging folder) is prepared once the workers are there (a cluster reached)."""
    if scheduler is not None:
        from .distributed import run_on_cluster

        order = {u.id: i for i, u in enumerate(utts)}
        finished = run_on_cluster(utts, settings, out, scheduler, CHUNK)
        _prepare_out(out, settings)
        return sorted(wrap(finished, len(utts)) if wrap else finished, key=lambda r: order[r["id"]])
    _prepare_out(out, settings)
    args = (utts, [settings] * len(utts), [str(out)] * len(utts))
    return ordered_map(export_utterance, args, workers, CHUNK, wrap)


def _prepare_out(out: Path, s: ExportSettings) -> None:
    for sub in ("audio", "ema", *(("textgrid",) if s.textgrid else ())):
        (out / sub).mkdir(parents=True, exist_ok=True)


def _identity(sources: Sequence[str], settings: ExportSettings) -> dict[str, Any]:
    return {"sources": list(sources), "settings": settings.to_dict()}


def _check_out(out: Path, identity: dict[str, Any], force: bool) -> None:
    """Refuse an ``out`` that holds anything but an emacap corpus (even with ``force``),
    and another corpus than this one unless ``force``."""
    from .staging import holds_files

    if out.exists() and not out.is_dir():
        raise UsageError(f"out: {out} is a file, not a corpus folder")
    if not holds_files(out):
        return  # (empty audio/ and ema/ are what an old failed export left)
    meta = out / "corpus.json"
    try:
        old = read_json(meta) if meta.is_file() else None
    except EmaError:
        old = None
    if not isinstance(old, dict) or old.get("format") != "emacap-corpus":
        what = "an unreadable or foreign" if meta.is_file() else "no"
        raise UsageError(f"out: {out} is not empty and holds {what} corpus.json: not an "
                         "emacap corpus, so it is never replaced, not even with force=True; "
                         "choose a new or empty folder")  # fmt: skip
    old_id = {k: old.get(k) for k in identity}
    if old_id != identity and not force:
        differ = [k for k in identity if old_id.get(k) != identity[k]]
        raise UsageError(f"out: {out} holds a different corpus ({' and '.join(differ)} "
                         "differ); force=True replaces it")


def export_corpus(
    sources: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    settings: ExportSettings | None = None,
    *,
    force: bool = False,
    workers: int | None = None,
    progress: Wrap | None = None,
    scheduler: object | None = None,
    layout: str | None = None,
) -> ExportReport:
    """Export ``sources`` as a training corpus in ``out``.

    Parameters
    ----------
    sources : sequence of path
        Session folders, ``.pos`` trials, mview ``.mat`` files
        (:func:`~emacap.export.sources.list_utterances`).
    out : path
        The corpus folder: new, empty, or an emacap corpus. The corpus is written
        into a temporary folder beside it and swapped in only once complete
        (:mod:`emacap.export.staging`): a failed export leaves ``out`` as it was,
        and a re-export holds only its own utterances. A folder that is not an
        emacap corpus is never replaced.
    settings : ExportSettings, optional
    force : bool
        Replace a corpus made from other sources or settings.
    workers : int, optional
        Processes, 1 … :data:`MAX_WORKERS` (default: the CPU count); 1 runs in
        this process.
    progress : callable, optional
        ``progress(results, total)`` wraps the iterator of finished utterances
        (a progress bar); on a cluster they come in the order they finish.
    scheduler : str or dask.distributed.Client, optional
        Run :func:`export_utterance` on this Dask cluster instead of a local pool:
        the scheduler's address (``tcp://host:8786``) or a connected client.
        Workers read the sources and write into ``out`` themselves, so both must
        be on a file system all of them see under the same paths. Needs the
        ``dask`` extra. The corpus is the same bytes as the local pool's.
    layout : str, optional
        A sensor layout (built-in name or file) to read every source with.

    Returns
    -------
    ExportReport

    Raises
    ------
    UsageError
        ``out`` is not an emacap corpus, or holds a different one (without
        ``force``), ``workers`` or the frame rate is out of bounds, a landmark is unknown, the sources mix
        coordinate frames, or no utterance could be exported; Dask is not
        installed or the ``scheduler`` cannot be reached.
    SessionError
        A session holds no trial with a wanted status.
    """
    from .staging import staged, swap_in

    s = settings or ExportSettings()
    out = Path(out)
    check_workers(workers)
    names = [os.fspath(p) for p in sources]
    if not names:
        raise UsageError("sources: nothing to export")
    utts = list_utterances(names, s.statuses, layout)
    first_notes: list[dict[str, str]] = []
    first, where = _first_readable(utts)
    if first is not None:
        s.check_ema_rate(first.rate_hz, where)
        if s.landmarks is None:
            s, landmark_note = s.for_layout(first.layout, where)
            if landmark_note is not None:
                first_notes.append({"id": "*", "note": landmark_note})
    identity = _identity(names, s)
    _check_out(out, identity, force)
    if s.head_correct:
        utts = _resolve_references(utts, first_notes)
    n_workers = workers if workers is not None else (os.cpu_count() or 1)
    with staged(out) as work:
        built = work / "corpus"
        report = _write_corpus(utts, s, built, identity, first_notes,
                               _run(utts, s, built, force, n_workers, progress, scheduler))  # fmt: skip
        swap_in(built, out, work)
    return replace(report, out=str(out))


def _first_readable(utts: Sequence[Utterance]) -> tuple[Any, str]:
    """The first source that can be read, and its path (an unreadable one is skipped
    by its own export, with its reason; it decides nothing for the others)."""
    for u in utts:
        try:
            return _read_first(u), u.path
        except UsageError:
            raise
        except EmaError:
            continue
    return None, ""


def _resolve_references(utts: Sequence[Utterance], notes: list[dict[str, str]]) -> list[Utterance]:
    """``utts`` with each session's candidate trials cut to the one that gives its head
    frame (decided once, here: a worker gets one path, not the session's list), and a
    note where that is worth one (its first trial, or its calibration trials, could
    not give it)."""
    chosen: dict[tuple[Any, ...], tuple[str, ...]] = {}
    out = []
    for u in utts:
        key = (u.calibration, u.session_dir, u.references, u.layout)
        if u.calibration or not u.references:
            out.append(u)
            continue
        if key not in chosen:
            _, said, path = _session_calibration(*key)
            notes += [{"id": u.session, "note": n} for n in said]
            chosen[key] = (path,) if path is not None else ()
        out.append(replace(u, references=chosen[key]))
    return out


def _write_corpus(utts: Sequence[Utterance], s: ExportSettings, out: Path,
                  identity: dict[str, Any], first_notes: list[dict[str, str]],
                  done: list[dict[str, Any]]) -> ExportReport:  # fmt: skip
    """The corpus's own files in ``out`` (the staging folder) from the utterances' results."""
    kept = [r for r in done if "entry" in r]
    skipped = [{"id": r["id"], "reason": r["skipped"]} for r in done if "skipped" in r]
    if not kept:
        why = "; ".join(f"{k['id']}: {k['reason']}" for k in skipped[:5])
        raise UsageError(f"sources: no utterance could be exported ({why})")
    frames = sorted({r["frame"] for r in kept})
    if len(frames) > 1:
        counts = {f: sum(r["frame"] == f for r in kept) for f in frames}
        raise UsageError("sources: they are in different coordinate frames ("
                         + ", ".join(f"{f}: {n}" for f, n in counts.items())
                         + "); export them separately")  # fmt: skip
    frame = CoordinateFrame(frames[0])
    if not s.head_correct and frame is CoordinateFrame.DEVICE:
        warnings.warn(ExportFrameWarning(
            f"{len(kept)} utterance(s) are in the device frame: exported without head "
            "correction, so head motion stays in the positions"), stacklevel=2)  # fmt: skip
    split = assign_splits([r["entry"] for r in kept], s.train_fraction, s.seed, s.group_by)
    entries = []
    train = Moments.empty(kept[0]["moments"].n.shape)
    for r in kept:
        e = dict(r["entry"], split=split[r["id"]])
        entries.append(e)
        if e["split"] == "train":
            train = train.merge(r["moments"])
    _write_text(out / "manifest.jsonl",
                "".join(_json_line(e) for e in entries))
    for name in ("train", "test"):
        _write_text(out / f"{name}.lst", "".join(e["id"] + "\n" for e in entries
                                                 if e["split"] == name))  # fmt: skip
    n_train = sum(e["split"] == "train" for e in entries)
    write_json(out / "stats.json", {
        "split": "train", "units": "mm", "landmarks": list(s.landmark_names), "axes": ["x", "y", "z"],
        "utterances": n_train,
        "frames": sum(e["n_frames"] for e in entries if e["split"] == "train"),
        "count": train.n, "mean": train.mean, "std": train.std,
        "note": "per landmark coordinate over the finite values of the train split; std with ddof=0",
    })  # fmt: skip
    notes = first_notes + [{"id": e["id"], "note": n} for e in entries for n in e["notes"]]
    report = ExportReport(str(out), len(entries), n_train, len(entries) - n_train,
                          sum(e["n_frames"] for e in entries), skipped, notes)  # fmt: skip
    write_json(out / "corpus.json", _corpus_record(identity, s, frame, entries, report))
    return report


def _corpus_record(identity: dict[str, Any], s: ExportSettings, frame: CoordinateFrame,
                   entries: list[dict[str, Any]], report: ExportReport) -> dict[str, Any]:  # fmt: skip
    L = len(s.landmark_names)
    return {
        "format": "emacap-corpus",
        "version": FORMAT_VERSION,
        "generator": f"emacap {__version__}",
        **identity,
        "landmarks": list(s.landmark_names),
        "units": "mm",
        "frame": {"name": frame.value, "description": FRAME_DESCRIPTIONS[frame]},
        "audio": {"rate_hz": s.audio_rate_hz, "channels": 1, "subtype": s.audio_subtype},
        "ema": {"dtype": "float32", "shape": ["n_frames", L, 3] if s.ema_shape == "3d"
                else ["n_frames", 3 * L], "axes": ["x", "y", "z"],
                "order": "landmark-major: landmark l, axis a at [l, a] (flat: [3 l + a])"},
        "frame_rate_hz": s.frame_rate_hz,
        "samples_per_frame": s.samples_per_frame,
        "timing": "frame k starts at audio time k / frame_rate_hz and covers samples_per_frame "
        "samples; EMA is taken at its start time through the sync model",
        "counts": {"utterances": report.exported, "train": report.train, "test": report.test,
                   "frames": report.frames, "skipped": len(report.skipped),
                   "sync_assumed": sum(e["sync"]["assumed"] for e in entries),
                   "nan_frames": sum(e["qa"]["nan_frames"] for e in entries),
                   "interpolated_frames": sum(e["qa"]["interpolated_frames"] for e in entries),
                   "clipped_samples": sum(e["qa"]["clipped_samples"] for e in entries)},
        "skipped": report.skipped,
    }  # fmt: skip


def _json_line(obj: Any) -> str:
    """One strict-JSON line (the values :func:`~emacap.formats.sidecar.dumps_json` writes)."""
    return json.dumps(to_jsonable(obj), ensure_ascii=False, allow_nan=False) + "\n"


def _write_text(path: Path, text: str) -> None:
    from ..atomic import atomic_output

    with atomic_output(path) as f:
        f.write(text.encode("utf-8"))
