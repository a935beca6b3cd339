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
