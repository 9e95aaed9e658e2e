"""A whole trial's head correction, planned once and produced a block of frames at a time.

:func:`plan_correction` does what needs the whole trial, on the reference
sensors only: their low-pass (the fit sees filtered references), the per-frame
rigid fits onto the reference pose (kept as float32 motions, 48 bytes a
frame), the frames that cannot be corrected and why, the frames whose gaps the
filters will fill, and the calibration record. The :class:`CorrectionPlan` it
returns then yields the corrected trial in blocks (:meth:`CorrectionPlan.blocks`):
each block's sensors are mapped through the motions and low-passed over the block
plus :attr:`CorrectionPlan.overlap` frames on either side, long enough for the
zero-phase filter's response (and the gap fill's reach) to die out, so the kept
frames equal the whole-trial filtering within float32 rounding
(``tests/test_calibration_stream.py``). Memory stays one block, whatever the
trial's length: :meth:`CorrectionPlan.write_pos` streams a ``.pos`` through
:class:`~emacap.formats.pos.PosWriter`, and :meth:`CorrectionPlan.to_recording`
assembles the whole recording for callers that want it in memory.

Frames: the input is the device frame; the output the reference (head) frame,
or the occlusal frame when one is given. Positions in mm, angles in degrees.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Iterator, Sequence
from contextlib import AbstractContextManager, nullcontext
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import CalibrationError
from ..model import FrameBlock, FrameFlag, Recording
from ..recording_info import CoordinateFrame, RecordingInfo
from .blas import one_blas_thread
from .filters import _BLOCK_MIN, FilterSettings, _design, lowpass_inplace, short_holes, tracked
from .motion import check_refs, fit_motion, moved_frames, selection, transform_positions
from .occlusal import OcclusalFrame
from .pose import ReferencePose, channel_names
from .rigid import DEFAULT_MAX_RESIDUAL_MM, fit_rigid

__all__ = ["CorrectionPlan", "plan_correction", "invalid_cause", "BLOCK_FRAMES"]

#: Frames a block of :meth:`CorrectionPlan.blocks` keeps (16 channels: 21 MB of output;
#: fewer, and the per-block costs and the overlap start to tell).
BLOCK_FRAMES = 65536
#: Relative size to which the filter's response to a block's cut edge must decay
#: inside the overlap: far below float32 rounding (6e-8).
_DECAY = 1e-9
#: Samples on each side of a hole that the gap fill reads (filters.fill_short_gaps).
_FILL_CONTEXT = 6


@dataclasses.dataclass(eq=False)
class CorrectionPlan:
    """The whole-trial part of a head correction; yields the corrected frames.

    Attributes
    ----------
    recording : Recording
        The device-frame input (a memory map is fine: it is only read).
    refs : list of int
        0-based reference channels.
    sel : list of int or None
        0-based channels mapped and filtered (None: all); the others come out NaN.
    rotation, translation : (n, 3, 3), (n, 3) float32
        Per-frame motion from the device frame into the output frame (mm).
    invalid : (n,) bool
        Frames that could not be corrected (NaN output, ``HEAD_INVALID``).
    interpolated : (n,) bool
        Valid frames with gap-filled samples (``INTERPOLATED``).
    filters : FilterSettings
    rotate : bool
        Coil angles are rotated into the output frame.
    info : RecordingInfo
        The output's description: frame, calibration record, provenance step.
    metadata : dict
        The output's verbatim metadata (the input's, less frame and calibration).
    finite : (n, ch) bool
        The input's tracked samples (x, y and z finite).
    overlap : int
        Frames of context filtered on either side of each block.
    """

    recording: Recording
    refs: list[int]
    sel: list[int] | None
    rotation: np.ndarray
    translation: np.ndarray
    invalid: np.ndarray
    interpolated: np.ndarray
    filters: FilterSettings
    rotate: bool
    info: RecordingInfo
    metadata: dict[str, Any]
    finite: np.ndarray
    overlap: int

    @property
    def calibration(self) -> dict[str, Any]:
        """The calibration record (``info.calibration``)."""
        return dict(self.info.calibration or {})

    def _blas_limit(self) -> AbstractContextManager[None]:
        """One BLAS thread, for a trial long enough for the block filter to use BLAS."""
        return one_blas_thread() if len(self.recording.frames) >= _BLOCK_MIN else nullcontext()

    def blocks(self, frames: int = BLOCK_FRAMES) -> Iterator[FrameBlock]:
        """The corrected trial, ``frames`` frames a block (the last may be shorter)."""
        n = len(self.recording.frames)
        with self._blas_limit():
            for a in range(0, n, max(1, int(frames))):
                yield self._block(a, min(n, a + max(1, int(frames))))

    def _span(self, a: int, b: int) -> tuple[int, int]:
        """Frames ``[a0, b0)`` filtered for the block ``[a, b)``: the overlap either side."""
        n = len(self.recording.frames)
        return max(0, a - self.overlap), min(n, b + self.overlap)

    def _block(
        self, a: int, b: int, pos: np.ndarray | None = None, ang: np.ndarray | None = None
    ) -> FrameBlock:
        """Frames ``[a, b)`` corrected. ``pos`` (b0 - a0, ch, 3) float32 receives the
        mapped and filtered span (:meth:`_span`), ``ang`` (b - a, ch, 2) the angles;
        new arrays if not given."""
        a0, b0 = self._span(a, b)
        fr = self.recording.frames
        ch = fr.n_channels
        sel = self.sel
        if pos is None:
            pos = np.empty((b0 - a0, ch, 3), np.float32)
        part = pos if sel is None else np.empty((b0 - a0, len(sel), 3), np.float32)
        transform_positions(fr.positions[a0:b0], self.rotation[a0:b0], self.translation[a0:b0],
                            sel, part)  # fmt: skip
        if sel is not None:
            pos[:] = np.nan
            pos[:, sel] = part
        bad = self.invalid[a0:b0]
        pos[bad] = np.nan
        self._lowpass(pos, a0)
        keep = pos[a - a0 : b - a0]
        out = moved_frames(fr[a:b], self.rotation[a:b], self.translation[a:b],
                           self.invalid[a:b], sel, self.rotate, keep, ang)  # fmt: skip
        out.flags[self.interpolated[a:b]] |= np.uint16(FrameFlag.INTERPOLATED)
        return out

    def _lowpass(self, pos: np.ndarray, a0: int) -> None:
        """Low-pass the mapped channels of the span from frame ``a0`` in place:
        articulators (and every non-reference channel) at one cut-off, the
        references at theirs."""
        fs = self.filters
        groups = _filter_groups(self.refs, self.sel, pos.shape[1], fs)
        if not groups:
            return
        finite = self.finite[a0 : a0 + len(pos)] & ~self.invalid[a0 : a0 + len(pos), None]
        for chans, cutoff in groups:
            lowpass_inplace(pos, self.recording.rate_hz, cutoff, channels=chans,
                            order=fs.order, max_gap_s=fs.max_gap_s, finite=finite)  # fmt: skip

    def to_recording(self, frames: int = BLOCK_FRAMES) -> Recording:
        """The whole corrected trial in memory (audio shared with the input)."""
        fr = self.recording.frames
        n, ch = len(fr), fr.n_channels
        pos = np.empty((n, ch, 3), np.float32)
        ang = np.empty((n, ch, 2), np.float32) if self.rotate or self.invalid.any() else None
        flags = np.empty(n, np.uint16)
        step = max(1, int(frames))
        with self._blas_limit():
            for a in range(0, n, step):
                # Each block is filtered in place in the output; its left overlap
                # holds the previous block's final frames, so they are put back.
                b = min(n, a + step)
                a0, b0 = self._span(a, b)
                done = pos[a0:a].copy()
                blk = self._block(a, b, pos[a0:b0], None if ang is None else ang[a:b])
                pos[a0:a] = done
                flags[a:b] = blk.flags
        out = FrameBlock(fr.seq, fr.device_time_ns, fr.host_time_ns, pos,
                         fr.angles if ang is None else ang, fr.rms, flags, fr.extra)  # fmt: skip
        return dataclasses.replace(self.recording, frames=out, metadata=self.metadata,
                                   info=self.info)  # fmt: skip

    def write_pos(self, path: str | os.PathLike[str], *, frames: int = BLOCK_FRAMES) -> Path:
        """Stream the corrected trial into a ``.pos`` (V003, with the layout and
        ``info``; the header lines of ``metadata['pos_header']`` kept), a block at a
        time, atomically: ``path`` appears only once it is complete. Audio is not
        written. Returns ``path``."""
        from ..atomic import atomic_path
        from ..formats import _pos_extra_fields, _pos_version
        from ..formats.pos import PosWriter

        rec = self.recording
        described = dataclasses.replace(rec, frames=rec.frames[:0], metadata=self.metadata,
                                        info=self.info, audio=None)  # fmt: skip
        extra = _pos_extra_fields(described)
        version = _pos_version(described, extra)
        p = Path(path)
        with (
            atomic_path(p) as tmp,
            PosWriter(
                tmp,
                rec.frames.n_channels,
                rec.rate_hz,
                version,
                extra,
                layout=rec.layout,
                info=self.info,
            ) as w,
        ):
            for blk in self.blocks(frames):
                w.write(blk)
        return p


def _filter_groups(
    refs: list[int], sel: list[int] | None, n_channels: int, fs: FilterSettings
) -> list[tuple[list[int], float]]:
    """(channels, cut-off) of each low-pass after the correction: the non-reference
    channels at the articulator cut-off, the references at theirs (None: unfiltered)."""
    wanted = range(n_channels) if sel is None else sel
    groups = [([c for c in wanted if c not in refs], fs.articulator_cutoff_hz),
              ([c for c in wanted if c in refs], fs.reference_cutoff_hz)]  # fmt: skip
    return [(chans, cut) for chans, cut in groups if chans and cut is not None]


@lru_cache(maxsize=32)
def _overlap(rate_hz: float, fs: FilterSettings) -> int:
    """Frames of context a block needs on either side: the slowest filter's response
    decayed to :data:`_DECAY`, plus the gap fill's reach (a filled hole near a cut
    edge reads only the block's side)."""
    cutoffs = [c for c in (fs.articulator_cutoff_hz, fs.reference_cutoff_hz) if c is not None]
    decay = 0
    for cut in cutoffs:
        sos = _design(rate_hz, cut, fs.order)
        radius = max(float(np.abs(np.roots(s[3:])).max()) for s in sos)
        decay = max(decay, math.ceil(math.log(_DECAY) / math.log(radius)))
    if not decay:
        return 0
    return decay + int(round(fs.max_gap_s * rate_hz)) + _FILL_CONTEXT + 1


