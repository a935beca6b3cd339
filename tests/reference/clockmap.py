"""drivers/timing.py's ClockMap before its fit ran on preallocated buffers: the reference it must equal.

The same fit (least squares over the bins' least delayed reads, refitted on the lower half of the
residuals) rebuilt from a deque of tuples on each refit; tests/test_timing.py feeds both the same
read events and asserts the same skew, offset and host times.
"""

from __future__ import annotations

from collections import deque

import numpy as np


class ClockMap:
    """Device seconds -> host monotonic nanoseconds, drift-corrected (see the module docstring)."""

    def __init__(self, *, bin_s: float = 0.1, bins: int = 600, min_span_s: float = 1.0) -> None:
        self.bin_s = bin_s
        self.min_span_s = min_span_s
        self._closed: deque[tuple[float, float]] = deque(maxlen=bins)
        self._current: tuple[float, float] | None = None  # (device_s, host_s) with the least delay in this bin
        self._current_bin = -1
        self._host0_ns: int | None = None
        self._device0_s = 0.0
        self._last_ns: int | None = None
        self._last_device_s: float | None = None
        self._last_emitted_s: float | None = None
        self.slew = 0.05
        self.skew = 1.0
        self.offset_s = 0.0

    def observe(self, device_s: float, host_ns: int) -> None:
        """A read event: the sample at ``device_s`` had happened by host time ``host_ns``."""
        if self._host0_ns is None:
            self._host0_ns = int(host_ns)
            self._device0_s = float(device_s)
        d = float(device_s) - self._device0_s
        h = (int(host_ns) - self._host0_ns) / 1e9
        index = int(h // self.bin_s)
        closed = False
        if index != self._current_bin:
            if self._current is not None:
                self._closed.append(self._current)
                closed = True
            self._current, self._current_bin = (d, h), index
        elif h - d < self._current[1] - self._current[0]:  # type: ignore[index]
            self._current = (d, h)
        if closed or len(self._closed) < 3:  # refit once per bin (at start-up, on every read)
            self._fit()
        else:  # between refits, only a read that beats the fit lowers the offset
            self.offset_s = min(self.offset_s, h - self.skew * d)

    def _fit(self) -> None:
        points = [*self._closed, self._current] if self._current is not None else list(self._closed)
        device = np.array([p[0] for p in points])
        host = np.array([p[1] for p in points])
        if len(points) >= 4 and device[-1] - device[0] >= self.min_span_s:
            skew, error = _slope(device, host)
            if len(points) >= 8:  # refit on the lower half: the least delayed reads
                residual = host - skew * device
                low = residual <= np.median(residual)
                skew, error = _slope(device[low], host[low])
            # Take the fit when it is precise (20 ppm), or when the clock is clearly off nominal
            # (the error is small beside the offset); a clock 10 % off is not a clock.
            trusted = error < 20e-6 or error < 0.25 * abs(skew - 1.0)
            if trusted and 0.9 < skew < 1.1:
                self.skew = skew
        self.offset_s = float(np.min(host - self.skew * device))

    @property
    def ready(self) -> bool:
        return self._host0_ns is not None

    def to_host_ns(self, device_s: np.ndarray, not_after_ns: int | None = None) -> np.ndarray:
        """(N,) device seconds -> (N,) int64 host monotonic ns, strictly increasing across calls.

        When a new fit moves the mapping, the times already handed out are not contradicted:
        the new block continues from the last one and closes the difference at ``slew`` (5 %)
        of elapsed time, so sample spacing never jumps and never goes backwards.
        ``not_after_ns``: the host time the samples were read by; a block that would end later is
        moved back to end there (a sample cannot be taken after it arrived; the spacing is kept
        but for the first sample's, which is never less than 1 ns), and the next continues from there.
        """
        if self._host0_ns is None:
            raise RuntimeError("ClockMap.to_host_ns before any observe()")  # a driver bug, not a user's
        d = np.asarray(device_s, dtype=np.float64) - self._device0_s
        if d.size == 0:
            return np.zeros(0, np.int64)
        pure_s = self.offset_s + self.skew * d
        if self._last_device_s is not None and self._last_emitted_s is not None:
            elapsed_s = self.skew * (d - self._last_device_s)  # since the last sample handed out
            carry_s = self._last_emitted_s + elapsed_s[0] - pure_s[0]
            decay_s = np.maximum(np.abs(carry_s) - self.slew * elapsed_s, 0.0)
            pure_s = pure_s + np.sign(carry_s) * decay_s
        self._last_emitted_s = float(pure_s[-1])
        t = self._host0_ns + np.round(pure_s * 1e9).astype(np.int64)
        steps = np.arange(t.size, dtype=np.int64)
        if not_after_ns is not None and t[-1] > not_after_ns:  # the block moved back: its last sample at the read
            t = t - (int(t[-1]) - int(not_after_ns))
            self._last_emitted_s = (int(t[-1]) - self._host0_ns) / 1e9  # the next block slews on from there
        if self._last_ns is not None:
            t = np.maximum(t, self._last_ns + 1 + steps)
        t = np.maximum.accumulate(t - steps) + steps  # strictly increasing within the block too
        self._last_device_s = float(d[-1])
        self._last_ns = int(t[-1])
        return t

    def to_device_s(self, host_ns: int) -> float:
        """The inverse at one host time (used to estimate how many samples a FIFO overrun lost)."""
        if self._host0_ns is None:
            raise RuntimeError("ClockMap.to_device_s before any observe()")
        return self._device0_s + ((int(host_ns) - self._host0_ns) / 1e9 - self.offset_s) / self.skew


def _slope(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Least-squares slope of y on x and its standard error."""
    xc, yc = x - x.mean(), y - y.mean()
    sxx = float(np.dot(xc, xc))
    slope = float(np.dot(xc, yc)) / sxx
    residual = yc - slope * xc
    dof = max(len(x) - 2, 1)
    return slope, float(np.sqrt(np.dot(residual, residual) / dof / sxx))


def unwrap_counter(values: np.ndarray, last: int | None, modulus: int) -> np.ndarray:
    """drivers/timing.unwrap_counter as numpy had it, before the kernel's tl_counter_steps did the job."""
    v = np.asarray(values, dtype=np.int64)
    if v.size == 0:
        return v
    start = v[0] if last is None else last + ((v[0] - last) % modulus)
    steps = np.diff(v) % modulus
    return start + np.concatenate([[0], np.cumsum(steps)])
