"""How good a clock model is: figures and QA flags.

The flags are short strings so a trial's metadata, the command line and a QA
report can all show them verbatim:

``sync: device`` / ``sync: pulses`` / ``sync: pulse+host-time`` / ``sync: host-time`` /
``sync: nominal``
    how the map was obtained (always present);
``audio-rate`` / ``audio-too-short`` / ``audio-length-mismatch``
    device-locked audio (:mod:`emacap.sync.device`) that is not what the device
    records: another rate than 48 kHz or not a whole number of samples per frame;
    covering less than 90 % of the frames; or a length more than 2 frames off
    ``frames × samples per frame`` (the first two make an export skip the trial);
``missing-pulses``
    pulse frames inside the audio without a matching edge;
``residual>0.1ms``
    an edge used in the fit lies more than 0.1 ms from the line;
``drift>500ppm``
    a segment's rate differs from nominal by more than ±500 ppm;
``pulse-count-mismatch``
    the edges found in the EMA span, or the frames flagged SYNC, do not number
    what the frame count implies;
``pulse-step``
    the pulses stepped off their line where no flag marked a break (a clock
    jump, or lost audio): the model splits there;
``single-pulse``
    a segment had one pulse: offset from it, drift from host time (or none);
``sync-channel-silent`` / ``sync-channel-clipped`` / ``no-pulses``
    why pulses could not be used, when the fallback was;
``expected-error>1ms``
    the statistical error of the map exceeds 1 ms;
``audio-coverage<90%``
    the audio covers fewer than 90 % of the EMA frames (a 20 s ``.wav`` beside an
    hour of ``.pos``): the figure is ``audio_coverage`` (:func:`note_coverage`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import FormatError

if TYPE_CHECKING:
    from ..clock_model import ClockModel

__all__ = ["SyncQuality", "SegmentQuality", "RESIDUAL_LIMIT_US", "DRIFT_LIMIT_PPM",
           "COVERAGE_MIN", "audio_coverage", "note_coverage"]

RESIDUAL_LIMIT_US = 100.0
DRIFT_LIMIT_PPM = 500.0
EXPECTED_LIMIT_US = 1000.0
#: The share of the EMA frames the audio must cover not to be flagged.
COVERAGE_MIN = 0.9


@dataclass
class SegmentQuality:
    """Figures for one clock segment.

    Attributes
    ----------
    seq_start, seq_end : int
        The segment's seq range (end exclusive).
    method : str
        How its line was obtained.
    drift_ppm : float
        Rate difference from nominal, ppm.
    expected_rms_us, expected_max_us : float
        Statistical standard error of the map over the segment, µs.
    residual_rms_us, residual_max_us : float or None
        Pulse edges' distance from the line, µs (``None`` without pulses).
    pulses_expected, pulses_used, pulses_rejected : int
        Pulse frames within the audio; edges in the fit; edges left out.
    pulses_missing : int
        Pulse frames within the audio that no edge matched.
    pulses_outside : int
        Edges outside the segment's seq range.
    """

    seq_start: int
    seq_end: int
    method: str
    drift_ppm: float
    expected_rms_us: float
    expected_max_us: float
    residual_rms_us: float | None = None
    residual_max_us: float | None = None
    pulses_expected: int = 0
    pulses_used: int = 0
    pulses_rejected: int = 0
    pulses_missing: int = 0
    pulses_outside: int = 0


@dataclass
class SyncQuality:
    """Overall figures of a fit and its QA flags (see the module docstring).

    Attributes
    ----------
    method : str
        Weakest segment method.
    offset_s : float
        Audio time of the first frame's seq, s.
    drift_ppm : float
        Drift of the longest segment, ppm.
    residual_rms_us, residual_max_us : float or None
        Over all pulse segments, µs.
    expected_rms_us, expected_max_us : float
        Worst segment's statistical map error, µs.
    pulses_found : int
        Leading edges detected on the sync channel (0 without a channel).
    pulses_expected, pulses_used, pulses_rejected : int
        Sums over segments.
    pulses_outside : int
        Edges outside the EMA span (audio recorded before or after the frames).
    audio_samples : int or None
        Device-locked audio only (else None): the audio's length, samples.
    trailing_samples : int or None
        Device-locked: samples after the last frame's ``frames × ratio`` (an
        AG501 trial of 896 frames has 172,038 = 896 × 192 + 6: 6).
    length_mismatch_samples : int or None
        Device-locked: ``audio_samples - frames × ratio`` (negative: short).
    length_mismatch_frames : float or None
        The same in frames.
    audio_coverage : float or None
        The share of the EMA frames (0–1) the model maps inside the audio
        (:func:`note_coverage`; None where it was not computed).
    flags : list of str
    notes : list of str
        Human-readable explanations (why pulses were unusable, ...).
    segments : list of SegmentQuality
    """

    method: str
    offset_s: float
    drift_ppm: float
    residual_rms_us: float | None
    residual_max_us: float | None
    expected_rms_us: float
    expected_max_us: float
    pulses_found: int
    pulses_expected: int
    pulses_used: int
    pulses_rejected: int
    pulses_outside: int = 0
    audio_samples: int | None = None
    trailing_samples: int | None = None
    length_mismatch_samples: int | None = None
    length_mismatch_frames: float | None = None
    audio_coverage: float | None = None
    flags: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    segments: list[SegmentQuality] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """No flag beyond the method."""
        return all(f.startswith("sync: ") for f in self.flags)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able values (segments as a list of dicts)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "<sync metadata>") -> SyncQuality:
        """Inverse of :meth:`to_dict`; a malformed dict raises :class:`FormatError`.

        Keys this version does not know are ignored, so newer metadata still loads.
        """
        try:
            segs = [_known(SegmentQuality, s) for s in d.get("segments", [])]
            top = _known(cls, {k: v for k, v in d.items() if k != "segments"})
            q = cls(**top, segments=[SegmentQuality(**s) for s in segs])
        except (AttributeError, TypeError) as e:
            raise FormatError(f"not a sync quality record ({e})", source) from None
        if not isinstance(q.flags, list) or not all(isinstance(f, str) for f in q.flags):
            raise FormatError("sync quality: flags must be a list of strings", source)
        return q


def _known(cls: type, d: dict[str, Any]) -> dict[str, Any]:
    """The entries of ``d`` that are fields of dataclass ``cls``."""
    names = {f.name for f in fields(cls)}
    return {k: v for k, v in d.items() if k in names}


def qa_flags(
    segments: list[SegmentQuality],
    *,
    pulse_count_mismatch: bool,
    channel_problem: str | None,
    pulse_step: bool = False,
) -> list[str]:
    """The QA flags of a fit, most important first (the method always first)."""
    from ..clock_model import METHODS

    method = max((s.method for s in segments), key=METHODS.index)
    flags = [f"sync: {method}"]
    if channel_problem:
        flags.append(channel_problem)
    if any(s.pulses_missing > 0 for s in segments):
        flags.append("missing-pulses")
    if any((s.residual_max_us or 0.0) > RESIDUAL_LIMIT_US for s in segments):
        flags.append("residual>0.1ms")
    if any(abs(s.drift_ppm) > DRIFT_LIMIT_PPM for s in segments):
        flags.append("drift>500ppm")
    if pulse_count_mismatch:
        flags.append("pulse-count-mismatch")
    if pulse_step:
        flags.append("pulse-step")
    if any(s.method in ("pulse+host-time", "nominal") and s.pulses_used == 1 for s in segments):
        flags.append("single-pulse")
    if any(s.expected_max_us > EXPECTED_LIMIT_US for s in segments):
        flags.append("expected-error>1ms")
    return flags


def audio_coverage(model: ClockModel, seq: np.ndarray, audio_samples: int) -> float:
    """The share of the frames ``seq`` that ``model`` maps inside ``audio_samples`` of audio.

    A frame is covered when its nearest audio sample is in ``[0, audio_samples)``
    (frame 0 at sample -0.001 is); no frames leave nothing to judge: 1.0.
    """
    seq = np.asarray(seq)
    if not len(seq):
        return 1.0
    where = np.rint(model.position(seq))
    return float(np.count_nonzero((where >= 0) & (where < audio_samples)) / len(seq))


def note_coverage(quality: SyncQuality, model: ClockModel, seq: np.ndarray,
                  audio_samples: int) -> None:
    """Set ``quality.audio_coverage``; below :data:`COVERAGE_MIN`, flag
    ``audio-coverage<90%`` and say by how much in a note."""
    share = audio_coverage(model, seq, audio_samples)
    quality.audio_coverage = share
    if share >= COVERAGE_MIN:
        return
    flag = f"audio-coverage<{COVERAGE_MIN:.0%}"
    if flag not in quality.flags:
        quality.flags.append(flag)
    rate = model.audio_rate_hz
    quality.notes.append(
        f"the audio ({audio_samples / rate:.1f} s) covers {share:.1%} of the "
        f"{len(seq)} EMA frames: the rest have no audio to align"
    )
