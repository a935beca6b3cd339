"""tiltlink/app/stream_checks.py's StuckDetector before its per-block work was cut: the reference it must equal.

tests/test_sensor_checks.py feeds both the same blocks and asserts the same masks.
"""

from __future__ import annotations

import numpy as np


class StuckDetector:
    """Flags the samples of runs of bitwise-identical samples longer than ``stuck_s`` (0: never)."""

    def __init__(self, stuck_s: float) -> None:
        self._stuck_ns = round(stuck_s * 1e9)
        self._last: np.ndarray | None = None  # (3,) int64 bit patterns of the last sample
        self._run_start_ns = 0  # time of the first sample of the current run of equal samples

    @property
    def enabled(self) -> bool:
        return self._stuck_ns > 0

    def update(self, t_mono_ns: np.ndarray, accel_raw: np.ndarray) -> np.ndarray:
        """(N,) bool: True where the sample repeats the one before it and the run has lasted > stuck_s."""
        n = t_mono_ns.shape[0]
        if self._stuck_ns <= 0 or n == 0:
            return np.zeros(n, dtype=bool)
        bits = np.ascontiguousarray(accel_raw, dtype=np.float64).view(np.int64)  # NaN == NaN, -0.0 != 0.0
        previous = np.vstack([self._last if self._last is not None else ~bits[0], bits[:-1]])
        same = np.all(bits == previous, axis=1)
        self._last = bits[-1].copy()
        if not same.any():  # every sample differs from the one before it (the usual block): no run goes on
            self._run_start_ns = int(t_mono_ns[-1])
            return same
        # The run each sample belongs to starts at the latest sample that differed from its predecessor.
        index = np.arange(n)
        start_index = np.maximum.accumulate(np.where(same, -1, index))
        start_ns = np.where(start_index >= 0, t_mono_ns[np.maximum(start_index, 0)], self._run_start_ns)
        self._run_start_ns = int(start_ns[-1])
        return same & (t_mono_ns - start_ns > self._stuck_ns)
