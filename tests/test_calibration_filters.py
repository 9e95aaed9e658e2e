"""NaN-aware zero-phase low-pass filtering."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.signal import butter, sosfiltfilt

from emacap.calibration.filters import (
    FilterSettings,
    fill_short_gaps,
    finite_runs,
    lowpass,
    lowpass_inplace,
    tracked,
)
from emacap.errors import UsageError

RATE = 250.0


def _signal(
    n: int = 1000, f_keep: float = 2.0, f_kill: float = 60.0
) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n) / RATE
    clean = 10 * np.sin(2 * np.pi * f_keep * t)
    noisy = clean + 2 * np.sin(2 * np.pi * f_kill * t)
    pos = np.zeros((n, 2, 3))
    pos[:, 0, 0] = noisy
    pos[:, 1, 2] = noisy
    return pos, clean


def test_lowpass_removes_high_frequencies_without_lag() -> None:
    pos, clean = _signal()
    out, interp = lowpass(pos, RATE, 20.0)
    inner = slice(50, -50)
    assert np.abs(out[inner, 0, 0] - clean[inner]).max() < 0.05
    assert np.abs(out[inner, 1, 2] - clean[inner]).max() < 0.05
    assert out.dtype == np.float32 and not interp.any()
    # Zero phase: the filtered peak is where the clean one is.
    assert np.argmax(out[100:225, 0, 0]) == np.argmax(clean[100:225])


def test_short_gap_is_spline_filled_long_gap_stays_nan() -> None:
    # Realistic: slow motion plus white sensor noise (a strong 60 Hz tone would make
    # any interpolating spline ring inside the hole).
    n = 1000
    clean = 10 * np.sin(2 * np.pi * 2.0 * np.arange(n) / RATE)
    pos = np.zeros((n, 2, 3))
    pos[:, :, 0] = clean[:, None] + np.random.default_rng(0).normal(0, 0.1, (n, 2))
    pos[200:212, 0] = np.nan  # 48 ms
    pos[500:520, 0] = np.nan  # 80 ms
    out, interp = lowpass(pos, RATE, 20.0, max_gap_s=0.05)
    assert np.isfinite(out[200:212, 0]).all()
    assert np.abs(out[200:212, 0, 0] - clean[200:212]).max() < 0.3
    assert np.isnan(out[500:520, 0]).all()
    assert interp[200:212, 0].all() and interp.sum() == 12
    # The untouched channel is filtered as one piece.
    assert np.isfinite(out[:, 1]).all()


def test_no_leakage_across_a_long_gap() -> None:
    pos = np.zeros((600, 1, 3))
    pos[300:, 0, 0] = 100.0  # a step hidden in a long gap
    pos[280:320] = np.nan
    out, _ = lowpass(pos, RATE, 5.0)
    assert np.abs(out[:280, 0, 0]).max() < 1e-6
    assert np.abs(out[320:, 0, 0] - 100.0).max() < 1e-4


def test_edges_are_never_extrapolated() -> None:
    pos, _ = _signal(300)
    pos[:5, 0] = np.nan
    pos[-3:, 0] = np.nan
    out, interp = lowpass(pos, RATE, 20.0)
    assert np.isnan(out[:5, 0]).all() and np.isnan(out[-3:, 0]).all()
    assert not interp.any()


def test_short_and_tiny_inputs() -> None:
    pos = np.arange(3 * 1 * 3, dtype=float).reshape(3, 1, 3)
    out, _ = lowpass(pos, RATE, 20.0)
    assert out.shape == (3, 1, 3) and np.isfinite(out).all()
    empty, _ = lowpass(np.zeros((0, 4, 3)), RATE, 20.0)
    assert empty.shape == (0, 4, 3)
    lone = np.full((5, 1, 3), np.nan)
    lone[2] = 1.0
    out, _ = lowpass(lone, RATE, 20.0, max_gap_s=0)
    assert out[2, 0, 0] == 1.0 and np.isnan(out[[0, 1, 3, 4]]).all()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"cutoff_hz": 200.0}, "Nyquist"),
        ({"cutoff_hz": 0.0}, "Nyquist"),
        ({"cutoff_hz": 5.0, "rate_hz": 0.0}, "rate_hz"),
        ({"cutoff_hz": 5.0, "order": 0}, "order"),
        ({"cutoff_hz": 5.0, "max_gap_s": -1.0}, "max_gap_s"),
    ],
)
def test_bad_settings_are_usage_errors(kwargs: dict, match: str) -> None:
    args = {"rate_hz": RATE, **kwargs}
    with pytest.raises(UsageError, match=match):
        lowpass(np.zeros((100, 1, 3)), **args)


def test_settings_record_their_method() -> None:
    d = FilterSettings().to_dict()
    assert d["articulator_cutoff_hz"] == 20.0 and d["reference_cutoff_hz"] == 5.0
    assert d["max_gap_s"] == 0.05 and "sosfiltfilt" in d["method"]
    assert FilterSettings.none().articulator_cutoff_hz is None


@settings(max_examples=200, deadline=None)
@given(st.lists(st.booleans(), max_size=60))
def test_finite_runs_cover_exactly_the_true_samples(mask: list[bool]) -> None:
    runs = finite_runs(np.array(mask, bool))
    covered = np.zeros(len(mask), bool)
    for a, b in runs:
        assert a < b and not covered[a:b].any()
        covered[a:b] = True
    assert covered.tolist() == mask
    assert all(runs[i][1] < runs[i + 1][0] for i in range(len(runs) - 1))  # runs are maximal


@settings(max_examples=100, deadline=None)
@given(st.lists(st.booleans(), min_size=2, max_size=80), st.integers(0, 6))
def test_fill_short_gaps_fills_only_interior_short_holes(missing: list[bool], max_gap: int) -> None:
    n = len(missing)
    x = np.column_stack([np.arange(n, dtype=float)] * 3)
    x[np.array(missing)] = np.nan
    out, filled = fill_short_gaps(x, max_gap)
    ok = ~np.array(missing)
    assert np.array_equal(out[ok], x[ok])  # known samples never change
    for a, b in finite_runs(~ok):
        expect = ok.sum() >= 2 and a > 0 and b < n and b - a <= max_gap
        assert filled[a:b].all() == expect and filled[a:b].any() == expect
        if expect:
            assert np.allclose(out[a:b, 0], np.arange(a, b))  # a spline through a line is a line


@settings(max_examples=200, deadline=None)
@given(
    hnp.arrays(
        np.float32,
        st.tuples(st.integers(0, 20), st.integers(1, 4), st.just(3)),
        elements=st.one_of(
            st.floats(width=32),  # NaN, ±inf and huge finite values whose sum overflows
            # float32-exact values: hypothesis refuses 3e38, which float32 cannot hold exactly
            st.sampled_from([float(np.float32(v)) for v in (3e38, -3e38, np.inf, -np.inf)]),
            st.just(np.nan),
        ),
    )
)
def test_tracked_is_all_coordinates_finite(pos: np.ndarray) -> None:
    want = np.isfinite(pos).all(axis=2)
    np.testing.assert_array_equal(tracked(pos), want)
    np.testing.assert_array_equal(tracked(pos[:, ::-1]), want[:, ::-1])  # strided views too


@settings(max_examples=12, deadline=None)
@given(
    n=st.integers(4096, 12_000),
    cutoff=st.sampled_from([0.5, 5.0, 20.0, 100.0]),
    order=st.integers(1, 5),
    chans=st.integers(1, 4),
    seed=st.integers(0, 2**16),
)
def test_long_runs_match_scipy_sosfiltfilt(
    n: int, cutoff: float, order: int, chans: int, seed: int
) -> None:
    # Runs of >= 4096 frames take the block (matrix-product) path; it must give
    # sosfiltfilt's result on the same padding, to float32 rounding of the motion.
    rng = np.random.default_rng(seed)
    t = np.arange(n) / RATE
    pos = 40 * np.sin(2 * np.pi * rng.uniform(0.1, 3) * t)[:, None, None]
    pos = pos + rng.normal(0, 0.3, (n, chans, 3)) + rng.uniform(-90, 90, (1, chans, 3))
    sos = butter(order, cutoff, fs=RATE, output="sos")
    pad = max(3 * (2 * len(sos) + 1), int(3 * RATE / cutoff))
    want = sosfiltfilt(sos, pos, axis=0, padlen=pad)
    got, interp = lowpass(pos, RATE, cutoff, order=order)
    assert not interp.any()
    assert np.abs(got - want).max() < 5e-4  # mm, on coordinates of ±130 mm


def test_lowpass_inplace_filters_only_the_given_channels_in_their_own_array() -> None:
    rng = np.random.default_rng(3)
    n = 9000
    pos = rng.normal(0, 1, (n, 5, 3)).astype(np.float32)
    pos[100, 1] = np.nan  # filled
    pos[2000:2100, 3] = np.nan  # too long: splits channel 3 into two runs
    before = pos.copy()
    interp = lowpass_inplace(pos, RATE, 20.0, channels=[1, 3, 4])
    np.testing.assert_array_equal(pos[:, [0, 2]], before[:, [0, 2]])
    want, want_interp = lowpass(before[:, [1, 3, 4]], RATE, 20.0)
    np.testing.assert_allclose(pos[:, [1, 3, 4]], want, atol=1e-6, equal_nan=True)
    np.testing.assert_array_equal(interp[:, [1, 3, 4]], want_interp)
    assert interp[100, 1] and interp.sum() == 1 and np.isnan(pos[2000:2100, 3]).all()
    # Each run of channel 3 is filtered on its own, as sosfiltfilt would.
    sos = butter(4, 20.0, fs=RATE, output="sos")
    run = sosfiltfilt(sos, before[2100:, 3].astype(np.float64), axis=0, padlen=37)
    assert np.abs(pos[2100:, 3] - run).max() < 1e-4
    with pytest.raises(UsageError, match="float32"):
        lowpass_inplace(before.astype(np.float64), RATE, 20.0)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**16), st.integers(1, 12))
def test_gap_fill_follows_the_motion_through_many_holes_at_once(seed: int, burst: int) -> None:
    # Smooth articulator-like motion with 0.1 mm noise, hundreds of holes: every
    # bridged sample stays near the truth (the noise of the fit, not the hole's edge).
    rng = np.random.default_rng(seed)
    n = 5000
    t = np.arange(n) / RATE
    truth = np.column_stack(
        [10 * np.sin(2 * np.pi * f * t + p) for f, p in ((1.3, 0), (2.1, 1), (0.7, 2))]
    )
    x = truth + rng.normal(0, 0.1, truth.shape)
    starts = rng.choice(np.arange(20, n - 20, 20), 200, replace=False)
    holes = np.zeros(n, bool)
    for s in starts:
        holes[s : s + burst] = True
    x[holes] = np.nan
    out, filled = fill_short_gaps(x, 12)
    np.testing.assert_array_equal(filled, holes)
    assert np.abs(out[holes] - truth[holes]).max() < 0.6
    assert np.sqrt(np.mean((out[holes] - truth[holes]) ** 2)) < 0.12


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.tuples(st.integers(1, 300), st.integers(1, 30)), min_size=1, max_size=25),
    st.sampled_from([2.0, 20.0]),
    st.integers(1, 4),
)
def test_every_short_run_is_filtered_on_its_own_as_sosfiltfilt(
    pieces: list[tuple[int, int]], cutoff: float, chans: int
) -> None:
    # Runs (tracked stretches between long holes) of every length, on several
    # channels at once, are filtered side by side; each must come out as scipy's
    # sosfiltfilt of that run alone, edge padding and all.
    rng = np.random.default_rng(len(pieces))
    mask = np.concatenate([np.r_[np.ones(k, bool), np.zeros(g, bool)] for k, g in pieces])
    n = len(mask)
    pos = rng.normal(0, 5, (n, chans, 3)).cumsum(axis=0)
    pos[~mask] = np.nan
    pos[~mask[::-1], chans - 1] = np.nan  # the last channel has its runs elsewhere
    out, interp = lowpass(pos, RATE, cutoff, max_gap_s=0)
    assert not interp.any()
    sos = butter(4, cutoff, fs=RATE, output="sos")
    pad = max(15, int(3 * RATE / cutoff))
    for c in range(chans):
        ok = np.isfinite(pos[:, c, 0])
        assert np.array_equal(np.isfinite(out[:, c, 0]), ok)
        for a, b in finite_runs(ok):
            want = (
                pos[a:b, c]
                if b - a < 2
                else sosfiltfilt(sos, pos[a:b, c], axis=0, padlen=min(pad, b - a - 1))
            )
            np.testing.assert_allclose(out[a:b, c], want, rtol=1e-5, atol=1e-4)


def test_lowpass_inplace_holds_no_copy_of_the_data() -> None:
    # A session-length array with dropouts in every channel: what the filter
    # allocates besides the caller's array is per-frame masks (1/12 of the data
    # each) and fixed-size blocks, never a copy of the positions.
    import tracemalloc

    rng = np.random.default_rng(5)
    n = 150_000
    pos = rng.normal(0, 1, (n, 16, 3)).astype(np.float32)
    pos[rng.random((n, 16)) < 0.001] = np.nan
    tracemalloc.start()
    try:
        interp = lowpass_inplace(pos, RATE, 20.0)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert interp.sum() > 1000 and np.isfinite(pos[1:-1]).all()
    assert peak < 0.3 * pos.nbytes
