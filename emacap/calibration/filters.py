"""NaN-aware zero-phase low-pass filtering of sensor trajectories.

EMA trajectories have holes: a sensor that the device cannot track in a frame
has NaN coordinates. :func:`lowpass` first bridges short holes (up to
``max_gap_s``, 50 ms by default) with local least-squares cubics through the
neighbouring samples, all holes at once, then runs a zero-phase Butterworth
filter (the result of ``scipy.signal.sosfiltfilt``) over every finite stretch on
its own. Longer holes stay NaN, so the filter never invents a trajectory across a
real tracking loss, and nothing leaks across them.

The filter is evaluated as block matrix products (:class:`_BlockFilter`) rather
than sample by sample, and the many short stretches of a trial with bursts of
dropouts side by side (:func:`_filtfilt_short`): 2.4 times faster than
``sosfiltfilt`` on 15 minutes of 13 tracked sensors, 2.1 times on the same with
100 long holes in each sensor (1 300 stretches; ``sosfiltfilt`` spends about
0.5 ms of bookkeeping on each).
"""

from __future__ import annotations

from collections.abc import Sequence
from contextlib import nullcontext
from dataclasses import asdict, dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from scipy.signal import butter, sosfilt, sosfilt_zi

from ..errors import UsageError
from .blas import one_blas_thread

__all__ = [
    "FilterSettings",
    "lowpass",
    "lowpass_inplace",
    "fill_short_gaps",
    "finite_runs",
    "short_holes",
    "tracked",
]


@dataclass(frozen=True)
class FilterSettings:
    """Low-pass settings of a head-correction run; stored in the output's metadata.

    Attributes
    ----------
    articulator_cutoff_hz : float or None
        -3 dB cut-off for articulators (and every non-reference channel), Hz.
        ``None`` leaves them unfiltered.
    reference_cutoff_hz : float or None
        Cut-off for the reference sensors before the rigid fit, Hz. Head motion is
        slow, so a low cut-off removes most of the noise the fit would otherwise
        spread over every articulator.
    order : int
        Butterworth order of the single pass; ``sosfiltfilt`` runs it forward and
        backward, so the effective magnitude response is squared (order doubles).
    max_gap_s : float
        Longest NaN hole bridged (:func:`fill_short_gaps`), seconds.
    """

    articulator_cutoff_hz: float | None = 20.0
    reference_cutoff_hz: float | None = 5.0
    order: int = 4
    max_gap_s: float = 0.05

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["method"] = (
            "butterworth forward-backward (zero-phase, as sosfiltfilt), local cubic gap fill"
        )
        return d

    @classmethod
    def none(cls) -> FilterSettings:
        """No filtering at all (gaps are not filled either)."""
        return cls(articulator_cutoff_hz=None, reference_cutoff_hz=None, max_gap_s=0.0)


def tracked(positions: np.ndarray) -> np.ndarray:
    """(n, ch) bool: x, y and z all finite, for (n, ch, 3) positions.

    The same as ``np.isfinite(positions).all(axis=2)``, several times faster: a
    sum of the three coordinates is finite exactly when all three are, unless
    huge finite values overflow, and those rows are checked one by one. The sums
    are formed :data:`_ROWS` frames at a time, so the temporary stays small.
    """
    p = np.asarray(positions)
    ok = np.empty(p.shape[:-1], bool)
    with np.errstate(over="ignore", invalid="ignore"):
        for a in range(0, len(p), _ROWS):
            blk = p[a : a + _ROWS]
            np.isfinite(blk[..., 0] + blk[..., 1] + blk[..., 2], out=ok[a : a + _ROWS])
    doubt = ~ok
    if doubt.any():
        ok[doubt] = np.isfinite(p[doubt]).all(axis=-1)
    return ok


#: Frames per block of :func:`tracked`'s sums (1 MiB of float32 for 16 channels).
_ROWS = 16384