def _lowpass_refs(fit_pos: np.ndarray, rate_hz: float, fs: FilterSettings) -> np.ndarray:
    """Low-pass the (n, k, 3) references before the fit, in place; (n,) rows filled in."""
    if fs.reference_cutoff_hz is None:
        return np.zeros(len(fit_pos), bool)
    interp = lowpass_inplace(fit_pos, rate_hz, fs.reference_cutoff_hz, order=fs.order,
                             max_gap_s=fs.max_gap_s)  # fmt: skip
    return np.asarray(interp.any(axis=1))


def _filled_rows(
    finite: np.ndarray,
    invalid: np.ndarray,
    refs: list[int],
    sel: list[int] | None,
    rate_hz: float,
    fs: FilterSettings,
) -> np.ndarray:
    """(n,) bool: frames in which the filters after the correction fill a gap, found
    from the tracked samples ``finite`` (n, ch) alone (the blocks are not filtered yet)."""
    n, ch = finite.shape
    out = np.zeros(n, bool)
    groups = _filter_groups(refs, sel, ch, fs)
    chans = sorted(c for g, _ in groups for c in g)
    if not chans:
        return out
    ok = finite[:, chans] & ~invalid[:, None]  # the correction refuses these frames first
    for _, a, b in short_holes(ok, int(round(fs.max_gap_s * rate_hz))).tolist():
        out[a:b] = True
    return out


