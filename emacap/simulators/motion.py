"""The control grid: articulatory parameters and head motion as functions of audio time.

A :class:`MotionStream` renders, in fixed one-second chunks on a 1 kHz grid,

* the articulatory and source parameters (:data:`~emacap.simulators.articulation.PARAMS`):
  the :class:`~emacap.simulators.articulation.PhoneSequencer`'s piecewise-constant
  targets through critically damped second-order dynamics (two identical
  one-pole sections per parameter, time constants
  :data:`~emacap.simulators.articulation.TIME_CONSTANTS_S`), so that successive
  targets overlap (coarticulation) and are not always reached (undershoot);
* the head motion (:class:`~emacap.simulators.head.HeadMotion`).

It is sampled at arbitrary times by linear interpolation. Because the chunks
are fixed, the stream is the same whatever times it is asked for and in what
pieces; the frame and audio generators each own a stream with the same seed,
so pulling frames never changes the audio and vice versa.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import lfilter, lfilter_zi

from .articulation import REST, TIME_CONSTANTS_S, P, PhoneSequencer
from .config import SimConfig
from .head import HeadMotion
from .tasks import task_sequencer

__all__ = ["MotionStream", "CONTROL_RATE_HZ", "N_MOTION", "HEAD"]

CONTROL_RATE_HZ = 1000.0
_CHUNK = 1000  # grid points per chunk (1 s)
_HISTORY_S = 2.0  # kept behind the latest request (a negative clock jump looks back)
#: Columns of a sample: the articulatory/source parameters, then the head motion.
HEAD = slice(P.N, P.N + 6)
N_MOTION = P.N + 6


class MotionStream:
    """Articulation and head motion on the audio clock, for one simulated subject.

    Parameters
    ----------
    config:
        The simulation; uses ``seed``, ``speech``, ``task``, ``clock_offset_s`` and the
        head options.
    history_s:
        How far behind the latest time asked for the grid is kept, s: a task switch
        (:meth:`set_task`) can change the motion from no earlier than that.
    """

    def __init__(self, config: SimConfig, history_s: float = _HISTORY_S) -> None:
        self.config = config
        self.history_s = float(history_s)
        # Frames sampled before audio time 0 (negative offset) still need articulation.
        self.t_origin = min(0.0, config.clock_offset_s) - 0.01
        self._seq = task_sequencer(config.task, np.random.default_rng([config.seed, 1]),
                                   config.speech)
        self._f0_base = PhoneSequencer(np.random.default_rng([config.seed, 1])).f0_base
        self._switches = 0
        self._head = HeadMotion(
            config.seed,
            CONTROL_RATE_HZ,
            self.t_origin,
            config.head_max_deg,
            config.head_max_mm,
            config.head_motion,
        )
        state = REST.copy()
        state[P.F0] = self._f0_base
        # Parameters with equal time constants are filtered together; each group
        # starts in the steady state of the rest posture.
        self._groups: list[tuple[np.ndarray, list[float], list[float], np.ndarray]] = []
        taus = np.asarray(TIME_CONSTANTS_S)
        for tau in np.unique(taus):
            cols = np.flatnonzero(taus == tau)
            a = float(np.exp(-1.0 / (tau * CONTROL_RATE_HZ)))
            b, den = [(1 - a) ** 2], [1.0, -2 * a, a * a]
            zi = lfilter_zi(b, den)[:, None] * state[cols][None, :]
            self._groups.append((cols, b, den, zi))
        self._seg_end = np.zeros(0)
        self._seg_targets = np.zeros((0, P.N))
        self._seg_origin = self.t_origin
        self._chunks: dict[int, np.ndarray] = {}
        # each kept chunk's targets and its filters' state at its start: what a task
        # switch needs to render it again
        self._chunk_targets: dict[int, np.ndarray] = {}
        self._chunk_zi: dict[int, list[np.ndarray]] = {}
        self._next_chunk = 0

    @property
    def f0_base(self) -> float:
        """The speaker's base F0, Hz."""
        return self._f0_base

    def set_task(self, task: str, t_from: float) -> None:
        """The subject does ``task`` (:data:`~emacap.simulators.tasks.TASKS`) from audio
        time ``t_from`` (s) on; what was rendered from then on is rendered again.

        The motion before ``t_from`` stays as it was, and the result depends only on
        the switches made (their times and tasks, in order), not on how far the
        stream had rendered: two streams given the same switches stay equal.
        """
        self._extend(t_from)  # the queue must reach t_from to be cut there
        cut = int(np.searchsorted(self._seg_end, t_from, side="right"))
        self._seg_end = np.concatenate([self._seg_end[:cut], [t_from]])
        self._seg_targets = self._seg_targets[: cut + 1]
        self._switches += 1
        rng = np.random.default_rng([self.config.seed, 1, self._switches])
        self._seq = task_sequencer(task, rng, self.config.speech, self._f0_base)
        for c in sorted(self._chunks):
            t = self._grid(c)
            if t[-1] < t_from:
                continue
            targets = self._chunk_targets[c]
            later = t >= t_from
            targets[later] = self._targets(t[later])
            self._chunks[c][:, : P.N] = self._filter(c, targets)

    def sample(self, t: np.ndarray, columns: slice | None = None) -> np.ndarray:
        """Motion at audio times ``t`` (s), shape (n, N_MOTION) (or the given columns).

        Times before the stream's origin get the first grid value; times more
        than ``history_s`` before the latest time asked for so far are no longer
        available.
        """
        t = np.asarray(t, dtype=np.float64)
        if t.size == 0:
            return np.zeros((0, N_MOTION))[:, columns or slice(None)]
        pos = np.maximum((t - self.t_origin) * CONTROL_RATE_HZ, 0.0)
        last = int(np.ceil(pos.max())) + 1
        while self._next_chunk * _CHUNK <= last:
            self._render_next()
        first_chunk = int(pos.min()) // _CHUNK
        keep_from = int((pos.max() - self.history_s * CONTROL_RATE_HZ) // _CHUNK)
        missing = [c for c in range(first_chunk, last // _CHUNK + 1) if c not in self._chunks]
        if missing:
            raise RuntimeError(f"motion grid chunk {missing[0]} was already dropped")
        lo = first_chunk * _CHUNK
        grid = np.concatenate(
            [self._chunks[c] for c in range(first_chunk, last // _CHUNK + 1)], axis=0
        )
        if columns is not None:
            grid = grid[:, columns]
        i = np.minimum(pos.astype(np.int64) - lo, len(grid) - 2)
        frac = (pos - lo - i)[:, None]
        out = grid[i] * (1.0 - frac) + grid[i + 1] * frac
        for c in [c for c in self._chunks if c < min(keep_from, first_chunk)]:
            del self._chunks[c], self._chunk_targets[c], self._chunk_zi[c]
        return out

    def _grid(self, c: int) -> np.ndarray:
        """Audio times (s) of chunk ``c``'s grid points."""
        return self.t_origin + (c * _CHUNK + np.arange(_CHUNK)) / CONTROL_RATE_HZ

    def _render_next(self) -> None:
        c = self._next_chunk
        self._chunk_zi[c] = [zi for _, _, _, zi in self._groups]
        targets = self._targets(self._grid(c))
        out = np.empty((_CHUNK, N_MOTION))
        out[:, : P.N] = self._filter(c, targets)
        out[:, HEAD] = self._head.render(c, _CHUNK)
        self._chunks[c] = out
        self._chunk_targets[c] = targets
        self._next_chunk += 1

    def _filter(self, c: int, targets: np.ndarray) -> np.ndarray:
        """The dynamics over chunk ``c`` (targets (n, P.N)) from its start state; the
        state at its end becomes chunk ``c + 1``'s (and the stream's, for the last)."""
        out = np.empty((len(targets), P.N))
        for g, (cols, b, den, _) in enumerate(self._groups):
            out[:, cols], zi = lfilter(b, den, targets[:, cols], axis=0, zi=self._chunk_zi[c][g])
            if c + 1 in self._chunk_zi:
                self._chunk_zi[c + 1][g] = zi
            self._groups[g] = (cols, b, den, zi)
        return out

    def _extend(self, t_last: float) -> None:
        """Queue target segments until they reach past ``t_last`` (s)."""
        while len(self._seg_end) == 0 or self._seg_end[-1] <= t_last:
            durations, targets = self._seq.next_utterance()
            start = self._seg_end[-1] if len(self._seg_end) else self._seg_origin
            self._seg_end = np.concatenate([self._seg_end, start + np.cumsum(durations)])
            self._seg_targets = np.concatenate([self._seg_targets, targets])

    def _targets(self, t: np.ndarray) -> np.ndarray:
        """Piecewise-constant targets (n, P.N) at times ``t`` (increasing)."""
        self._extend(t[-1])
        done = int(np.searchsorted(self._seg_end, t[0], side="right"))
        self._seg_end = self._seg_end[done:]
        self._seg_targets = self._seg_targets[done:]
        return self._seg_targets[np.searchsorted(self._seg_end, t, side="right")]
