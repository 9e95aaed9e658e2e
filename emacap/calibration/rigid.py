"""The rigid-fit kernel: the best rotation and translation between point sets.

For each frame the best rotation in the least-squares sense (Kabsch's problem)
is found with Horn's unit-quaternion formulation, evaluated for whole blocks of
frames at once: the largest eigenvalue of Horn's 4×4 key matrix comes from
Newton's method on its characteristic polynomial (Theobald's QCP), the
eigenvector from the adjugate of ``K - λI``. Its optimum is the one the SVD
solution reaches with the reflection fix (``R = V diag(1, 1, sign det(VUᵀ)) Uᵀ``):
a unit quaternion always yields a proper rotation, so no reflection can come
out. :func:`kabsch_svd` is the plain SVD solution, kept as the reference the
tests and benchmarks check the fast path against.

A fit is not ``ok`` when fewer than 3 points are tracked, when the tracked
points are collinear in the target, when the fit residual exceeds
``max_residual_mm``, or when the optimal rotation is not unique. Positions are
in mm, in whatever frame the caller's points are; nothing here knows about
recordings or sensors.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import CalibrationError, UsageError

__all__ = [
    "RigidTransform",
    "RigidFit",
    "fit_rigid",
    "kabsch_svd",
    "check_spread",
    "DEFAULT_MIN_SPREAD_MM",
    "DEFAULT_MAX_RESIDUAL_MM",
    "CHUNK",
]

#: References closer than this (rms distance from their common line, mm) are degenerate.
DEFAULT_MIN_SPREAD_MM = 2.0
#: A frame whose references fit the pose worse than this (rms, mm) is flagged invalid.
DEFAULT_MAX_RESIDUAL_MM = 1.5
#: Frames per vectorized block of the fit (keeps the work in cache).
CHUNK = 8192


@dataclass(frozen=True)
class RigidTransform:
    """``x_out = rotation @ x_in + translation``, positions in mm.

    Attributes
    ----------
    rotation : (3, 3) float64
        Proper rotation matrix.
    translation : (3,) float64
        mm.
    """

    rotation: np.ndarray
    translation: np.ndarray

    def __post_init__(self) -> None:
        r = np.asarray(self.rotation, np.float64)
        t = np.asarray(self.translation, np.float64)
        if r.shape != (3, 3) or t.shape != (3,):
            raise UsageError(f"RigidTransform: shapes {r.shape}, {t.shape}, expected (3, 3), (3,)")
        if not (np.isfinite(r).all() and np.isfinite(t).all()):
            raise CalibrationError("rigid transform has NaN or infinite values")
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise CalibrationError("rigid transform: matrix is not a proper rotation")
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "translation", t)

    @classmethod
    def identity(cls) -> RigidTransform:
        return cls(np.eye(3), np.zeros(3))

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform ``(..., 3)`` points (mm); returns float64."""
        return np.asarray(points, np.float64) @ self.rotation.T + self.translation

    def inverse(self) -> RigidTransform:
        return RigidTransform(self.rotation.T, -self.rotation.T @ self.translation)

    def to_dict(self) -> dict[str, Any]:
        return {"rotation": self.rotation.tolist(), "translation_mm": self.translation.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RigidTransform:
        return cls(np.array(d["rotation"], np.float64), np.array(d["translation_mm"], np.float64))


@dataclass(eq=False)
class RigidFit:
    """Per-frame rigid fits ``dst ≈ rotation @ src + translation``.

    Attributes
    ----------
    rotation : (n, 3, 3) float64
        Identity where ``ok`` is False.
    translation : (n, 3) float64
        mm; zero where ``ok`` is False.
    residual_mm : (n,) float64
        Weighted rms distance of the fitted points, mm (NaN where fewer than 3).
    ok : (n,) bool
        The fit is unique and trustworthy (see the module docstring).
    """

    rotation: np.ndarray
    translation: np.ndarray
    residual_mm: np.ndarray
    ok: np.ndarray


# --------------------------------------------------------------------------
# geometry checks


def check_spread(
    points: np.ndarray,
    what: str,
    min_spread_mm: float = DEFAULT_MIN_SPREAD_MM,
    names: Sequence[str] | None = None,
) -> None:
    """Raise :class:`CalibrationError` unless ``points`` (m, 3) span a plane.

    The spread is the rms distance of the points from their best-fit line, mm:
    zero for coincident or collinear points, which leave a rotation undefined.
    ``names`` (one per point, e.g. ``"Ch11"``) name the sensors in the message,
    e.g. which two coincide.
    """
    p = np.asarray(points, np.float64)
    if not np.isfinite(p).all():
        raise CalibrationError(f"{what}: positions contain NaN")
    if len(p) < 3:
        raise CalibrationError(f"{what}: {len(p)} points, at least 3 needed for a rigid frame")
    s = np.linalg.svd(p - p.mean(axis=0), compute_uv=False) / np.sqrt(len(p))
    if s[0] < min_spread_mm:
        raise CalibrationError(
            f"{what}: sensors are coincident (spread {s[0]:.3g} mm < {min_spread_mm} mm); "
            "no rotation can be fitted"
        )
    off_line = float(np.sqrt(np.sum(s[1:] ** 2)))
    if off_line < min_spread_mm:
        i, j = np.triu_indices(len(p), 1)
        dist = np.linalg.norm(p[i] - p[j], axis=1)
        k = int(np.argmin(dist))
        pair = f"{names[i[k]]} and {names[j[k]]}" if names else f"{i[k] + 1} and {j[k] + 1}"
        why = (
            f"sensors {pair} coincide ({dist[k]:.3g} mm apart), so all lie on one line"
            if dist[k] < min_spread_mm
            else f"sensors are collinear ({off_line:.3g} mm off their common line "
            f"< {min_spread_mm} mm)"
        )
        raise CalibrationError(f"{what}: {why}; the rotation about that line is undefined")


def _degenerate_patterns(dst: np.ndarray, mask: np.ndarray, min_spread_mm: float) -> np.ndarray:
    """(n,) bool: the frame's tracked subset of ``dst`` is collinear, for the subsets
    of 3 or more points short of all of them (fewer points, and the whole of ``dst``,
    the caller judges)."""
    k = dst.shape[0]
    code = mask.astype(np.int64) @ (np.int64(1) << np.arange(k, dtype=np.int64))
    bad = np.zeros(len(mask), bool)
    for c in np.unique(code).tolist():
        if c.bit_count() < 3 or c == (1 << k) - 1:
            continue
        sub = dst[[(c >> i) & 1 == 1 for i in range(k)]]
        try:
            check_spread(sub, "references", min_spread_mm)
        except CalibrationError:
            bad[code == c] = True
    return bad


# --------------------------------------------------------------------------
# rigid fits


def kabsch_svd(
    src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Reference solution of ``dst ≈ R @ src + t`` by SVD, with the reflection fix.

    Parameters
    ----------
    src, dst : (n, k, 3) float
        Corresponding points, mm (``dst`` may be ``(k, 3)``, shared by all frames).
    weights : (n, k) float, optional
        Per-point weights (0 drops a point). Default: all ones.

    Returns
    -------
    rotation : (n, 3, 3) float64
    translation : (n, 3) float64
        mm.
    """
    src = np.asarray(src, np.float64)
    dst = np.broadcast_to(np.asarray(dst, np.float64), src.shape)
    w = np.ones(src.shape[:2]) if weights is None else np.asarray(weights, np.float64)
    wn = w / w.sum(axis=1, keepdims=True)
    cs = np.einsum("nk,nkd->nd", wn, src)
    cd = np.einsum("nk,nkd->nd", wn, dst)
    h = np.einsum("nk,nka,nkb->nab", w, src - cs[:, None], dst - cd[:, None])
    u, _, vt = np.linalg.svd(h)
    v = vt.transpose(0, 2, 1)
    d = np.sign(np.linalg.det(v @ u.transpose(0, 2, 1)))
    d[d == 0] = 1.0
    fix = np.ones((len(src), 3))
    fix[:, 2] = d
    rot = (v * fix[:, None, :]) @ u.transpose(0, 2, 1)
    trans = cd - np.einsum("nab,nb->na", rot, cs)
    return rot, trans


Mat = list[list[np.ndarray]]  # a small matrix of (n,) arrays: one entry per frame


def _det3(m: Mat) -> np.ndarray:
    return (
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    )


def _horn_key(s: Mat) -> Mat:
    """Horn's symmetric 4×4 key matrix from the cross-covariance ``s[a][b] = Σ src_a dst_b``."""
    (sxx, sxy, sxz), (syx, syy, syz), (szx, szy, szz) = s
    k01, k02, k03 = syz - szy, szx - sxz, sxy - syx
    k12, k13, k23 = sxy + syx, szx + sxz, syz + szy
    return [
        [sxx + syy + szz, k01, k02, k03],
        [k01, sxx - syy - szz, k12, k13],
        [k02, k12, syy - sxx - szz, k23],
        [k03, k13, k23, szz - sxx - syy],
    ]


def _minors(r: Mat) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """2×2 minors of rows 0–1 (``s``) and of rows 2–3 (``c``) of a 4×4 matrix."""
    s = [
        r[0][0] * r[1][1] - r[1][0] * r[0][1],
        r[0][0] * r[1][2] - r[1][0] * r[0][2],
        r[0][0] * r[1][3] - r[1][0] * r[0][3],
        r[0][1] * r[1][2] - r[1][1] * r[0][2],
        r[0][1] * r[1][3] - r[1][1] * r[0][3],
        r[0][2] * r[1][3] - r[1][2] * r[0][3],
    ]
    c = [
        r[2][0] * r[3][1] - r[3][0] * r[2][1],
        r[2][0] * r[3][2] - r[3][0] * r[2][2],
        r[2][0] * r[3][3] - r[3][0] * r[2][3],
        r[2][1] * r[3][2] - r[3][1] * r[2][2],
        r[2][1] * r[3][3] - r[3][1] * r[2][3],
        r[2][2] * r[3][3] - r[3][2] * r[2][3],
    ]
    return s, c


def _det4(r: Mat) -> np.ndarray:
    """Determinant of a 4×4 matrix by Laplace expansion along rows 0–1."""
    s, c = _minors(r)
    return s[0] * c[5] - s[1] * c[4] + s[2] * c[3] + s[3] * c[2] - s[4] * c[1] + s[5] * c[0]


def _adjugate(r: Mat) -> Mat:
    """Adjugate of a symmetric 4×4 matrix (itself symmetric: only 10 entries are computed)."""
    s, c = _minors(r)
    a00 = r[1][1] * c[5] - r[1][2] * c[4] + r[1][3] * c[3]
    a10 = -r[1][0] * c[5] + r[1][2] * c[2] - r[1][3] * c[1]
    a20 = r[1][0] * c[4] - r[1][1] * c[2] + r[1][3] * c[0]
    a30 = -r[1][0] * c[3] + r[1][1] * c[1] - r[1][2] * c[0]
    a11 = r[0][0] * c[5] - r[0][2] * c[2] + r[0][3] * c[1]
    a21 = -r[0][0] * c[4] + r[0][1] * c[2] - r[0][3] * c[0]
    a31 = r[0][0] * c[3] - r[0][1] * c[1] + r[0][2] * c[0]
    a22 = r[3][0] * s[4] - r[3][1] * s[2] + r[3][3] * s[0]
    a32 = -r[3][0] * s[3] + r[3][1] * s[1] - r[3][2] * s[0]
    a33 = r[2][0] * s[3] - r[2][1] * s[1] + r[2][2] * s[0]
    return [
        [a00, a10, a20, a30],
        [a10, a11, a21, a31],
        [a20, a21, a22, a32],
        [a30, a31, a32, a33],
    ]


def _largest_diagonal_column(m: Mat) -> tuple[list[np.ndarray], np.ndarray]:
    """Per frame, the column of ``m`` whose diagonal entry is largest in magnitude, and that magnitude.

    Selected by arithmetic (``q + take·(col - q)``): masked selections of
    per-frame arrays cost several times more.
    """
    q = [m[i][0] for i in range(4)]
    best = np.abs(m[0][0])
    for c in range(1, 4):
        d = np.abs(m[c][c])
        take = (d > best).astype(np.float64)
        q = [qi + take * (m[i][c] - qi) for i, qi in enumerate(q)]
        np.maximum(best, d, out=best)
    return q, best


def _quat_to_matrix(w: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> Mat:
    """Rotation matrices of unit quaternions ``w + xi + yj + zk``, entry by entry."""
    ww, xx, yy, zz = w * w, x * x, y * y, z * z
    xy, xz, yz = 2 * x * y, 2 * x * z, 2 * y * z
    wx, wy, wz = 2 * w * x, 2 * w * y, 2 * w * z
    return [
        [ww + xx - yy - zz, xy - wz, xz + wy],
        [xy + wz, ww - xx + yy - zz, yz - wx],
        [xz - wy, yz + wx, ww - xx - yy + zz],
    ]


def _largest_root(c2: np.ndarray, c1: np.ndarray, c0: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """Largest root of λ⁴ + c2 λ² + c1 λ + c0 by Newton's method from the upper bound ``lam``.

    Frames whose step fell below the tolerance leave the iteration (once at least
    half have): the few without a unique fit (double roots, fewer than 3 tracked
    references) converge slowly or never, and must not keep all the others going.
    """
    tol = 1e-13 * max(float(np.fmax.reduce(lam, initial=0.0)), 1e-300)  # NaN: no fit
    at = np.arange(len(lam))
    x, a2, a1, a0 = lam, c2, c1, c0
    for _ in range(60):
        l2 = x * x
        p = (l2 + a2) * l2 + a1 * x + a0
        dp = (4.0 * l2 + 2.0 * a2) * x + a1
        step = np.divide(p, dp, out=np.zeros_like(x), where=dp != 0)
        x = x - step
        moving = np.abs(step) > tol  # NaN (no fit) counts as settled
        if not moving.any():
            break
        if moving.mean() < 0.5:
            lam[at] = x
            at, x, a2, a1, a0 = at[moving], x[moving], a2[moving], a1[moving], a0[moving]
    lam[at] = x
    return lam


def _fit_chunk(
    sc: np.ndarray, wt: np.ndarray, dst: np.ndarray
) -> tuple[Mat, list[np.ndarray], np.ndarray, np.ndarray]:
    """QCP fit of one chunk in coordinate-major layout, so every step is a
    contiguous element-wise operation over the frames.

    Parameters
    ----------
    sc : (3, k, n) float64
        Source points, zero where untracked.
    wt : (k, n) float64
        1 where tracked, 0 where not.
    dst : (k, 3) float64
        Target points.

    Returns
    -------
    rotation : 3×3 list of (n,) arrays
    translation : 3 (n,) arrays
    residual : (n,)
    unique : (n,) bool
    """
    wsum = wt.sum(axis=0)
    safe = np.where(wsum > 0, wsum, 1.0)
    cs = (sc * wt).sum(axis=1) / safe
    dcol = dst.T[:, :, None]
    cd = (dcol * wt).sum(axis=1) / safe
    a = (sc - cs[:, None]) * wt
    b = (dcol - cd[:, None]) * wt  # w is 0/1, so w² = w in the sums below
    s = [[(a[i] * b[j]).sum(axis=0) for j in range(3)] for i in range(3)]
    g = (a * a).sum(axis=(0, 1)) + (b * b).sum(axis=(0, 1))
    key = _horn_key(s)
    # Characteristic polynomial of the traceless key matrix: λ⁴ + c2 λ² + c1 λ + c0.
    c2 = -2.0 * sum(s[i][j] * s[i][j] for i in range(3) for j in range(3))
    c1 = -8.0 * _det3(s)
    c0 = _det4(key)
    # Half the summed squared norms bounds the largest eigenvalue from above. Frames
    # with fewer than 3 points get no fit (fit_rigid discards them), so no iterations.
    lam = _largest_root(c2, c1, c0, np.where(wsum >= 3, 0.5 * g, np.nan))
    shifted = [[key[i][j] - lam if i == j else key[i][j] for j in range(4)] for i in range(4)]
    # adj(K - λ₁I) = Π(λⱼ - λ₁) v vᵀ: the column with the largest diagonal entry is the
    # best-conditioned multiple of the eigenvector v (the optimal quaternion).
    q, diag = _largest_diagonal_column(_adjugate(shifted))
    qn = np.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    unique = diag > 1e-10 * np.maximum(lam, 1e-300) ** 3
    qn[qn == 0] = 1.0
    rot = _quat_to_matrix(*(qi / qn for qi in q))
    trans = [cd[i] - (rot[i][0] * cs[0] + rot[i][1] * cs[1] + rot[i][2] * cs[2]) for i in range(3)]
    resid = np.sqrt(np.maximum(g - 2.0 * lam, 0.0) / safe)
    return rot, trans, resid, unique


def fit_rigid(
    src: np.ndarray,
    dst: np.ndarray,
    *,
    max_residual_mm: float | None = DEFAULT_MAX_RESIDUAL_MM,
    min_spread_mm: float = DEFAULT_MIN_SPREAD_MM,
    chunk: int = CHUNK,
) -> RigidFit:
    """Best rigid motion carrying each frame's ``src`` points onto ``dst``.

    Parameters
    ----------
    src : (n, k, 3) float
        Points per frame, mm, any frame; NaN marks an untracked point, which is
        left out of that frame's fit.
    dst : (k, 3) float
        Target points (the reference pose), mm. Must be finite and span a plane.
    max_residual_mm : float or None
        Frames fitting worse than this (rms, mm) are not ``ok``. ``None``: no limit.
    min_spread_mm : float
        Tracked subsets of ``dst`` closer than this to a line are not ``ok``.
    chunk : int
        Frames per vectorized block (keeps the work in cache).

    Returns
    -------
    RigidFit
        ``dst ≈ rotation @ src + translation`` per frame.
    """
    src = np.asarray(src)
    dst = np.asarray(dst, np.float64)
    if src.ndim != 3 or src.shape[2] != 3 or dst.shape != (src.shape[1], 3):
        raise UsageError(f"fit_rigid: shapes {src.shape}, {dst.shape}; expected (n, k, 3), (k, 3)")
    check_spread(dst, "reference pose", min_spread_mm)
    n, k, _ = src.shape
    if k > 62:
        raise UsageError(f"fit_rigid: {k} points per frame, at most 62")
    mask = np.empty((n, k), bool)
    rot = np.empty((n, 3, 3))
    trans = np.empty((n, 3))
    resid = np.empty(n)
    ok = np.empty(n, bool)
    for a in range(0, n, chunk):
        b = min(a + chunk, n)
        sc = np.ascontiguousarray(src[a:b].transpose(2, 1, 0), dtype=np.float64)
        m = np.asarray(np.isfinite(sc).all(axis=0))
        if not m.all():
            sc[:, ~m] = 0.0
        mask[a:b] = m.T
        r, t, resid[a:b], ok[a:b] = _fit_chunk(sc, m.astype(np.float64), dst)
        for i in range(3):
            trans[a:b, i] = t[i]
            for j in range(3):
                rot[a:b, i, j] = r[i][j]
    enough = mask.sum(axis=1) >= 3
    ok &= enough
    if n and not mask.all():
        ok &= ~_degenerate_patterns(dst, mask, min_spread_mm)
    resid[~enough] = np.nan
    if max_residual_mm is not None:
        ok &= resid <= max_residual_mm
    rot[~ok] = np.eye(3)
    trans[~ok] = 0.0
    return RigidFit(rot, trans, resid, ok)