def plan_correction(
    recording: Recording,
    ref_channels: Sequence[int],
    reference_pose: ReferencePose,
    *,
    occlusal: OcclusalFrame | None = None,
    filters: FilterSettings | None = None,
    max_residual_mm: float | None = DEFAULT_MAX_RESIDUAL_MM,
    rotate_angles: bool = True,
    channels: Sequence[int] | None = None,
) -> CorrectionPlan:
    """Fit a whole trial's head motion; the plan then yields the corrected trial.

    Parameters and the meaning of the result as for
    :func:`~emacap.calibration.headcorr.correct_recording`, which is
    ``plan_correction(...).to_recording()``.

    Raises
    ------
    CalibrationError
        The recording is already head-corrected, or not a single frame could be
        corrected (the message gives the cause).
    """
    if recording.info.frame.head_corrected:
        raise CalibrationError(
            f"recording: already in the {recording.info.frame.value} frame; "
            "head correction needs device-frame data"
        )
    fs = filters or FilterSettings()
    rate = recording.rate_hz
    frames = recording.frames
    refs = check_refs(ref_channels, len(reference_pose.positions), frames.n_channels)
    sel = selection(channels, frames.n_channels)
    fit_pos = np.array(frames.positions[:, refs], np.float32)
    ref_filled = _lowpass_refs(fit_pos, rate, fs)
    # Fitting onto the pose as seen in the output frame yields the composed motion
    # directly (the least-squares fit is equivariant under rigid maps of its target).
    target = reference_pose.positions
    if occlusal is not None:
        target = occlusal.transform.apply(target)
    rot, trans, ok = fit_motion(fit_pos, target, max_residual_mm)
    invalid = ~ok
    cause = (invalid_cause(fit_pos, invalid, refs, reference_pose, max_residual_mm)
             if invalid.any() else None)  # fmt: skip
    if len(invalid) and invalid.all():
        raise CalibrationError(
            f"no frame could be head-corrected: {cause}; "
            "check ref_channels and the reference recording"
        )
    del fit_pos
    finite = tracked(frames.positions)
    filled = (_filled_rows(finite, invalid, refs, sel, rate, fs) | ref_filled) & ~invalid
    frame = CoordinateFrame.HEAD if occlusal is None else CoordinateFrame.parse(occlusal.mode)
    calibration = {
        "frame": frame.value,
        "references": [recording.layout.names[c] for c in refs],
        "ref_channels": [c + 1 for c in refs],
        "reference_pose": reference_pose.to_dict(),
        "occlusal": None if occlusal is None else occlusal.to_dict(),
        "filters": fs.to_dict(),
        "max_residual_mm": max_residual_mm,
        "head_invalid_frames": int(invalid.sum()),
        "corrected_fraction": float(1.0 - invalid.mean()) if len(invalid) else 1.0,
        "head_invalid_cause": cause,
        "interpolated_frames": int(filled.sum()),
    }
    step = {
        "references": calibration["references"],
        "ref_channels": calibration["ref_channels"],
        "reference": reference_pose.source,
        "frame": frame.value,
        "filters": calibration["filters"],
        "max_residual_mm": max_residual_mm,
        "rotate_angles": rotate_angles,
        **({} if sel is None else {"channels": [c + 1 for c in sel]}),  # the rest left NaN
    }
    info = recording.info.replace(frame=frame, calibration=calibration)
    # The frame and the record live in info; stale copies in the verbatim metadata would contradict it.
    meta = {k: v for k, v in recording.metadata.items() if k not in ("frame", "calibration")}
    return CorrectionPlan(recording, refs, sel, rot, trans, invalid, filled, fs, rotate_angles,
                          info.with_step("head_correct", step), meta, finite,
                          _overlap(rate, fs))  # fmt: skip


