"""The clock model: EMA frame ``seq`` ↔ audio sample position.

A recording's description holds it (``RecordingInfo.sync``), so it lives in the
foundation: the file readers map labels made on the audio (a Praat TextGrid beside
a ``.wav``) onto the EMA's time axis with it, and :mod:`emacap.sync` fits it.

Within one segment the map is linear,

    position(seq) = offset + (seq - seq_start) * ratio

where ``position`` is a fractional audio sample index (sample 0 is the first
sample of the audio recording), ``offset`` the position of frame ``seq_start``
and ``ratio`` the number of audio samples per EMA frame. The nominal ratio is
``audio_rate_hz / frame_rate_hz`` (192 for 48 kHz / 250 Hz); the relative
deviation from it is the drift, in ppm.

A trial is split into several segments where the EMA clock jumps or the device
reconnects (frames flagged ``CLOCK_JUMP`` or ``GAP_BEFORE``). Segments tile the
seq axis without overlap; seqs outside all segments are extrapolated from the
first or last one.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from itertools import pairwise
from typing import Any

import numpy as np
import numpy.typing as npt

from .errors import FormatError, SyncError

__all__ = ["ClockSegment", "ClockModel", "METHODS"]

#: How a segment's offset and ratio were obtained, best first: ``device`` is audio
#: the articulograph recorded itself, sample-locked to its sweeps (exact by
#: construction), then fits to pulses, host time, and the nominal guess.
METHODS: tuple[str, ...] = ("device", "pulses", "pulse+host-time", "host-time", "nominal")

_MODEL_VERSION = 1


@dataclass(frozen=True)
class ClockSegment:
    """One linear piece of the map, valid for ``seq_start <= seq < seq_end``.

    Attributes
    ----------
    seq_start, seq_end : int
        Seq range covered (``seq_end`` exclusive).
    offset : float
        Audio sample position of frame ``seq_start``, samples.
    ratio : float
        Audio samples per EMA frame.
    method : str
        One of :data:`METHODS`.
    """

    seq_start: int
    seq_end: int
    offset: float
    ratio: float
    method: str = "pulses"

    def __post_init__(self) -> None:
        if self.seq_end <= self.seq_start:
            raise SyncError(f"clock segment: empty seq range {self.seq_start}..{self.seq_end}")
        if not (np.isfinite(self.offset) and np.isfinite(self.ratio) and self.ratio > 0):
            raise SyncError(
                f"clock segment {self.seq_start}..{self.seq_end}: "
                f"offset {self.offset} / ratio {self.ratio} unusable"
            )
        if self.method not in METHODS:
            raise SyncError(f"clock segment: unknown method {self.method!r}")

    def position(self, seq: npt.ArrayLike) -> np.ndarray:
        """Audio sample position (float64) of each seq, by this segment's line."""
        return self.offset + (np.asarray(seq, dtype=np.float64) - self.seq_start) * self.ratio

    def seq_at(self, position: npt.ArrayLike) -> np.ndarray:
        """Fractional seq (float64) at each audio sample position, by this segment's line."""
        return self.seq_start + (np.asarray(position, dtype=np.float64) - self.offset) / self.ratio

    @property
    def end_position(self) -> float:
        """Audio position where the segment's seq range ends (of seq ``seq_end``)."""
        return float(self.position(self.seq_end))

    def to_dict(self) -> dict[str, Any]:
        return {
            "seq_start": int(self.seq_start),
            "seq_end": int(self.seq_end),
            "offset_samples": float(self.offset),
            "ratio": float(self.ratio),
            "method": self.method,
        }


