"""Single-precision inverse trigonometry fast enough for every coil of every frame.

numpy's ``float32`` ``arctan2`` is not vectorized on this class of machine
(about 34 ns per value against 0.2 ns for a multiply), and rotating the coil
orientations of a 16-channel trial needs two inverse trig calls per sensor and
frame. :func:`atan2_f32` evaluates the same function with a polynomial and
branch-free fix-ups, all in SIMD-friendly element-wise numpy operations.
"""

from __future__ import annotations

import numpy as np

__all__ = ["atan2_f32", "ATAN2_MAX_ERROR_RAD"]

# atan(t) ≈ t·P(t²) on 0 ≤ t ≤ 1, near-minimax (iteratively reweighted least
# squares) for the absolute error; max 1.3e-7 rad evaluated in float32, the
# size of float32 rounding at π/4.
_ATAN_COEFFS = np.array(
    [
        0.9999993355709969,
        -0.3332986075349623,
        0.19946565280718706,
        -0.1390862760340843,
        0.0964219211800201,
        -0.05591225256572026,
        0.02186290435480555,
        -0.004054551848813814,
    ],
    np.float32,
)
#: Largest difference from the exact atan2 over all inputs (rad), as measured by the tests.
ATAN2_MAX_ERROR_RAD = 4e-7
_TINY = np.finfo(np.float32).smallest_subnormal
_HALF_PI = np.float32(np.pi / 2)
_PI = np.float32(np.pi)
_SIGN_BIT = np.uint32(0x80000000)


def atan2_f32(y: np.ndarray, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``numpy.arctan2(y, x)`` for float32, within :data:`ATAN2_MAX_ERROR_RAD`.

    Parameters
    ----------
    y, x : float32 arrays of the same shape
        Any finite values; NaN propagates. Signed zeros and negative ``x`` give
        numpy's results exactly (``atan2(±0, -0) = ±π``, ``atan2(±0, +0) = ±0``,
        ``atan2(y≠0, ±0) = ±π/2``). Infinities are outside the domain: one
        infinite argument is handled, both infinite give NaN (numpy: ±π/4, ±3π/4).
    out : float32 array, optional
        Where to write the result (may be ``y`` or ``x``).

    Returns
    -------
    float32 array
        Angle of the point ``(x, y)`` in radians, in ``[-π, π]``.
    """
    y = np.asarray(y, np.float32)
    x = np.asarray(x, np.float32)
    ax = np.abs(x)
    ay = np.abs(y)
    # Branch-free selections (masked numpy operations are slow on random masks):
    # a 0/1 factor c turns r into π/2 - r or π - r by r + c·(const - 2r).
    swap = np.greater(ay, ax).astype(np.float32)
    negx = np.signbit(x).astype(np.float32)
    sign = y.view(np.uint32) & _SIGN_BIT
    mx = np.maximum(ax, ay)
    t = np.minimum(ax, ay, out=ay)
    np.maximum(mx, _TINY, out=mx)  # 0/0 → 0, not NaN; nonzero values are untouched
    t /= mx
    s = np.multiply(t, t, out=mx)
    r = np.multiply(s, _ATAN_COEFFS[-1], out=ax)
    for k in range(len(_ATAN_COEFFS) - 2, -1, -1):
        r += _ATAN_COEFFS[k]
        r *= s if k else t
    for c, const in ((swap, _HALF_PI), (negx, _PI)):
        corr = np.multiply(r, np.float32(-2.0), out=s)
        corr += const
        corr *= c
        r += corr
    if out is None:
        out = r
    else:
        np.copyto(out, r)
    # r ≥ 0 here (or NaN), so or-ing in y's sign bit is copysign(r, y).
    out.view(np.uint32)[...] |= sign
    return out
