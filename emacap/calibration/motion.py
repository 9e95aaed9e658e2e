"""Per-frame rigid motions: fitted from the reference sensors, applied to every sensor.

:func:`fit_motion` fits each frame's references onto a target pose
(:func:`~emacap.calibration.rigid.fit_rigid`) and keeps the motions as float32;
:func:`moved_frames` maps positions (mm) and coil orientations (phi, theta,
degrees) through them. Both work a bounded block of frames at a time, so the
temporaries stay in cache and memory does not grow with the trial. Frames are
whatever the caller's are: the motion maps the input frame (device) into the
target's (reference or occlusal).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..errors import UsageError
from ..model import FrameBlock, FrameFlag
from .fastmath import atan2_f32
from .rigid import CHUNK, fit_rigid

__all__ = [
    "check_refs",
    "fit_motion",
    "moved_frames",
    "rotate_angles",
    "selection",
    "transform_positions",
]

_DEG = np.float32(np.pi / 180)
_RAD = np.float32(180 / np.pi)
#: Frames per block when applying the motion: the ~10 float32 temporaries of the
#: coil-angle rotation (128 KiB each for 16 channels) stay in L2 cache.
_BLOCK = 2048


def selection(channels: Sequence[int] | None, n_channels: int) -> list[int] | None:
    """The sorted 0-based channels asked for, or None for all of them."""
    if channels is None:
        return None
    sel = sorted({int(c) for c in channels})
    bad = [c for c in sel if not 0 <= c < n_channels]
    if bad:
        raise UsageError(f"channels: channel {bad[0] + 1} out of range 1..{n_channels}")
    return None if len(sel) == n_channels else sel


def check_refs(ref_channels: Sequence[int], n_pose: int, n_channels: int) -> list[int]:
    """``ref_channels`` as a list, checked against a pose of ``n_pose`` references
    and frames of ``n_channels`` channels (one-line :class:`UsageError`)."""
    refs = [int(c) for c in ref_channels]
    if len(refs) != n_pose:
        raise UsageError(
            f"ref_channels: {len(refs)} channels, but the reference pose has {n_pose} references"
        )
    for c in refs:
        if not 0 <= c < n_channels:
            raise UsageError(f"ref_channels: channel {c + 1} out of range 1..{n_channels}")
    return refs


def fit_motion(
    src: np.ndarray,
    target: np.ndarray,
    max_residual_mm: float | None,
    chunk: int = CHUNK,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-frame rigid fits of ``src`` (n, k, 3) mm onto ``target`` (k, 3) mm.

    Returns
    -------
    rotation : (n, 3, 3) float32
        Identity where the fit is not ok.
    translation : (n, 3) float32
        mm, in the target's frame.
    ok : (n,) bool
        The fit is unique and within ``max_residual_mm`` (see :func:`fit_rigid`).
    """
    n = len(src)
    rot = np.empty((n, 3, 3), np.float32)
    trans = np.empty((n, 3), np.float32)
    ok = np.empty(n, bool)
    for a in range(0, n, chunk):
        b = min(a + chunk, n)
        fit = fit_rigid(src[a:b], target, max_residual_mm=max_residual_mm, chunk=chunk)
        rot[a:b] = fit.rotation
        trans[a:b] = fit.translation
        ok[a:b] = fit.ok
    return rot, trans, ok


def transform_positions(
    positions: np.ndarray,
    rot: np.ndarray,
    trans: np.ndarray,
    sel: list[int] | None,
    out: np.ndarray,
) -> None:
    """``out = rot @ positions + trans`` per frame, a cache-sized block at a time.

    Parameters
    ----------
    positions : (m, ch, 3) float32
        mm, input frame (a memory map is fine: only the channels ``sel`` are read).
    rot, trans : (m, 3, 3), (m, 3) float32
        From :func:`fit_motion`.
    sel : list of int or None
        0-based channels to map (None: all); ``out`` holds only these.
    out : (m, len(sel), 3) float32
        Receives the positions, mm, output frame.
    """
    for a in range(0, len(positions), _BLOCK):
        b = min(a + _BLOCK, len(positions))
        pos = positions[a:b] if sel is None else positions[a:b, sel]
        _transform_block(pos, rot[a:b], trans[a:b], out[a:b])


