"""Sample times on the host's monotonic clock, from a device clock or from the known sample rate.

A sensor either stamps its samples with its own clock (a microcontroller's ``micros()``, a
kernel timestamp is already host time and needs nothing here) or has none, and then a sample's
place in the stream, ``index / nominal_rate``, *is* its device clock. Either way the device clock
runs at a slightly different rate from the host's (crystal or RC tolerance, temperature), and the
only host times we have are the moments reads return, which come after the samples by a random,
always positive delay (transfer, USB polling, scheduling).

``ClockMap`` fits ``host_s = offset_s + skew * device_s`` to those read events:

* **skew** (drift correction): least squares over the lower envelope of recent read events —
  one event per ``bin_s`` of host time, the one with the least delay — across up to ``bins``
  bins (a minute), refitted on the half of them with the smallest residuals; ``1.0`` until the
  events span ``min_span_s`` of device time, and a fit is only taken when its standard error
  is below 20 ppm or small beside its distance from 1 (a busy host's reads jitter by tens of ms).
* **offset**: the minimum of ``host_s - skew * device_s`` over the same events — the least
  delayed read bounds the true offset from above, so the mapping is never later than a read.

Mapped times are strictly increasing across calls (a later fit never moves a new sample before
one already handed out). The result is de-jittered: sample spacing is the device's, scaled by
the skew, never the reads' jitter.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["ClockMap", "WakeMargin", "unwrap_counter"]


class ClockMap:
    """Device seconds -> host monotonic nanoseconds, drift-corrected (see the module docstring)."""

    def __init__(self, *, bin_s: float = 0.1, bins: int = 600, min_span_s: float = 1.0) -> None:
        self.bin_s = bin_s
        self.min_span_s = min_span_s
        # The closed bins' events, oldest first, in a ring stored twice over (slot i and i + bins), so that
        # the window is always the contiguous slice [_head, _head + _count) and the open bin's event can
        # follow it at _head + _count: the fit reads views, nothing is rebuilt per refit.
        self._bins = bins
        self._device_buf = np.zeros(2 * bins + 1)
        self._host_buf = np.zeros(2 * bins + 1)
        self._head = 0
        self._count = 0
        self._current: tuple[float, float] | None = None  # (device_s, host_s) with the least delay in this bin
        self._current_bin = -1
        self._host0_ns: int | None = None
        self._device0_s = 0.0
        self._last_ns: int | None = None
        self._last_device_s: float | None = None
        self._last_emitted_s: float | None = None
        self._steps = np.arange(0, dtype=np.int64)  # 0, 1, 2, ... for the longest block yet (sliced)
        self.slew = 0.05
        self.skew = 1.0
        self.offset_s = 0.0

    def restarted(self) -> ClockMap:
        """A fresh map with the same settings, for a device restart or a clock jump: nothing of the old fit is
        kept but its last host time, so the times still never go back."""
        fresh = ClockMap(bin_s=self.bin_s, bins=self._bins, min_span_s=self.min_span_s)
        fresh.slew = self.slew
        fresh._last_ns = self._last_ns
        return fresh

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
                self._close_bin(*self._current)
                closed = True
            self._current, self._current_bin = (d, h), index
        elif h - d < self._current[1] - self._current[0]:  # type: ignore[index]
            self._current = (d, h)
        if closed or self._count < 3:  # refit once per bin (at start-up, on every read)
            self._fit()
        else:  # between refits, only a read that beats the fit lowers the offset
            self.offset_s = min(self.offset_s, h - self.skew * d)

    def _close_bin(self, d: float, h: float) -> None:
        """Appends a closed bin's event to the window (the oldest leaves once ``bins`` are held)."""
        bins = self._bins
        if self._count < bins:
            slot = (self._head + self._count) % bins
            self._count += 1
        else:
            slot = self._head
            self._head = (self._head + 1) % bins
        self._device_buf[slot] = self._device_buf[slot + bins] = d
        self._host_buf[slot] = self._host_buf[slot + bins] = h

    def _fit(self) -> None:
        n = self._count
        if self._current is not None:  # the open bin's event after the closed ones (a slot no view reads)
            self._device_buf[self._head + n], self._host_buf[self._head + n] = self._current
            n += 1
        device = self._device_buf[self._head : self._head + n]
        host = self._host_buf[self._head : self._head + n]
        if n >= 4 and device[-1] - device[0] >= self.min_span_s:
            skew, error = _slope(device, host)
            if n >= 8:  # refit on the lower half: the least delayed reads
                residual = host - skew * device
                low = residual <= _median(residual)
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
        n = d.size
        if n == 0:
            return np.zeros(0, np.int64)
        skew = self.skew
        pure_s = skew * d
        pure_s += self.offset_s
        last_device_s = self._last_device_s
        if last_device_s is not None and self._last_emitted_s is not None:
            carry_s = self._last_emitted_s + skew * (float(d[0]) - last_device_s) - float(pure_s[0])
            # The difference decays by slew x the time elapsed since the last sample handed out; once
            # it is below that at the block's earliest sample (after a fit has settled), nothing is left.
            if abs(carry_s) - self.slew * (skew * (float(np.minimum.reduce(d)) - last_device_s)) > 0.0:
                elapsed_s = skew * (d - last_device_s)
                decay_s = np.maximum(abs(carry_s) - self.slew * elapsed_s, 0.0)
                pure_s += (1.0 if carry_s > 0 else -1.0 if carry_s < 0 else 0.0) * decay_s  # np.sign's
        self._last_emitted_s = float(pure_s[-1])
        pure_s *= 1e9
        t = np.rint(pure_s, out=pure_s).astype(np.int64)  # np.round's half to even, without its wrapper
        t += self._host0_ns
        if self._steps.shape[0] < n:
            self._steps = np.arange(n, dtype=np.int64)
        steps = self._steps[:n]
        if not_after_ns is not None and t[-1] > not_after_ns:  # the block moved back: its last sample at the read
            t -= int(t[-1]) - int(not_after_ns)
            self._last_emitted_s = (int(t[-1]) - self._host0_ns) / 1e9  # the next block slews on from there
        # Strictly increasing, within the block and after the last sample handed out: t - steps made
        # non-decreasing from _last_ns + 1 on.
        t -= steps
        if self._last_ns is not None and t[0] <= self._last_ns:
            t[0] = self._last_ns + 1
        np.maximum.accumulate(t, out=t)
        t += steps
        self._last_device_s = float(d[-1])
        self._last_ns = int(t[-1])
        return t

    def to_device_s(self, host_ns: int) -> float:
        """The inverse at one host time (used to estimate how many samples a FIFO overrun lost)."""
        if self._host0_ns is None:
            raise RuntimeError("ClockMap.to_device_s before any observe()")
        return self._device0_s + ((int(host_ns) - self._host0_ns) / 1e9 - self.offset_s) / self.skew


