"""The fast float32 atan2 against numpy's."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from emacap.calibration.fastmath import ATAN2_MAX_ERROR_RAD, atan2_f32

f32 = st.floats(width=32, allow_nan=True, allow_infinity=False, allow_subnormal=True)
pairs = hnp.arrays(np.float32, st.integers(1, 64), elements=f32).flatmap(
    lambda y: st.tuples(st.just(y), hnp.arrays(np.float32, y.shape, elements=f32))
)


def _agrees_with_numpy(y: np.ndarray, x: np.ndarray, got: np.ndarray) -> None:
    want = np.arctan2(y, x)
    assert got.dtype == np.float32
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    ok = ~np.isnan(want)
    assert np.abs(got[ok].astype(np.float64) - want[ok]).max(initial=0.0) <= ATAN2_MAX_ERROR_RAD
    # The sign follows y's sign bit, signed zeros included, as in numpy.
    np.testing.assert_array_equal(np.signbit(got[ok]), np.signbit(want[ok]))


@settings(max_examples=300, deadline=None)
@given(pairs)
@example(
    (np.array([0.0, -0.0, 0.0, -0.0], np.float32), np.array([0.0, 0.0, -0.0, -0.0], np.float32))
)
@example((np.array([1e-45, -3.0, 2.0], np.float32), np.array([-1e-45, -1e-30, -0.0], np.float32)))
def test_matches_numpy_on_any_finite_or_nan_input(yx: tuple[np.ndarray, np.ndarray]) -> None:
    y, x = yx
    _agrees_with_numpy(y, x, atan2_f32(y, x))


def test_edge_cases_are_numpy_s_exactly() -> None:
    y = np.array([0.0, -0.0, 0.0, -0.0, 0.0, -0.0, 0.0, -0.0, 2.0, -2.0, 2.0, -2.0], np.float32)
    x = np.array([0.0, 0.0, -0.0, -0.0, 3.0, 3.0, -3.0, -3.0, 0.0, 0.0, -0.0, -0.0], np.float32)
    got, want = atan2_f32(y, x), np.arctan2(y, x)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(np.signbit(got), np.signbit(want))
    # One infinite argument is in the domain; NaN in either argument propagates.
    inf = np.float32(np.inf)
    y = np.array([1.0, 1.0, inf, -inf, np.nan, 1.0], np.float32)
    x = np.array([inf, -inf, 1.0, -1.0, 1.0, np.nan], np.float32)
    np.testing.assert_array_equal(atan2_f32(y, x), np.arctan2(y, x))


def test_error_bound_holds_densely_round_the_circle() -> None:
    a = np.linspace(-np.pi, np.pi, 400_001)
    for r in (1e-30, 1.0, 1e30):
        y, x = (r * np.sin(a)).astype(np.float32), (r * np.cos(a)).astype(np.float32)
        exact = np.arctan2(y.astype(np.float64), x.astype(np.float64))
        err = np.abs(atan2_f32(y, x) - exact)
        err = np.minimum(err, 2 * np.pi - err)  # ±π are the same angle
        assert err.max() <= ATAN2_MAX_ERROR_RAD


@pytest.mark.parametrize("into", ["y", "x", "new"])
def test_out_may_alias_an_argument(into: str) -> None:
    rng = np.random.default_rng(0)
    y, x = rng.normal(size=(2, 7, 5)).astype(np.float32)
    want = np.arctan2(y, x)
    out = {"y": y, "x": x, "new": np.empty_like(y)}[into]
    got = atan2_f32(y.copy() if into == "x" else y, x.copy() if into == "y" else x, out=out)
    assert got is out
    assert np.abs(got - want).max() <= ATAN2_MAX_ERROR_RAD
