"""ClockMap on its preallocated window equals the deque-and-refit reference, read event for read event."""

from __future__ import annotations

import numpy as np
import pytest
from reference.clockmap import ClockMap as ReferenceClockMap
from tiltlink.drivers.timing import ClockMap


def _play(rng: np.random.Generator, reads: int, rate_hz: float, drift: float, *, bins: int, not_after: bool) -> int:
    """Feeds the same read events to both maps; asserts the same state and host times after each. Returns
    how many reads moved a block back to its read time (``not_after``), so a test can see the branch ran."""
    new, old = ClockMap(bins=bins), ReferenceClockMap(bins=bins)
    host0 = int(rng.integers(1, 10**12))
    index = int(rng.integers(0, 10**6))
    moved_back = 0
    for _ in range(reads):
        n = int(rng.choice([1, 2, 7, 20, 64, 65]))  # a read of one sample, a tick at 1 kHz, at 3.2 kHz ...
        if rng.random() < 0.02:
            index += int(rng.integers(1, 400))  # lost samples, or a stalled reader catching up
        device_s = np.arange(index, index + n) / rate_hz
        if rng.random() < 0.01:
            device_s = device_s - rng.uniform(0, 0.05)  # a device clock stepping back a little
        index += n
        delay_s = rng.exponential(0.002) + (rng.uniform(0.01, 0.05) if rng.random() < 0.05 else 0.0)
        host_ns = host0 + int(device_s[-1] * (1 + drift) * 1e9 + delay_s * 1e9)
        for clock in (new, old):
            clock.observe(float(device_s[-1]), host_ns)
        assert (new.skew, new.offset_s) == (old.skew, old.offset_s)
        cap = host_ns - int(rng.integers(0, 3_000_000)) if not_after and rng.random() < 0.3 else None
        got, want = new.to_host_ns(device_s, not_after_ns=cap), old.to_host_ns(device_s, not_after_ns=cap)
        assert got.dtype == want.dtype == np.int64
        np.testing.assert_array_equal(got, want)
        assert new.to_device_s(host_ns) == old.to_device_s(host_ns)
        moved_back += cap is not None and int(want[-1]) == cap
    return moved_back


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_clock_map_equals_the_reference_across_the_window_wrapping(seed):
    # 20 bins of 0.1 s: the window wraps every 2 s, ~25 times over these reads.
    rng = np.random.default_rng(seed)
    drift = float(rng.uniform(-300e-6, 300e-6))
    moved_back = _play(rng, 2500, float(rng.choice([400.0, 1000.0, 3200.0])), drift, bins=20, not_after=seed != 1)
    assert moved_back > 0 or seed == 1


def test_clock_map_equals_the_reference_with_the_default_window_full():
    # 600 bins of 0.1 s fill after 60 s: 3500 reads of ~20 ms reach 70 s, past the first wrap.
    _play(np.random.default_rng(7), 3500, 1000.0, -120e-6, bins=600, not_after=True)


def test_clock_map_equals_the_reference_on_a_device_clock_10_percent_off():
    # Not a clock (skew outside 0.9 .. 1.1): never taken, in both.
    _play(np.random.default_rng(11), 400, 1000.0, 0.12, bins=50, not_after=False)