class WakeMargin:
    """How long after a read's last sample is due a driver that sleeps until then reads: seconds.

    The data come later than their times say, by the transport's bursts (USB CDC every ~2 ms, an
    FTDI latency timer up to 16 ms, a kernel FIFO's watermark) and scheduling. The margin grows by
    ``step_s`` after a read that came up short and shrinks by 0.5 % after a full one, so that
    short reads (a second wake-up) stay rare; ``for_read`` caps it at half the read, so that a
    tick's sample is handed out within a tick of its time.
    """

    def __init__(
        self, *, start_s: float = 0.003, min_s: float = 0.001, max_s: float = 0.02, step_s: float = 0.001
    ) -> None:
        self.s = start_s
        self.min_s, self.max_s, self.step_s = min_s, max_s, step_s

    def for_read(self, duration_s: float) -> float:
        return min(self.s, max(self.min_s, 0.5 * duration_s))

    def short(self) -> None:
        self.s = min(self.s + self.step_s, self.max_s)

    def full(self) -> None:
        self.s = max(self.s * 0.995, self.min_s)


def _slope(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Least-squares slope of y on x and its standard error."""
    n = x.shape[0]
    xc, yc = x - x.sum() / n, y - y.sum() / n  # the sum over n: ndarray.mean's arithmetic, without its overhead
    sxx = float(np.dot(xc, xc))
    slope = float(np.dot(xc, yc)) / sxx
    residual = yc - slope * xc
    dof = max(n - 2, 1)
    return slope, math.sqrt(float(np.dot(residual, residual)) / dof / sxx)


def _median(x: np.ndarray) -> float:
    """np.median of finite (N,) ``x``, N >= 1 (the middle value, or the mean of the two), without its overhead."""
    n = x.shape[0]
    half = n // 2
    if n % 2:
        return float(np.partition(x, half)[half])
    part = np.partition(x, (half - 1, half))
    return float((part[half - 1] + part[half]) / 2)


def unwrap_counter(values: np.ndarray, last: int | None, modulus: int) -> np.ndarray:
    """(N,) wrapping counter values -> (N,) int64 unwrapped, continuing from the unwrapped ``last``.

    Each step is taken modulo ``modulus`` (forward only), so a counter that wraps (a uint32
    microsecond clock every 71.6 min, a uint16 sequence number) keeps counting up.
    """
    v = np.asarray(values, dtype=np.int64)
    if v.size == 0:
        return v
    start = v[0] if last is None else last + ((v[0] - last) % modulus)
    steps = np.diff(v) % modulus
    return start + np.concatenate([[0], np.cumsum(steps)])
