"""tubewatch.scan.median: np.median's values to the bit (a fast path checked against numpy)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from tubewatch.scan.median import median


def same_bits(a: object, b: object) -> bool:
    x, y = np.atleast_1d(np.asarray(a)), np.atleast_1d(np.asarray(b))
    return (
        type(a) is type(b)
        and x.dtype == y.dtype
        and x.shape == y.shape
        and bool((x.view(np.uint8) == y.view(np.uint8)).all())
    )


# Few distinct values, signed zeros among them: ties and -0.0 in the middle are the cases a
# median that averages differently would get wrong.
VALUES = st.sampled_from([-0.0, 0.0, 1.0, -1.0, 0.5, 2.5, -3.25, 2.0**-100, 7.0])


@settings(max_examples=300, deadline=None)
@given(
    hnp.arrays(
        st.sampled_from([np.float32, np.float64]),
        hnp.array_shapes(min_dims=1, max_dims=2, min_side=1, max_side=40),
        elements=VALUES,
    ),
    st.booleans(),
)
def test_median_is_np_median_bit_for_bit(a: np.ndarray, keepdims: bool) -> None:
    assert same_bits(
        median(a, axis=-1, keepdims=keepdims), np.median(a, axis=-1, keepdims=keepdims)
    )


@pytest.mark.parametrize("n", [1, 2, 3, 600_000, 600_001])
def test_median_of_large_random_arrays(n: int) -> None:
    rng = np.random.default_rng(n)
    a64 = rng.normal(size=n)
    rows64 = rng.normal(size=(7, min(n, 2964)))
    for a, rows in ((a64, rows64), (a64.astype(np.float32), rows64.astype(np.float32))):
        assert same_bits(median(a), np.median(a))
        assert same_bits(median(rows, axis=1), np.median(rows, axis=1))


def test_median_hands_other_input_to_numpy() -> None:
    with_nan = np.array([1.0, np.nan, 3.0])
    assert np.isnan(median(with_nan))
    assert median(np.arange(10)) == np.median(np.arange(10))
    grid = np.arange(12.0).reshape(3, 4)
    assert np.array_equal(median(grid, axis=0), np.median(grid, axis=0))