def finite_runs(mask: np.ndarray) -> np.ndarray:
    """Start/stop index pairs of the runs of ``True`` in a 1-D bool mask.

    Returns
    -------
    (m, 2) int64
        ``[start, stop)`` of each run, in order.
    """
    m = np.concatenate(([False], np.asarray(mask, bool), [False]))
    edges = np.flatnonzero(m[1:] != m[:-1])
    return edges.reshape(-1, 2).astype(np.int64)


def fill_short_gaps(x: np.ndarray, max_gap: int, context: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Bridge interior NaN holes of at most ``max_gap`` samples by local cubics.

    Each hole is bridged by the least-squares cubic through up to ``context``
    tracked samples on either side of it (all holes at once, one small solve per
    hole). Least squares rather than an interpolating spline: an interpolating
    curve would follow the sensor noise at the hole's edges and overshoot inside
    it. On simulated articulation with 0.1 mm noise, six samples a side come within
    2 % (single samples) to 8 % (10-sample holes) of the rms error of a
    cross-validated smoothing spline per hole, at a thousandth of its cost. A hole
    with fewer than five tracked neighbours is bridged by a straight line.

    Parameters
    ----------
    x : (n, m) float
        Samples along axis 0; a row is one frame (pass the x, y, z of one sensor
        as the columns: they go missing together).
    max_gap : int
        Longest hole to fill, samples. Holes at the start or end are never filled
        (that would be extrapolation).
    context : int
        Tracked samples used on each side of a hole.

    Returns
    -------
    filled : (n, m) float64
        Copy of ``x`` with the short holes filled.
    filled_rows : (n,) bool
        Rows that were filled in.
    """
    out = np.array(x, dtype=np.float64, copy=True)
    ok = np.asarray(np.isfinite(out).all(axis=1))
    filled = np.zeros((len(out), 1), bool)
    _fill_holes(out[:, None], max_gap, ok[:, None], filled, context)
    return out, filled[:, 0]


def short_holes(ok: np.ndarray, max_gap: int) -> np.ndarray:
    """The holes :func:`fill_short_gaps` bridges in (n, k) bool "tracked" masks.

    Per column (series): the interior runs of ``False`` of at most ``max_gap``
    samples, in a column with at least two tracked samples. Returns (h, 3) int64
    rows ``(column, start, stop)``, ``[start, stop)``, in column order.
    """
    n, k = ok.shape
    found = [np.zeros((0, 3), np.int64)]
    if max_gap <= 0 or n < 2:
        return found[0]
    for j in range(k):
        col = ok[:, j]
        if col.all() or np.count_nonzero(col) < 2:
            continue
        holes = finite_runs(~col)
        keep = (holes[:, 0] > 0) & (holes[:, 1] < n) & (holes[:, 1] - holes[:, 0] <= max_gap)
        if keep.any():
            found.append(np.column_stack([np.full(int(keep.sum()), j), holes[keep]]))
    return np.concatenate(found).astype(np.int64)


def _fill_holes(
    x: np.ndarray, max_gap: int, ok: np.ndarray, filled: np.ndarray, context: int = 6
) -> None:
    """:func:`fill_short_gaps` in place on ``x`` (n, k, m): k series (sensors) of m
    columns each, any float dtype or strides, whose samples ``ok`` (n, k) bool are
    finite; marks the filled samples in ``filled`` (n, k) bool. The neighbours are
    found series by series, the cubics of all holes solved in one batch."""
    holes = short_holes(ok, max_gap)
    if not len(holes):
        return
    chan, short = holes[:, 0], holes[:, 1:]
    near = np.empty((len(holes), 2 * context), np.int64)
    valid = np.empty(near.shape, bool)
    for j in np.unique(chan).tolist():
        at = chan == j
        t = np.flatnonzero(ok[:, j])
        i = np.searchsorted(t, short[at, 0])  # t[i - 1] == start - 1, t[i] == stop
        places = i[:, None] + np.arange(-context, context)  # the neighbours' places in t
        valid[at] = (places >= 0) & (places < len(t))
        near[at] = t[np.clip(places, 0, len(t) - 1)]
    for a in range(0, len(holes), _HOLE_BATCH):  # bounded temporaries, however many holes
        b = a + _HOLE_BATCH
        _bridge(x, chan[a:b], short[a:b], near[a:b], valid[a:b], filled, context)


#: Holes solved together by :func:`_bridge` (about 1 MB of temporaries).
_HOLE_BATCH = 256


def _bridge(
    x: np.ndarray,
    chan: np.ndarray,
    short: np.ndarray,
    near: np.ndarray,
    valid: np.ndarray,
    filled: np.ndarray,
    context: int,
) -> None:
    """Fill holes ``short`` (h, 2) of series ``chan`` (h,) of ``x`` from their
    neighbours ``near`` (h, 2·context) rows, of which ``valid`` are real."""
    # Local time centred on the hole and scaled to about ±1 keeps the cubic's
    # normal equations well conditioned.
    centre = (short[:, 0] + short[:, 1] - 1) / 2.0
    half = np.abs(near - centre[:, None]).max(axis=1, where=valid, initial=1.0)
    u = (near - centre[:, None]) / half[:, None]
    powers = u[..., None] ** np.arange(4)  # (h, 2·context, 4)
    w = valid.astype(np.float64)
    # Holes with too few neighbours for a cubic fit a line through the two that
    # border them (zero weight elsewhere, and a small ridge on the cubic terms).
    line = valid.sum(axis=1) < 5
    if line.any():
        w[line] = 0.0
        w[line, context - 1] = w[line, context] = 1.0
    vals = np.asarray(x[near, chan[:, None]], np.float64)  # (h, 2·context, m)
    lhs = np.einsum("hk,hka,hkb->hab", w, powers, powers)
    lhs[line, 2, 2] += 1.0
    lhs[line, 3, 3] += 1.0
    coef = np.linalg.solve(lhs, np.einsum("hk,hka,hkc->hac", w, powers, vals))
    lens = short[:, 1] - short[:, 0]
    which = np.repeat(np.arange(len(short)), lens)
    rows = np.arange(int(lens.sum())) + np.repeat(short[:, 0] - (np.cumsum(lens) - lens), lens)
    uu = (rows - centre[which]) / half[which]
    x[rows, chan[which]] = np.einsum("pa,pac->pc", uu[:, None] ** np.arange(4), coef[which])
    filled[rows, chan[which]] = True


@lru_cache(maxsize=32)
def _design(rate_hz: float, cutoff_hz: float, order: int) -> np.ndarray:
    """Butterworth low-pass sections, cached (every run of a trial asks): never modify."""
    if not rate_hz > 0:
        raise UsageError(f"rate_hz: must be positive, got {rate_hz}")
    if not 0 < cutoff_hz < rate_hz / 2:
        raise UsageError(
            f"cutoff: {cutoff_hz} Hz must lie between 0 and the Nyquist frequency {rate_hz / 2} Hz"
        )
    if order < 1:
        raise UsageError(f"order: must be >= 1, got {order}")
    # scipy's sosfilt needs writeable sections, so the cache cannot mark them read-only.
    return np.asarray(butter(order, cutoff_hz, btype="low", fs=rate_hz, output="sos"))


def _step_maps(p: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Linear maps of ``steps`` steps of the recursion ``s[j+1] = p @ s[j] + u[j]``.

    With states and inputs ordered (state component, step), for d-dimensional ``s``:
    ``inner`` (d·steps, d·steps) gives each step's start state from the inputs before
    it (zero initial state), ``end`` (d, d·steps) the state after the last step, and
    ``start`` (d·steps, d) each step's start state from the initial one.
    """
    d = len(p)
    pw = [np.eye(d)]
    for _ in range(steps):
        pw.append(p @ pw[-1])
    inner = np.zeros((d, steps, d, steps))
    end = np.zeros((d, d, steps))
    start = np.zeros((d, steps, d))
    for j in range(steps):
        start[:, j] = pw[j]
        end[:, :, j] = pw[steps - 1 - j]
        for i in range(j):
            inner[:, j, :, i] = pw[j - 1 - i]
    return inner.reshape(d * steps, d * steps), end.reshape(d, d * steps), start.reshape(-1, d)


class _BlockFilter:
    """One causal pass of an ``sos`` cascade as matrix products, in place.

    ``scipy.signal.sosfilt`` runs the recursion sample by sample (about 4 ns per
    section and sample here); this evaluates the same linear map a block at a time.
    Within a block of :attr:`L` samples the output is a lower-triangular Toeplitz
    matrix (the impulse response) times the input plus a matrix times the state at
    the block's start; the block start states follow from the blocks' inputs
    through the powers of the one-block state transition, two levels deep (:attr:`G`
    blocks to a group, up to :attr:`NG` groups to a chunk), so every step is one
    matrix product over all columns of a chunk. The states are the cascade's
    ``sosfilt`` states (``zi``), so the pass starts and ends exactly where
    ``sosfilt`` would. Samples are float32, states float64: float32 states lose
    about 1e-2 mm at cut-offs near 0.5 Hz, whose states are large.
    """

    L, G, NG = 16, 8, 32  # 16 × 8 × 32 = 4096 frames a chunk: the buffers stay in L2 cache

    def __init__(self, sos: np.ndarray) -> None:
        sections = len(sos)
        d = 2 * sections
        L = self.L
        self.sos, self.d = sos, d
        self.zi = sosfilt_zi(sos)  # (sections, 2): the steady state for a unit input
        eye = np.eye(L)
        h = sosfilt(sos, eye[0])
        forced = np.zeros((L, L))
        for i in range(L):
            forced[i, : i + 1] = h[i::-1]
        _, zf = sosfilt(sos, eye, axis=-1, zi=np.zeros((sections, L, 2)))
        inject = zf.transpose(0, 2, 1).reshape(d, L)  # block input -> state after it
        free = np.empty((L, d))  # block start state -> block output
        step = np.empty((d, d))  # block start state -> state after it
        for j in range(d):
            e = np.zeros((sections, 2))
            e.flat[j] = 1.0
            y, zf = sosfilt(sos, np.zeros(L), zi=e)
            free[:, j], step[:, j] = y, zf.ravel()
        self.out_map = np.hstack([forced, free]).astype(np.float32)
        self.inject = inject.astype(np.float32)
        inner, end, start = _step_maps(step, self.G)
        self.group_maps = np.vstack([inner, end])
        self.group_start = start
        self.group_step = np.linalg.matrix_power(step, self.G)
        inner2, _, start2 = _step_maps(self.group_step, self.NG)
        self.chunk_inner = inner2.reshape(d, self.NG, d, self.NG)
        self.chunk_start = start2.reshape(d, self.NG, d)

    def __call__(self, x: np.ndarray, state: np.ndarray, offset: np.ndarray) -> np.ndarray:
        """Filter ``x - offset`` (n, m) float32 (any strides, e.g. reversed) in place,
        writing back ``y + offset``, from ``sosfilt`` state ``state`` (sections, 2, m);
        returns the end state."""
        L, G, d = self.L, self.G, self.d
        n, m = x.shape
        s = state.reshape(d, m)
        off32 = offset.astype(np.float32)
        block = L * G
        a = 0
        buf = np.empty(0, np.float32)
        while n - a >= block:
            ng = min(self.NG, (n - a) // block)
            b = a + ng * block
            cols = G * ng * m
            if buf.shape != (L + d, cols):
                buf = np.empty((L + d, cols), np.float32)
                tmp = np.empty((L, cols), np.float32)  # the chunk in, then the output
                inner2 = self.chunk_inner[:, :ng, :, :ng].reshape(d * ng, d * ng)
                start2 = self.chunk_start[:, :ng].reshape(d * ng, d)
            # Columns ordered (block in group, group, channel): a group's blocks are
            # adjacent rows of the state matrices, and the copy moves whole rows of m.
            # The chunk is copied in whole first: the reordering then runs in cache,
            # about twice as fast as reordering straight from the trial.
            np.copyto(tmp.reshape(b - a, m), x[a:b])
            src = tmp.reshape(ng, G, L, m).transpose(2, 1, 0, 3)
            np.subtract(src, off32, out=buf[:L].reshape(L, G, ng, m))
            u = (self.inject @ buf[:L]).astype(np.float64).reshape(d * G, ng * m)
            local = self.group_maps @ u
            within, ends = local[: d * G], local[d * G :]
            starts = inner2 @ ends.reshape(d * ng, m) + start2 @ s  # (state, group) × m
            s = (self.group_step @ starts.reshape(d, ng, m)[:, -1]) + ends.reshape(d, ng, m)[:, -1]
            within += self.group_start @ starts.reshape(d, ng * m)
            buf[L:] = within.reshape(d, cols)
            np.matmul(self.out_map, buf, out=tmp)
            np.add(
                tmp.reshape(L, G, ng, m),
                off32,
                out=x[a:b].reshape(ng, G, L, m).transpose(2, 1, 0, 3),
            )
            a = b
        if a < n:  # fewer than L·G samples left: sosfilt itself
            y, zf = sosfilt(
                self.sos, x[a:].astype(np.float64) - offset, axis=0, zi=s.reshape(-1, 2, m)
            )
            x[a:] = y + offset
            s = zf.reshape(d, m)
        return s.reshape(-1, 2, m)


@lru_cache(maxsize=16)
def _block_filter(rate_hz: float, cutoff_hz: float, order: int) -> _BlockFilter:
    return _BlockFilter(_design(rate_hz, cutoff_hz, order))


#: Runs shorter than this are filtered together by :func:`_filtfilt_short`: alone,
#: the block setup would not pay off.
_BLOCK_MIN = 4096


def _filtfilt_short(pos: np.ndarray, runs: np.ndarray, f: _BlockFilter, pad: int) -> None:
    """Zero-phase filtering of many short runs of ``pos`` (n, ch, 3) float32 in place,
    each on its own as ``sosfiltfilt`` with ``padlen=min(pad, length - 1)``.

    ``runs`` (r, 3) int: channel, start, stop. A trial with bursts of dropouts has
    thousands of runs, and one ``sosfiltfilt`` call each costs about 1 ms of scipy
    bookkeeping. Here the runs, odd-extended, stand side by side as the columns of
    one array per length class (up to twice the shortest), padded at the end: a
    causal filter never sees the padding of its own column, so two ``sosfilt``
    calls (forward, then each column reversed in place) filter them all. The
    arrays hold at most :data:`_SHORT_BATCH` samples, so memory stays bounded.
    """
    runs = runs[np.argsort(runs[:, 2] - runs[:, 1], kind="stable")]
    lens = runs[:, 2] - runs[:, 1]
    pads = np.minimum(pad, lens - 1)
    ext = lens + 2 * pads
    cls = np.floor(np.log2(ext)).astype(np.int64)
    for k in np.unique(cls):
        idx = np.flatnonzero(cls == k)
        per = max(1, _SHORT_BATCH // (3 * int(ext[idx[-1]])))
        for i in range(0, len(idx), per):
            sel = idx[i : i + per]
            _filtfilt_columns(pos, runs[sel], pads[sel], ext[sel], f)


#: Samples in one array of side-by-side short runs (4 MB of float64).
_SHORT_BATCH = 1 << 19


def _filtfilt_columns(
    pos: np.ndarray, runs: np.ndarray, pads: np.ndarray, ext: np.ndarray, f: _BlockFilter
) -> None:
    """:func:`_filtfilt_short` for one batch of runs of one length class."""
    grid = np.zeros((int(ext.max()), len(runs), 3))
    for i, ((c, a, b), p) in enumerate(zip(runs.tolist(), pads.tolist(), strict=True)):
        x = pos[a:b, c]
        col = grid[:, i]
        col[p : p + b - a] = x
        col[:p] = 2.0 * x[0] - x[p:0:-1]  # odd extension about the end samples
        col[p + b - a : b - a + 2 * p] = 2.0 * x[-1] - x[-2 : -p - 2 : -1]
    zi = f.zi[:, :, None, None]
    y, _ = sosfilt(f.sos, grid, axis=0, zi=zi * grid[0])
    for i, e in enumerate(ext.tolist()):
        grid[:e, i] = y[e - 1 :: -1, i]  # each column reversed, still starting at row 0
    y, _ = sosfilt(f.sos, grid, axis=0, zi=zi * grid[0])
    for i, ((c, a, b), p) in enumerate(zip(runs.tolist(), pads.tolist(), strict=True)):
        pos[a:b, c] = y[p : p + b - a, i][::-1]  # row p + k holds sample b - 1 - k


def _filtfilt(x: np.ndarray, rate_hz: float, cutoff_hz: float, order: int, pad: int) -> None:
    """Zero-phase filtering of ``x`` (n, m) float32 in place, as ``scipy.signal.sosfiltfilt``
    with ``padlen=min(pad, n - 1)`` (odd extension, steady-state initial conditions).

    The extensions are run through ``sosfilt`` alone, only to give each pass the
    state at the data's edge; the data between are filtered by :class:`_BlockFilter`
    on the caller's array, without a copy. Offsetting by the first sample keeps
    float32 rounding at the size of the motion rather than of the coordinates
    (the filter passes DC unchanged, so the offset comes back out exactly).
    """
    n, m = x.shape
    if n < 2:
        return  # a lone sample has no spectrum to filter
    pad = min(pad, n - 1)
    f = _block_filter(rate_hz, cutoff_hz, order)
    zi = f.zi[:, :, None]
    c = x[0].astype(np.float64)
    left = c - x[pad:0:-1]  # 2·x[0] - x[k], minus the offset c = x[0]
    right = 2.0 * x[-1].astype(np.float64) - x[-2 : -pad - 2 : -1] - c
    _, state = sosfilt(f.sos, left, axis=0, zi=zi * left[0])
    state = f(x, state, c)
    tail, _ = sosfilt(f.sos, right, axis=0, zi=state)
    _, state = sosfilt(f.sos, tail[::-1], axis=0, zi=zi * tail[-1])
    f(x[::-1], state, c)


def lowpass_inplace(
    positions: np.ndarray,
    rate_hz: float,
    cutoff_hz: float,
    *,
    channels: Sequence[int] | None = None,
    order: int = 4,
    max_gap_s: float = 0.05,
    finite: np.ndarray | None = None,
) -> np.ndarray:
    """:func:`lowpass` on some channels of a float32 array, in place.

    Costs no copy of the data: holes are filled and the filter runs on the caller's
    array, one channel range at a time. Other channels are not touched.

    Parameters
    ----------
    positions : (n, ch, 3) float32, writeable
        Sensor positions, mm, any frame; NaN where a sensor was not tracked.
    channels : sequence of int, optional
        0-based channels to filter (default: all).
    rate_hz, cutoff_hz, order, max_gap_s
        As for :func:`lowpass`.
    finite : (n, ch) bool, optional
        :func:`tracked` of ``positions``, when the caller has it (saves a pass).

    Returns
    -------
    interpolated : (n, ch) bool
        Samples that were NaN and are now filled in (False outside ``channels``).
    """
    pos = positions
    if pos.ndim != 3 or pos.shape[2] != 3:
        raise UsageError(f"positions: shape {pos.shape}, expected (n, ch, 3)")
    if pos.dtype != np.float32 or not pos.flags.writeable:
        raise UsageError(
            f"positions: a writeable float32 array is filtered in place, got {pos.dtype}"
        )
    if max_gap_s < 0:
        raise UsageError(f"max_gap_s: must be >= 0, got {max_gap_s}")
    _design(rate_hz, cutoff_hz, order)  # validates before anything is written
    n, ch, _ = pos.shape
    chans = sorted(set(range(ch) if channels is None else (int(c) for c in channels)))
    interp = np.zeros((n, ch), bool)
    if n == 0 or not chans:
        return interp
    lo, hi = chans[0], chans[-1] + 1  # only the span of the channels asked for is checked
    valid = tracked(pos[:, lo:hi]) if finite is None else np.array(finite[:, lo:hi], bool)
    # Shorter trials go through sosfilt alone (_filtfilt_short): no BLAS to limit.
    with one_blas_thread() if n >= _BLOCK_MIN else nullcontext():
        _lowpass_channels(pos, chans, valid, interp, rate_hz, cutoff_hz, order, max_gap_s)
    return interp


def _lowpass_channels(
    pos: np.ndarray,
    chans: list[int],
    valid: np.ndarray,
    interp: np.ndarray,
    rate_hz: float,
    cutoff_hz: float,
    order: int,
    max_gap_s: float,
) -> None:
    """:func:`lowpass_inplace` of the sorted ``chans``, once its options are checked;
    ``valid`` (n, span) is the tracked mask of their span (modified); marks the
    filled-in samples in ``interp`` (n, ch)."""
    n = len(pos)
    # scipy's default edge padding (3·(2·sections+1) samples) is far shorter than a
    # low cut-off's impulse response; three periods of the cut-off keep the ends clean.
    pad = max(3 * (2 * ((order + 1) // 2) + 1), int(3 * rate_hz / cutoff_hz))
    max_gap = int(round(max_gap_s * rate_hz))
    lo, hi = chans[0], chans[-1] + 1
    complete = np.asarray(valid.all(axis=0))
    others = [c - lo for c in range(lo, hi) if c not in chans]
    if others:  # channels in the span but not asked for: nothing of theirs is filled
        valid[:, others] = True
    _fill_holes(pos[:, lo:hi], max_gap, valid, interp[:, lo:hi])
    whole = []
    short = []
    for c in chans:
        if complete[c - lo]:
            whole.append(c)
            continue
        ok = valid[:, c - lo] | interp[:, c]
        if ok.all():
            whole.append(c)
            continue
        for a, b in finite_runs(ok):
            if b - a >= _BLOCK_MIN:
                _filtfilt(pos[a:b, c], rate_hz, cutoff_hz, order, pad)
            elif b - a >= 2:  # a lone sample has no spectrum to filter
                short.append((c, a, b))
    if n < _BLOCK_MIN:
        short += [(c, 0, n) for c in whole if n >= 2]
        whole = []
    if short:
        _filtfilt_short(
            pos, np.array(short, np.int64), _block_filter(rate_hz, cutoff_hz, order), pad
        )
    # Channels tracked throughout are filtered together, a contiguous range at a time
    # (a range of channels is one strided (n, 3·k) view of the array).
    bounds = np.flatnonzero(np.diff(whole, prepend=-2) != 1).tolist() + [len(whole)]
    for i, j in zip(bounds[:-1], bounds[1:], strict=True):
        c0, c1 = whole[i], whole[j - 1] + 1
        _filtfilt(pos[:, c0:c1].reshape(n, -1), rate_hz, cutoff_hz, order, pad)


def lowpass(
    positions: np.ndarray,
    rate_hz: float,
    cutoff_hz: float,
    *,
    order: int = 4,
    max_gap_s: float = 0.05,
) -> tuple[np.ndarray, np.ndarray]:
    """Zero-phase Butterworth low-pass of sensor positions, NaN-aware.

    Parameters
    ----------
    positions : (n, ch, 3) float
        Sensor positions, mm, any frame; NaN where a sensor was not tracked.
    rate_hz : float
        Frame rate, Hz.
    cutoff_hz : float
        -3 dB cut-off of the single pass, Hz; below ``rate_hz / 2``.
    order : int
        Butterworth order of one pass (the forward-backward run squares the response).
    max_gap_s : float
        Holes up to this long (seconds) are filled (:func:`fill_short_gaps`) before
        filtering; longer ones stay NaN and split the filtering into independent
        stretches.

    Returns
    -------
    filtered : (n, ch, 3) float32
        Filtered positions, mm, same frame as the input.
    interpolated : (n, ch) bool
        Samples that were NaN in the input and are now filled in.
    """
    pos = np.asarray(positions)
    if pos.ndim != 3 or pos.shape[2] != 3:
        raise UsageError(f"positions: shape {pos.shape}, expected (n, ch, 3)")
    out = np.array(pos, np.float32)
    return out, lowpass_inplace(out, rate_hz, cutoff_hz, order=order, max_gap_s=max_gap_s)