@dataclass(frozen=True)
class ClockModel:
    """Piecewise-linear map from EMA seq to audio sample position.

    Parameters
    ----------
    segments : sequence of ClockSegment
        Sorted, contiguous (each ``seq_end`` is the next ``seq_start``), with
        increasing audio positions.
    frame_rate_hz : float
        Nominal EMA frame rate, Hz.
    audio_rate_hz : float
        Nominal audio sample rate, Hz.
    """

    segments: tuple[ClockSegment, ...]
    frame_rate_hz: float
    audio_rate_hz: float

    def __post_init__(self) -> None:
        segs = tuple(self.segments)
        object.__setattr__(self, "segments", segs)
        if not segs:
            raise SyncError("clock model: no segments")
        if not (self.frame_rate_hz > 0 and self.audio_rate_hz > 0):
            raise SyncError(
                f"clock model: rates {self.frame_rate_hz} Hz / {self.audio_rate_hz} Hz unusable"
            )
        for a, b in pairwise(segs):
            if a.seq_end != b.seq_start:
                raise SyncError(
                    f"clock model: segments {a.seq_end} and {b.seq_start} not contiguous"
                )
            if b.offset <= a.offset:
                raise SyncError(
                    f"clock model: segment at seq {b.seq_start} starts at audio position "
                    f"{b.offset:.1f}, not after the previous one ({a.offset:.1f})"
                )

    # --- construction ---------------------------------------------------
    @classmethod
    def linear(
        cls,
        offset: float,
        ratio: float,
        frame_rate_hz: float,
        audio_rate_hz: float,
        seq_start: int = 0,
        seq_end: int = 2**62,
        method: str = "pulses",
    ) -> ClockModel:
        """A one-segment model: ``position = offset + (seq - seq_start) * ratio``."""
        return cls(
            (ClockSegment(seq_start, seq_end, offset, ratio, method),), frame_rate_hz, audio_rate_hz
        )

    @classmethod
    def nominal(
        cls, frame_rate_hz: float, audio_rate_hz: float, seq_start: int = 0, offset: float = 0.0
    ) -> ClockModel:
        """No drift; frame ``seq_start`` at audio position ``offset`` (the "start together" guess)."""
        return cls.linear(
            offset,
            audio_rate_hz / frame_rate_hz,
            frame_rate_hz,
            audio_rate_hz,
            seq_start,
            method="nominal",
        )

    @classmethod
    def device_locked(
        cls, frame_rate_hz: float, audio_rate_hz: float, seq_start: int = 0
    ) -> ClockModel:
        """Audio the articulograph recorded itself, sample-locked to its sweeps: frame
        ``seq_start + k`` at audio sample ``k * audio_rate_hz / frame_rate_hz``
        exactly (an AG501's own ``.wav``: 192 samples per 250 Hz frame, from frame 0)."""
        return cls.linear(
            0.0,
            audio_rate_hz / frame_rate_hz,
            frame_rate_hz,
            audio_rate_hz,
            seq_start,
            method="device",
        )

    # --- properties -----------------------------------------------------
    @property
    def nominal_ratio(self) -> float:
        """Audio samples per frame if neither clock drifted."""
        return self.audio_rate_hz / self.frame_rate_hz

    @property
    def seq_start(self) -> int:
        return self.segments[0].seq_start

    @property
    def seq_end(self) -> int:
        return self.segments[-1].seq_end

    @property
    def method(self) -> str:
        """The weakest method of any segment (``pulses`` only if all used pulses)."""
        return max((s.method for s in self.segments), key=METHODS.index)

    def drift_ppm(self, segment: int = 0) -> float:
        """Relative rate difference of a segment, ppm: ``(ratio / nominal - 1) * 1e6``.

        Positive: the EMA frames are farther apart in audio samples than nominal
        (the audio clock runs fast relative to the EMA clock).
        """
        return (self.segments[segment].ratio / self.nominal_ratio - 1.0) * 1e6

    @property
    def offset_s(self) -> float:
        """Audio time of frame ``seq_start``, seconds."""
        return self.segments[0].offset / self.audio_rate_hz

    # --- the maps -------------------------------------------------------
    def _segment_index_by_seq(self, seq: np.ndarray) -> np.ndarray:
        starts = np.array([s.seq_start for s in self.segments[1:]], dtype=np.float64)
        return np.searchsorted(starts, seq, side="right")

    def position(self, seq: npt.ArrayLike) -> np.ndarray:
        """Audio sample position of each seq.

        Parameters
        ----------
        seq : array_like of int or float
            EMA frame counters (fractional values interpolate between frames).

        Returns
        -------
        ndarray of float64, same shape
            Fractional audio sample index (0 = first audio sample).
        """
        s = np.asarray(seq, dtype=np.float64)
        if len(self.segments) == 1:
            return self.segments[0].position(s)
        idx = self._segment_index_by_seq(s)
        out = np.empty(s.shape, np.float64)
        for i, seg in enumerate(self.segments):
            m = idx == i
            out[m] = seg.position(s[m])
        return out

    def seq_at(self, position: npt.ArrayLike) -> np.ndarray:
        """Inverse of :meth:`position`: fractional seq (float64) at audio sample positions.

        Audio between the end of one segment and the start of the next (the
        EMA clock jumped forward, or frames were lost at a reconnect) belongs to
        no frame: NaN. Where segments overlap in audio (a backward jump), the
        later segment wins. Before the first and after the last segment the
        lines are extrapolated.
        """
        p = np.asarray(position, dtype=np.float64)
        if len(self.segments) == 1:
            return self.segments[0].seq_at(p)
        starts = np.array([s.offset for s in self.segments[1:]], dtype=np.float64)
        idx = np.searchsorted(starts, p, side="right")
        out = np.empty(p.shape, np.float64)
        last = len(self.segments) - 1
        for i, seg in enumerate(self.segments):
            m = idx == i
            out[m] = seg.seq_at(p[m])
            if i < last:
                out[m & (p >= seg.end_position)] = np.nan
        return out

    def time_s(self, seq: npt.ArrayLike) -> np.ndarray:
        """Audio time in seconds (since the first audio sample) of each seq."""
        return self.position(seq) / self.audio_rate_hz

    # --- transformations -----------------------------------------------
    def with_audio_rate(self, audio_rate_hz: float) -> ClockModel:
        """The same map for the audio resampled to ``audio_rate_hz`` (e.g. 16 kHz).

        ``scipy.signal.resample_poly`` keeps sample 0 at time 0, so positions scale
        by ``audio_rate_hz / self.audio_rate_hz``.
        """
        k = audio_rate_hz / self.audio_rate_hz
        segs = tuple(replace(s, offset=s.offset * k, ratio=s.ratio * k) for s in self.segments)
        return ClockModel(segs, self.frame_rate_hz, audio_rate_hz)

    # --- serialization --------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able values, for the sync record (``RecordingInfo.sync``)."""
        return {
            "version": _MODEL_VERSION,
            "frame_rate_hz": float(self.frame_rate_hz),
            "audio_rate_hz": float(self.audio_rate_hz),
            "method": self.method,
            "segments": [s.to_dict() for s in self.segments],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "<sync metadata>") -> ClockModel:
        """Inverse of :meth:`to_dict`; a malformed dict raises :class:`FormatError`."""
        try:
            if int(d.get("version", _MODEL_VERSION)) != _MODEL_VERSION:
                raise FormatError(f"clock model version {d['version']} not supported", source)
            segs = tuple(
                ClockSegment(
                    int(s["seq_start"]),
                    int(s["seq_end"]),
                    float(s["offset_samples"]),
                    float(s["ratio"]),
                    str(s.get("method", "pulses")),
                )
                for s in d["segments"]
            )
            return cls(segs, float(d["frame_rate_hz"]), float(d["audio_rate_hz"]))
        except (AttributeError, KeyError, TypeError, ValueError, SyncError) as e:
            if isinstance(e, FormatError):
                raise
            raise FormatError(f"not a clock model ({type(e).__name__}: {e})", source) from None
