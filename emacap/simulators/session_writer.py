"""A simulated session, written as ``emacap record`` writes one: :func:`write_session`.

The session is an :class:`emacap.acquisition.session.Session`
(``docs/session-format.md``): ``session.json``, ``journal.jsonl``, per trial
``trials/NNNN.h5`` with its ``.pos``/``.wav`` copies, and beside them
``NNNN.truth.npz``, the ground truth (:class:`~emacap.simulators.GroundTruth`; a
recorded session has none, so it is not in the manifest). With
``config.biteplate`` the speech trials are followed by the session's calibration
trials in ``calibration/``, each doing its task (:mod:`emacap.simulators.tasks`):
a biteplate trial (the bite plate's three sensors held on the occlusal plane), a
palate trace (the tongue tip from the alveolar ridge to the velum) and a rest
trial; the session's calibration is then the occlusal frame of that biteplate
trial (:func:`emacap.acquisition.session_calibration.calibrate_from_trials`).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .. import __version__
from ..errors import UsageError

__all__ = ["PROMPTS", "CALIBRATION_KINDS", "CALIBRATION_SECONDS", "write_session",
           "session_seconds"]

#: The prompts simulated trials are given, in turn (the simulator's speech is no
#: particular sentence; a prompt makes the trial look like a recorded one to export).
PROMPTS = (
    "The quick brown fox jumps over the lazy dog.",
    "She sells sea shells by the sea shore.",
    "Peter Piper picked a peck of pickled peppers.",
    "A big black bug bit a big black bear.",
    "Thin sticks, thick bricks.",
    "Red lorry, yellow lorry.",
)
#: The calibration trials a biteplate session gets, in order (trial kinds and tasks).
CALIBRATION_KINDS = ("biteplate", "palate", "rest")
#: Seconds of each calibration trial: a palate trace's pass front to back and its
#: return (4.6 s) fit, and a biteplate's reference pose has over 1000 frames.
CALIBRATION_SECONDS = 6.0

#: What makes a folder a session already: a manifest, a journal, the old flat
#: layout's ``layout.toml``, trial files flat or in the session's subfolders.
_SESSION_FILES = ("session.json", "journal.jsonl", "layout.toml")
_TRIAL_SUFFIXES = (".h5", ".pos", ".wav", ".truth.npz")
_TRIAL_FOLDERS = ("trials", "calibration")


def session_seconds(config: Any, trials: int, seconds: float) -> float:
    """Seconds :func:`write_session` simulates (the speech and the calibration trials)."""
    return trials * seconds + (len(CALIBRATION_KINDS) * CALIBRATION_SECONDS
                               if config.biteplate else 0.0)  # fmt: skip


def write_session(
    out: Path, config: Any, trials: int, seconds: float, *, force: bool = False,
    subject: str = "sim", on_progress: Callable[[float], object] | None = None,
) -> dict[str, Any]:
    """Simulate ``trials`` trials into the session ``out``; returns its manifest.

    Trial ``i`` (0-based) uses ``config`` (a :class:`~emacap.simulators.SimConfig`)
    with seed ``config.seed + i`` and prompt ``PROMPTS[i % len(PROMPTS)]``, for
    ``seconds`` s; its frames and audio go through :meth:`Session.start_trial`
    chunk by chunk. With ``config.biteplate`` the trials after them are the
    calibration trials :data:`CALIBRATION_KINDS` (seeds going on, task = kind,
    :data:`CALIBRATION_SECONDS` each), in ``calibration/``: so ``trials/0001``…
    stay the speech trials. ``on_progress`` is called with the seconds simulated
    after each chunk (they add up to :func:`session_seconds`). A folder that
    already holds a session is refused unless ``force``; then the old session's
    files are removed first (other files stay).
    """
    from ..acquisition.lock import SessionLock
    from ..acquisition.protocol import Prompt, Protocol, TrialKind
    from ..acquisition.session import AudioSettings, Session
    from ..errors import SessionError
    from .engine import simulated_layout, trial_info

    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} is a file, not a session folder")
    found = _session_files(out)
    if found and not force:
        raise UsageError(f"--out: {out} already holds a session ({found[0]}; use --force "
                         f"to replace it)")
    calibration = tuple(TrialKind(k) for k in CALIBRATION_KINDS) if config.biteplate else ()
    protocol = Protocol(tuple(Prompt(f"{i + 1:04d}", PROMPTS[i % len(PROMPTS)])
                              for i in range(trials)), calibration=calibration,
                        source="emacap simulate")  # fmt: skip
    sim_dict = {k: v for k, v in config.to_dict().items() if k != "layout"}
    try:
        if found:
            lock = SessionLock(out)  # a session a recorder holds is not removed under it
            try:
                _remove_session(out)
            finally:
                lock.release()
        session = Session.create(
            out, subject=subject, layout=simulated_layout(config), rate_hz=config.rate_hz,
            audio=AudioSettings(config.audio_rate_hz, 2, 1, "simulator"),
            device={"url": _device_url(config), "simulator": sim_dict},
            protocol=protocol, notes=f"simulated by emacap {__version__}",
        )  # fmt: skip
    except SessionError as e:
        raise UsageError(f"--out: {e}") from None
    plan = protocol.plan()
    # the speech trials first, so that their names do not depend on --biteplate
    order = [p for p in plan if not p.kind.is_calibration] + [p for p in plan if p.kind.is_calibration]
    advance = on_progress if on_progress is not None else (lambda _s: None)
    with session:
        for i, planned in enumerate(order):
            task = planned.kind.value if planned.kind.is_calibration else config.task
            cfg = config.replace(seed=config.seed + i, task=task)
            trial = session.start_trial(planned, info=trial_info(cfg), flush_interval_s=1e-9)
            length = CALIBRATION_SECONDS if planned.kind.is_calibration else seconds
            _stream_trial(trial, cfg, length, advance)
        return session.to_dict()


def _device_url(config: Any) -> str:
    """The ``sim://`` URL of the device the session stands for."""
    return f"sim://?seed={config.seed}" + ("&biteplate=1" if config.biteplate else "")


