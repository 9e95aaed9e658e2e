"""Acquisition: the session model, crash-safe trial storage and recovery.

- :mod:`.protocol`: prompt lists (text or CSV), rates, repeats, seeded order,
  calibration trials;
- :mod:`.session`: :class:`Session` (directory, ``session.json``, lock, journal)
  and :class:`ActiveTrial`, which the live pipeline feeds blocks;
- :mod:`.storage`: the HDF5 trial file (SWMR while recording) and its finalizing;
- :mod:`.journal`, :mod:`.lock`, :mod:`.recovery`.

``docs/session-format.md`` describes what is on disk.
"""

from .protocol import PlannedTrial, Prompt, Protocol, TrialKind, load_prompts
from .recovery import Recovered, recover_session
from .session import ActiveTrial, AudioSettings, Session, TrialRecord, safe_id
from .storage import TrialData, TrialWriter, finalize_trial, read_trial_file

__all__ = [
    "ActiveTrial", "AudioSettings", "PlannedTrial", "Prompt", "Protocol", "Recovered",
    "Session", "TrialData", "TrialKind", "TrialRecord", "TrialWriter", "finalize_trial",
    "load_prompts", "read_trial_file", "recover_session", "safe_id",
]  # fmt: skip
