"""What :func:`~emacap.sync.synchronize` returns: :class:`SyncResult`, :class:`MatchedPulses`."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ..clock_model import ClockModel
from ..errors import FormatError
from ..model import Recording
from .pulses import EdgeSet
from .quality import SyncQuality

__all__ = ["MatchedPulses", "SyncResult", "renumbered_record"]


def renumbered_record(record: dict[str, Any], first_seq: int) -> dict[str, Any]:
    """The sync record (``SyncResult.to_dict()``) for the same frames counted from 0.

    A ``.pos`` file numbers its samples from 0, whatever the device's counter
    said: the copy of a trial whose first frame had ``seq`` ``first_seq`` must
    carry its model with every segment moved by ``-first_seq``, or each frame
    would map to the audio ``first_seq`` frames early.
    """

    def moved(segments: Any) -> Any:
        if not isinstance(segments, list):
            return segments
        out = []
        for seg in segments:
            seg = dict(seg)
            for key in ("seq_start", "seq_end"):
                if isinstance(seg.get(key), int):
                    seg[key] = seg[key] - int(first_seq)
            out.append(seg)
        return out

    rec = {k: dict(v) if isinstance(v, dict) else v for k, v in record.items()}
    for part in ("model", "quality"):
        if isinstance(rec.get(part), dict) and "segments" in rec[part]:
            rec[part]["segments"] = moved(rec[part]["segments"])
    return rec


@dataclass(frozen=True)
class MatchedPulses:
    """The edges the fit paired with pulse frames, in seq order.

    Attributes
    ----------
    seq : (m,) int64
        Pulse frame of each edge.
    position : (m,) float64
        The edge's sub-sample audio position, samples.
    used : (m,) bool
        In the fit; ``False``: rejected as an outlier.
    """

    seq: np.ndarray
    position: np.ndarray
    used: np.ndarray

    def residual_us(self, model: ClockModel) -> np.ndarray:
        """Edge position minus the model's position of its frame, (m,) float64 µs."""
        return (self.position - model.position(self.seq)) / model.audio_rate_hz * 1e6


@dataclass(frozen=True)
class SyncResult:
    """The fitted model, its quality and the edges it came from.

    Attributes
    ----------
    model : ClockModel
    quality : SyncQuality
    edges : EdgeSet or None
        ``None`` when the sync channel was missing or unusable.
    pulses : MatchedPulses or None
        The edges the pulse segments were fitted to (``None`` when read back
        from a stored record, which does not hold them).
    """

    model: ClockModel
    quality: SyncQuality
    edges: EdgeSet | None
    pulses: MatchedPulses | None = None

    def to_dict(self) -> dict:
        """``{"model": ..., "quality": ...}``, the record ``RecordingInfo.sync`` holds."""
        return {"model": self.model.to_dict(), "quality": self.quality.to_dict()}

    def attach_to(self, rec: Recording) -> Recording:
        """A copy of ``rec`` whose ``info.sync`` is this result's record.

        The copy shares ``rec``'s frames and audio; ``rec`` itself is unchanged.
        """
        return replace(rec, info=rec.info.replace(sync=self.to_dict()))

    @classmethod
    def from_recording(cls, rec: Recording) -> SyncResult | None:
        """The result stored in ``rec.info.sync`` (without edges), or ``None``.

        Raises
        ------
        FormatError
            The stored record is malformed; the message names ``rec.source``.
        """
        if rec.info.sync is None:
            return None
        return cls.from_dict(dict(rec.info.sync), rec.source or "<recording info.sync>")

    @classmethod
    def from_dict(cls, d: dict, source: str = "<sync metadata>") -> SyncResult:
        """Inverse of :meth:`to_dict` (without the edges, which are not stored).

        Raises
        ------
        FormatError
            ``d`` is not a stored sync result; the message names ``source``.
        """
        if not isinstance(d, dict) or "model" not in d or "quality" not in d:
            raise FormatError("sync metadata needs 'model' and 'quality'", source)
        if not isinstance(d["quality"], dict):
            raise FormatError("sync metadata: 'quality' is not a record", source)
        return cls(
            ClockModel.from_dict(d["model"], source),
            SyncQuality.from_dict(d["quality"], source),
            None,
        )