#: Frames re-fitted to explain why frames were not correctable (bounded, so a
#: failing hour-long file costs no more than a short one).
_CAUSE_SAMPLE = 20000


def invalid_cause(
    fit_positions: np.ndarray,
    invalid: np.ndarray,
    ref_channels: Sequence[int],
    reference_pose: ReferencePose,
    max_residual_mm: float | None,
) -> str:
    """Why the ``invalid`` frames could not be head-corrected, in one phrase.

    Parameters
    ----------
    fit_positions : (n, k, 3) float
        The reference positions the fit saw, mm, device frame (NaN: untracked).
    invalid : (n,) bool
        Frames that were not corrected.
    ref_channels : sequence of int
        0-based channels of the ``k`` references (named 1-based in the text).
    reference_pose : ReferencePose
    max_residual_mm : float or None
        The residual limit the fit used.

    Returns
    -------
    str
        E.g. ``"reference Ch12 untracked in 99.9% of frames"`` or ``"references
        Ch11, Ch12, Ch13 are not rigid: median fit residual 14 mm >
        max_residual_mm 1.5 mm"``.
    """
    names = channel_names(ref_channels)
    bad = np.flatnonzero(invalid)
    seen = np.isfinite(fit_positions[bad]).all(axis=2)  # (m, k)
    short = seen.sum(axis=1) < 3
    if short.mean() >= 0.5:
        n = len(invalid)
        lost = 100.0 * (n - np.isfinite(fit_positions).all(axis=2).sum(axis=0)) / n
        lost = np.floor(lost * 10 + 1e-9) / 10  # 99.96% must not read as 100.0%
        worst = [
            f"{names[i]} untracked in {lost[i]:.1f}%" for i in np.argsort(-lost) if lost[i] > 0
        ]
        return f"fewer than 3 references tracked: {', '.join(worst[:3])} of frames"
    full = bad[~short]
    sample = full[:: max(1, len(full) // _CAUSE_SAMPLE)]
    fit = fit_rigid(fit_positions[sample], reference_pose.positions, max_residual_mm=None)
    resid = fit.residual_mm[np.isfinite(fit.residual_mm)]
    if max_residual_mm is not None and len(resid) and np.median(resid) > max_residual_mm:
        return (
            f"references {', '.join(names)} are not rigid with the reference pose: median fit "
            f"residual {np.median(resid):.3g} mm > max_residual_mm {max_residual_mm:g} mm"
        )
    return (
        f"the tracked references ({', '.join(names)}) are collinear or their rotation is "
        "not unique in those frames"
    )
