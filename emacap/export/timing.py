"""The corpus frame grid: which audio and which EMA sample each frame holds.

Frame ``k`` of an utterance starts at corpus audio time ``k / frame_rate_hz``
and covers the next ``samples_per_frame = audio_rate_hz / frame_rate_hz``
samples. EMA is taken at each frame's start time through the sync model
(``nearest``: the sample nearest to it, a tie to the earlier one).

``n_frames = min(floor(n_audio / samples_per_frame), frames whose start time
lies within the EMA recording)``, the EMA recording being the audio time span
from its first to its last sample. When the EMA starts after the audio (a
positive sync offset), whole frames of audio before it are cut, so frame 0
still starts on EMA; the corpus audio is then cut to exactly ``n_frames``
frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..clock_model import ClockModel
from ..errors import UsageError
from ..sync.resample import resample_frames

__all__ = ["FramePlan", "samples_per_frame", "plan_frames", "ema_on_frames"]

#: Frame counts come from products of rates and times; this absorbs their float error.
_EPS = 1e-9


def samples_per_frame(audio_rate_hz: float, frame_rate_hz: float) -> int:
    """Audio samples per frame (320 for 16 kHz and 50 frames/s).

    Raises
    ------
    UsageError
        The rates are not positive or their ratio is not a whole number
        (naming ``frame_rate_hz``).
    """
    if not (audio_rate_hz > 0 and frame_rate_hz > 0):
        raise UsageError(f"frame_rate_hz: {frame_rate_hz:g} / audio_rate_hz {audio_rate_hz:g}: "
                         "both must be > 0")
    spf = audio_rate_hz / frame_rate_hz
    if abs(spf - round(spf)) > _EPS * spf:
        raise UsageError(f"frame_rate_hz: {frame_rate_hz:g} frames/s does not divide "
                         f"{audio_rate_hz:g} Hz audio into whole samples per frame")
    return int(round(spf))


@dataclass(frozen=True)
class FramePlan:
    """Where an utterance's frames lie.

    Attributes
    ----------
    first_frame : int
        Source frame index of corpus frame 0 (frames before the EMA starts are cut).
    n_frames : int
    samples_per_frame : int
        At the corpus audio rate.
    """

    first_frame: int
    n_frames: int
    samples_per_frame: int

    @property
    def audio_slice(self) -> slice:
        """The corpus audio, as samples of the whole resampled source audio."""
        a = self.first_frame * self.samples_per_frame
        return slice(a, a + self.n_frames * self.samples_per_frame)


def plan_frames(
    n_audio: int,
    audio_rate_hz: float,
    frame_rate_hz: float,
    ema_start_s: float,
    ema_end_s: float,
) -> FramePlan:
    """The frames of an utterance by the n_frames rule (module docstring).

    Parameters
    ----------
    n_audio : int
        Samples of the source audio after resampling to ``audio_rate_hz``.
    audio_rate_hz, frame_rate_hz : float
        Corpus rates, Hz.
    ema_start_s, ema_end_s : float
        Audio times of the first and last EMA sample, s (through the sync model).
    """
    spf = samples_per_frame(audio_rate_hz, frame_rate_hz)
    first = max(0, math.ceil(ema_start_s * frame_rate_hz - _EPS))
    last = math.floor(ema_end_s * frame_rate_hz + _EPS)
    n = min(n_audio // spf - first, last - first + 1)
    return FramePlan(first, max(0, n), spf)


def ema_on_frames(
    values: np.ndarray,
    seq: np.ndarray,
    model: ClockModel,
    plan: FramePlan,
    frame_rate_hz: float,
    method: str = "nearest",
) -> np.ndarray:
    """EMA values at the start of each planned frame.

    Parameters
    ----------
    values : (n, L, 3) float
        Positions, mm, at frame counters ``seq``.
    seq : (n,) int
        Strictly increasing frame counters.
    model : ClockModel
        Seq → sample position of the *source* audio (its own rate): frame start
        times are whole numbers of source samples whenever the rates allow,
        so ties stay exact ties.
    method : str
        ``nearest``, ``linear`` or ``polyphase`` (:mod:`emacap.sync.resample`).

    Returns
    -------
    (n_frames, L, 3) float32
        NaN where the frame falls in a gap or a dropout.
    """
    k = np.arange(plan.first_frame, plan.first_frame + plan.n_frames, dtype=np.float64)
    positions = k * (model.audio_rate_hz / frame_rate_hz)
    out = resample_frames(values, seq, model, positions, method=method, grid_rate_hz=frame_rate_hz)
    return out.astype(np.float32)