def moved_frames(
    frames: FrameBlock,
    rot: np.ndarray,
    trans: np.ndarray,
    invalid: np.ndarray,
    sel: list[int] | None,
    rotate: bool,
    positions: np.ndarray | None = None,
    angles_out: np.ndarray | None = None,
) -> FrameBlock:
    """``frames`` mapped through per-frame motions into the output frame.

    ``positions`` (m, ch, 3) float32, mm, output frame: already mapped (and
    filtered) by the caller; default: mapped here. With ``rotate`` the coil angles
    are rotated too (only ``sel``'s, the others NaN), else kept; into
    ``angles_out`` (m, ch, 2) float32 if given (a view of the caller's output),
    else into a new array (or, unrotated, a view of the input). Frames
    ``invalid`` (m,) bool get NaN positions and angles and
    :attr:`FrameFlag.HEAD_INVALID`; channels outside ``sel`` (0-based, None: all)
    have NaN positions. The input is never written (it may be a memory map).
    """
    m, ch = len(frames), frames.n_channels
    pos = positions
    if pos is None:
        pos = np.empty((m, ch, 3), np.float32) if sel is None else np.full((m, ch, 3), np.nan,
                                                                          np.float32)  # fmt: skip
        part = pos if sel is None else np.empty((m, len(sel), 3), np.float32)
        transform_positions(frames.positions, rot, trans, sel, part)
        if sel is not None:
            pos[:, sel] = part
    ang = np.empty((m, ch, 2), np.float32) if angles_out is None else angles_out
    if not rotate:
        if angles_out is None:
            ang = frames.angles
        else:
            ang[:] = frames.angles
    elif sel is None:
        rotate_angles(frames.angles, rot, ang)
    else:
        ang[:] = np.nan
        turned = np.empty((m, len(sel), 2), np.float32)
        rotate_angles(frames.angles[:, sel], rot, turned)
        ang[:, sel] = turned
    flags = frames.flags.copy()
    if invalid.any():
        if ang is frames.angles:
            ang = ang.copy()  # never write NaN into the caller's (maybe memory-mapped) input
        pos[invalid] = np.nan
        ang[invalid] = np.nan
        flags[invalid] |= np.uint16(FrameFlag.HEAD_INVALID)
    return FrameBlock(frames.seq, frames.device_time_ns, frames.host_time_ns, pos, ang,
                      frames.rms, flags, frames.extra)  # fmt: skip


def _rotate_rows(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, rot: np.ndarray, tmp: np.ndarray
) -> list[np.ndarray]:
    """``rot @ (x, y, z)`` for (m, ch) coordinate arrays and (m, 3, 3) rotations.

    Explicit products with per-frame (m, 1) coefficients: cheaper than a batched
    matmul of (ch, 3) by (3, 3), no stacking or strided broadcasting, and no BLAS.
    """
    out = []
    for i in range(3):
        vi = np.multiply(x, rot[:, i, 0, None])
        vi += np.multiply(y, rot[:, i, 1, None], out=tmp)
        vi += np.multiply(z, rot[:, i, 2, None], out=tmp)
        out.append(vi)
    return out


def _transform_block(pos: np.ndarray, rot: np.ndarray, trans: np.ndarray, out: np.ndarray) -> None:
    """``out = rot @ pos + trans`` per frame: (m, ch, 3) float32 mm, (m, 3, 3), (m, 3)."""
    x, y, z = (np.ascontiguousarray(pos[..., i]) for i in range(3))
    for i, vi in enumerate(_rotate_rows(x, y, z, rot, np.empty_like(x))):
        vi += trans[:, i, None]
        out[..., i] = vi


def rotate_angles(angles: np.ndarray, rot: np.ndarray, out: np.ndarray) -> None:
    """Rotate coil axes given as (phi azimuth, theta elevation) degrees.

    Parameters
    ----------
    angles : (n, ch, 2) float32
        Degrees, in the input frame.
    rot : (n, 3, 3) float32
        Per-frame rotation into the output frame.
    out : (n, ch, 2) float32
        Receives the rotated (phi, theta), degrees; phi in [-180, 180],
        theta in [-90, 90]. NaN in, NaN out.
    """
    for a in range(0, len(angles), _BLOCK):
        _rotate_angle_block(angles[a : a + _BLOCK], rot[a : a + _BLOCK], out[a : a + _BLOCK])


def _rotate_angle_block(angles: np.ndarray, rot: np.ndarray, out: np.ndarray) -> None:
    phi = np.multiply(angles[..., 0], _DEG)
    theta = np.multiply(angles[..., 1], _DEG)
    ct = np.cos(theta)
    uz = np.sin(theta, out=theta)
    ux = np.cos(phi)
    ux *= ct
    uy = np.sin(phi, out=phi)
    uy *= ct
    tmp = ct
    vx, vy, vz = _rotate_rows(ux, uy, uz, rot, tmp)
    horiz = np.multiply(vx, vx, out=ux)
    horiz += np.multiply(vy, vy, out=tmp)
    np.sqrt(horiz, out=horiz)
    # Elevation as atan2(vz, |(vx, vy)|): unlike arcsin(vz) it keeps its
    # precision near ±90°, and it needs only the one fast inverse function.
    out[..., 0] = atan2_f32(vy, vx, out=vx)
    out[..., 1] = atan2_f32(vz, horiz, out=vz)
    out *= _RAD
