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
        The simulation; uses ``seed``, ``speech``, ``clock_offset_s`` and the head options.
    """

    def __init__(self, config: SimConfig) -> None:
        self.config = config
        # Frames sampled before audio time 0 (negative offset) still need articulation.
        self.t_origin = min(0.0, config.clock_offset_s) - 0.01
        self._seq = PhoneSequencer(np.random.default_rng([config.seed, 1]), config.speech)
        self._head = HeadMotion(
            config.seed,
            CONTROL_RATE_HZ,
            self.t_origin,
            config.head_max_deg,
            config.head_max_mm,
            config.head_motion,
        )
        state = REST.copy()
        state[P.F0] = self._seq.f0_base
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
        self._next_chunk = 0

    @property
    def f0_base(self) -> float:
        """The speaker's base F0, Hz."""
        return self._seq.f0_base

    def sample(self, t: np.ndarray, columns: slice | None = None) -> np.ndarray:
        """Motion at audio times ``t`` (s), shape (n, N_MOTION) (or the given columns).

        Times before the stream's origin get the first grid value; times more
        than 2 s before the latest time asked for so far are no longer available.
        """
        t = np.asarray(t, dtype=np.float64)
        if t.size == 0:
            return np.zeros((0, N_MOTION))[:, columns or slice(None)]
        pos = np.maximum((t - self.t_origin) * CONTROL_RATE_HZ, 0.0)
        last = int(np.ceil(pos.max())) + 1
        while self._next_chunk * _CHUNK <= last:
            self._render_next()
        first_chunk = int(pos.min()) // _CHUNK
        keep_from = int((pos.max() - _HISTORY_S * CONTROL_RATE_HZ) // _CHUNK)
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
            del self._chunks[c]
        return out

    def _render_next(self) -> None:
        c = self._next_chunk
        t = self.t_origin + (c * _CHUNK + np.arange(_CHUNK)) / CONTROL_RATE_HZ
        targets = self._targets(t)
        out = np.empty((_CHUNK, N_MOTION))
        for g, (cols, b, den, zi) in enumerate(self._groups):
            out[:, cols], zi = lfilter(b, den, targets[:, cols], axis=0, zi=zi)
            self._groups[g] = (cols, b, den, zi)
        out[:, HEAD] = self._head.render(c, _CHUNK)
        self._chunks[c] = out
        self._next_chunk += 1

    def _targets(self, t: np.ndarray) -> np.ndarray:
        """Piecewise-constant targets (n, P.N) at times ``t`` (increasing)."""
        while len(self._seg_end) == 0 or self._seg_end[-1] <= t[-1]:
            durations, targets = self._seq.next_utterance()
            start = self._seg_end[-1] if len(self._seg_end) else self._seg_origin
            self._seg_end = np.concatenate([self._seg_end, start + np.cumsum(durations)])
            self._seg_targets = np.concatenate([self._seg_targets, targets])
        done = int(np.searchsorted(self._seg_end, t[0], side="right"))
        self._seg_end = self._seg_end[done:]
        self._seg_targets = self._seg_targets[done:]
        return self._seg_targets[np.searchsorted(self._seg_end, t, side="right")]