def _session_files(out: Path) -> list[str]:
    """The names in ``out`` that belong to a session (sorted), if it exists."""
    if not out.is_dir():
        return []
    found = [p.name for p in out.iterdir()
             if p.name in _SESSION_FILES or p.name.endswith(_TRIAL_SUFFIXES)]
    for sub in _TRIAL_FOLDERS:
        if (out / sub).is_dir():
            found += [f"{sub}/{p.name}" for p in (out / sub).iterdir()
                      if p.name.endswith(_TRIAL_SUFFIXES)]
    return sorted(found)


def _remove_session(out: Path) -> None:
    """Remove what a session (recorded, simulated, or the old flat layout) wrote to ``out``.

    Only trial files (``NNNN`` + a suffix the recorder or simulator writes): a
    TextGrid someone annotated, or any other file, stays.
    """
    trial = re.compile(r"\d+(" + "|".join(re.escape(s) for s in _TRIAL_SUFFIXES) + ")")
    for name in _SESSION_FILES:
        (out / name).unlink(missing_ok=True)
    for folder in (out, *(out / sub for sub in _TRIAL_FOLDERS)):
        if folder.is_dir():
            for p in folder.iterdir():
                if trial.fullmatch(p.name):
                    p.unlink()


def _stream_trial(trial: Any, cfg: Any, seconds: float, advance: Callable[[float], object]) -> None:
    """Feed one simulated trial to ``trial`` (an ActiveTrial) chunk by chunk, then stop
    it; its ground truth goes beside its files as ``NNNN.truth.npz``."""
    from ..model import AudioBlock
    from .engine import PROGRESS_CHUNK_S, EmaSimulator

    sim = EmaSimulator(cfg)
    first_sample = 0
    for frames, audio, chunk_s in sim.trial_chunks(seconds, PROGRESS_CHUNK_S):
        trial.write_frames(frames)
        # the simulated ADC clock: its time is its sample count (as EmaSimulator.next_audio)
        trial.write_audio(AudioBlock(first_sample, audio, cfg.audio_rate_hz,
                                     adc_time=first_sample / cfg.audio_rate_hz))  # fmt: skip
        first_sample += len(audio)
        advance(chunk_s)
    record = trial.stop()
    sim.truth.save(trial.session.directory / record.folder / f"{record.name}.truth.npz")
