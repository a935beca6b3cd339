"""SampleBlock's clipping limits: (3,) float64, read-only, from an array, a list or a scalar."""

from __future__ import annotations

import numpy as np
import pytest

from tiltlink.samples import SampleBlock


@pytest.mark.parametrize(
    "low, high",
    [
        (np.full(3, -8.0), np.full(3, 8.0)),  # what drivers pass: viewed, not copied
        ([-8, -8, -8], [8, 8, 8]),
        (-8, 8.0),
        (np.full(3, -8, dtype=np.int16), np.array([8.0], dtype=np.float32)),
    ],
)
def test_the_limits_are_read_only_float64_triples(low, high):
    block = SampleBlock(np.arange(2), np.zeros((2, 3)), range_low=low, range_high=high)
    for limit, value in ((block.range_low, -8.0), (block.range_high, 8.0)):
        assert limit.dtype == np.float64 and limit.shape == (3,)
        np.testing.assert_array_equal(limit, [value] * 3)
        with pytest.raises(ValueError, match="read-only"):
            limit[0] = 0.0
    if isinstance(low, np.ndarray) and low.dtype == np.float64:
        assert np.shares_memory(block.range_low, low) and low.flags.writeable  # the driver's own array untouched
    block = SampleBlock(np.arange(1), np.zeros((1, 3)))
    assert np.all(np.isinf(block.range_low)) and np.all(block.range_low < 0) and np.all(block.range_high > 0)
    np.testing.assert_array_equal(block.clipped(), [False])


@pytest.mark.parametrize(
    "t, u",
    [
        (np.arange(2, dtype=np.int64), np.zeros((2, 3))),  # what drivers pass: taken as they are
        ([0, 1], [[0, 0, 0], [0, 0, 0]]),
        (np.arange(2, dtype=np.int32), np.zeros((2, 3), dtype=np.float32)),
        (np.arange(2, dtype=">i8"), np.zeros((2, 3), dtype=">f8")),  # not native: converted
        (np.arange(2, dtype=np.int64).reshape(2, 1), np.zeros(6)),  # reshaped to (N,) and (N, 3)
    ],
)
def test_the_samples_are_native_int64_times_and_float64_rows(t, u):
    block = SampleBlock(t, u)
    assert block.t_mono_ns.dtype == np.dtype(np.int64) and block.t_mono_ns.dtype.isnative
    assert block.accel_raw.dtype == np.dtype(np.float64) and block.accel_raw.dtype.isnative
    assert block.t_mono_ns.shape == (2,) and block.accel_raw.shape == (2, 3) and len(block) == 2
    if isinstance(t, np.ndarray) and t.dtype == np.dtype(np.int64) and t.ndim == 1:
        assert block.t_mono_ns is t and block.accel_raw is u


def test_a_sample_count_that_differs_from_the_timestamps_is_named():
    with pytest.raises(ValueError, match="SampleBlock: 3 timestamps for 2 samples"):
        SampleBlock(np.arange(3), np.zeros((2, 3)))
