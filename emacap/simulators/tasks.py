"""What the simulated subject does in a trial: speak, or one of the calibration tasks.

A *task* is a source of articulatory target segments for
:class:`~emacap.simulators.motion.MotionStream`, with the interface of
:class:`~emacap.simulators.articulation.PhoneSequencer` (``next_utterance()`` →
durations (m,) s and targets (m, P.N)):

``speech``
    the phone sequencer (talk; the rest posture when ``SimConfig.speech`` is False);
``biteplate``
    the bite plate held between the teeth: jaw a little open on the plate, lips
    closed around it, tongue at rest, silent;
``palate``
    the tongue tip traced along the palate, front to back and back again, silent:
    from the alveolar ridge (head-frame x ≈ −7 mm) to the velum (x ≈ −58 mm) in
    :data:`PALATE_SWEEP_S`, aimed above the palate so that the contact clamps it to
    the surface (:func:`~emacap.simulators.articulation.sensor_geometry` keeps
    the tongue 2.5 mm below :func:`~emacap.simulators.articulation.palate_height`:
    the sensor's centre under the surface it touches); the dorsum and blade draw
    back with it, so the tongue sensors keep their front-to-back order;
``rest``
    head still, mouth closed: the rest posture, silent.

Positions are in the head frame (``docs/simulator.md``), mm.
"""

from __future__ import annotations

import numpy as np

from .articulation import REST, P, PhoneSequencer

__all__ = ["TASKS", "PALATE_SWEEP_S", "PALATE_X_MM", "task_sequencer"]

#: The tasks a simulated trial can be (the session model's trial kinds).
TASKS = ("speech", "biteplate", "palate", "rest")
#: Seconds of one front-to-back pass of the palate trace (then 1 s back to the front).
PALATE_SWEEP_S = 3.0
#: Head-frame x (mm) of the tongue tip at the alveolar ridge and at the velum.
PALATE_X_MM = (-7.0, -58.0)

_HOLD_S = 5.0  # a held posture is one segment this long, repeated
_BITE_JAW_DEG = 2.5  # the plate keeps the teeth about 3 mm apart
_PALATE_JAW_DEG = 3.0
_STEP_S = 0.02  # the sweep's targets move in steps this short (smoothed by the dynamics)
_RETURN_S = 1.0
_TURN_S = 0.3  # held at each end of a pass
_TIP_REST_X = -15.0  # TT's rest x (articulation._REST_POS)
_TIP_JAW_DX = -0.91  # TT's x shift at the palate task's jaw opening (0.8 x jaw rotation)
_TIP_AIM_Z = 28.0  # aims the tip above the palate (at most 18 mm up): the contact clamps it
_DORSUM_LEAD_MM = 20.0  # the dorsum draws back once the tip is this far behind its rest


class _Hold:
    """One posture, held: the rest posture with ``changes``, silent."""

    def __init__(self, f0_base: float, **changes: float) -> None:
        row = REST.copy()
        row[P.F0] = f0_base
        for name, value in changes.items():
            row[getattr(P, name.upper())] = value
        self.row = row

    def next_utterance(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array([_HOLD_S]), self.row[None, :]


class _PalateSweep:
    """The tongue tip along the palate: to the ridge, back to the velum, forward again."""

    def __init__(self, f0_base: float) -> None:
        base = REST.copy()
        base[P.F0] = f0_base
        base[P.JAW] = _PALATE_JAW_DEG
        back = np.linspace(0.0, 1.0, round(PALATE_SWEEP_S / _STEP_S) + 1)
        forth = np.linspace(1.0, 0.0, round(_RETURN_S / _STEP_S) + 1)[1:]
        u = np.concatenate([[0.0], back, [1.0], forth])
        durations = np.full(len(u), _STEP_S)
        durations[0] = durations[len(back) + 1] = _TURN_S
        x = PALATE_X_MM[0] + u * (PALATE_X_MM[1] - PALATE_X_MM[0])
        rows = np.repeat(base[None, :], len(u), axis=0)
        rows[:, P.TTX] = x - _TIP_REST_X - _TIP_JAW_DX
        rows[:, P.TTZ] = _TIP_AIM_Z
        rows[:, P.TDX] = np.minimum(0.0, rows[:, P.TTX] + _DORSUM_LEAD_MM)
        rows[:, P.TDZ] = -4.0
        self.durations, self.rows = durations, rows

    def next_utterance(self) -> tuple[np.ndarray, np.ndarray]:
        return self.durations.copy(), self.rows.copy()


def task_sequencer(task: str, rng: np.random.Generator, speech: bool = True,
                   f0_base: float | None = None) -> PhoneSequencer | _Hold | _PalateSweep:
    """The target source of ``task`` (one of :data:`TASKS`), drawing from ``rng``.

    ``speech=False`` makes the ``speech`` task hold the rest posture. ``f0_base``
    (Hz): the speaker's base F0 (default: the one ``rng`` gives the phone
    sequencer), so that a task switch keeps the voice.
    """
    phones = PhoneSequencer(rng, speech)
    if f0_base is not None:
        phones.f0_base = f0_base
    if task == "speech":
        return phones
    if task == "biteplate":
        return _Hold(phones.f0_base, jaw=_BITE_JAW_DEG)
    if task == "palate":
        return _PalateSweep(phones.f0_base)
    if task == "rest":
        return _Hold(phones.f0_base)
    raise ValueError(f"task: {task!r} is not one of {', '.join(TASKS)}")
