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
from tiltlink.core._kernel import ffi, lib

__all__ = ["ClockMap", "WakeMargin", "unwrap_counter"]


class ClockMap:
    """Device seconds -> host monotonic nanoseconds, drift-corrected (see the module docstring).

    The per-read work (``observe``'s bookkeeping, ``to_host_ns``) is clock_map.c's, on the state in
    ``c``; the fit, run once per bin, is numpy's here, on the window's buffers that ``c`` points to.
    """

    def __init__(self, *, bin_s: float = 0.1, bins: int = 600, min_span_s: float = 1.0) -> None:
        self.bin_s = bin_s
        self.min_span_s = min_span_s
        # The closed bins' events, oldest first, in a ring stored twice over (slot i and i + bins), so that
        # the window is always the contiguous slice [head, head + count) and the open bin's event can
        # follow it at head + count: the fit reads views, nothing is rebuilt per refit.
        self._bins = bins
        self._device_buf = np.zeros(2 * bins + 1)
        self._host_buf = np.zeros(2 * bins + 1)
        self._scratch = np.empty(0)  # to_host_ns's device seconds since the first event (grown, never shrunk)
        c = ffi.new("tl_clock_map *")
        c.bin_s, c.bins = bin_s, bins
        # c points into the buffers (owned here); the views are kept for as long as the pointers
        self._views = (ffi.from_buffer("double[]", self._device_buf), ffi.from_buffer("double[]", self._host_buf))
        c.device_buf, c.host_buf = self._views
        c.current_bin = -1
        c.slew, c.skew = 0.05, 1.0
        self.c = c

    skew = property(lambda self: self.c.skew)
    offset_s = property(lambda self: self.c.offset_s)

    @property
    def slew(self) -> float:
        return self.c.slew

    @slew.setter
    def slew(self, value: float) -> None:
        self.c.slew = value

    def restarted(self) -> ClockMap:
        """A fresh map with the same settings, for a device restart or a clock jump: nothing of the old fit is
        kept but its last host time, so the times still never go back."""
        fresh = ClockMap(bin_s=self.bin_s, bins=self._bins, min_span_s=self.min_span_s)
        fresh.slew = self.slew
        fresh.c.has_last_ns, fresh.c.last_ns = self.c.has_last_ns, self.c.last_ns
        return fresh

    def observe(self, device_s: float, host_ns: int) -> None:
        """A read event: the sample at ``device_s`` had happened by host time ``host_ns``."""
        if lib.tl_clock_observe(self.c, device_s, host_ns):
            self.fit()

    def fit(self) -> None:
        """Refits skew and offset on the window and the open bin's event (``tl_clock_observe`` says when)."""
        c = self.c
        head, n = c.head, c.count
        if c.has_current:  # the open bin's event after the closed ones (a slot no view reads)
            self._device_buf[head + n], self._host_buf[head + n] = c.current_d, c.current_h
            n += 1
        device = self._device_buf[head : head + n]
        host = self._host_buf[head : head + n]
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
                c.skew = skew
        c.offset_s = float(np.minimum.reduce(host - c.skew * device))  # np.min's loop, without its wrapper

    @property
    def ready(self) -> bool:
        return bool(self.c.has_host0)

    def to_host_ns(self, device_s: np.ndarray, not_after_ns: int | None = None) -> np.ndarray:
        """(N,) device seconds -> (N,) int64 host monotonic ns, strictly increasing across calls.

        When a new fit moves the mapping, the times already handed out are not contradicted:
        the new block continues from the last one and closes the difference at ``slew`` (5 %)
        of elapsed time, so sample spacing never jumps and never goes backwards.
        ``not_after_ns``: the host time the samples were read by; a block that would end later is
        moved back to end there (a sample cannot be taken after it arrived; the spacing is kept
        but for the first sample's, which is never less than 1 ns), and the next continues from there.
        """
        if not self.c.has_host0:
            raise RuntimeError("ClockMap.to_host_ns before any observe()")  # a driver bug, not a user's
        d = np.ascontiguousarray(device_s, dtype=np.float64)
        t = np.empty(d.size, np.int64)
        self.map_into(d, t, not_after_ns)
        return t

    def map_into(self, device_s: np.ndarray, t_ns: np.ndarray, not_after_ns: int | None = None) -> None:
        """``to_host_ns`` into ``t_ns``: (N,) contiguous float64 device seconds to (N,) int64 host ns."""
        n = device_s.size
        if self._scratch.size < n:
            self._scratch = np.empty(max(n, 2 * self._scratch.size))
        lib.tl_clock_to_host_ns(
            self.c,
            ffi.from_buffer("double[]", device_s),
            n,
            not_after_ns is not None,
            0 if not_after_ns is None else not_after_ns,
            ffi.from_buffer("double[]", self._scratch),
            ffi.from_buffer("int64_t[]", t_ns),
        )

    def to_device_s(self, host_ns: int) -> float:
        """The inverse at one host time (used to estimate how many samples a FIFO overrun lost)."""
        c = self.c
        if not c.has_host0:
            raise RuntimeError("ClockMap.to_device_s before any observe()")
        return c.device0_s + ((int(host_ns) - c.host0_ns) / 1e9 - c.offset_s) / c.skew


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
    add = np.add.reduce  # ndarray.sum's loop (pairwise), without its wrappers; over n: ndarray.mean's arithmetic
    xc, yc = x - add(x) / n, y - add(y) / n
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
    microsecond clock every 71.6 min, a uint16 sequence number) keeps counting up. The kernel's
    tl_counter_steps, which bridge_read.c's steady reads use too.
    """
    v = np.ascontiguousarray(values, dtype=np.int64)
    if v.size == 0:
        return v
    unwrapped, largest = np.empty(v.size, np.int64), ffi.new("int64_t *")
    start = int(v[0]) if last is None else last
    lib.tl_counter_steps(
        ffi.from_buffer("int64_t[]", v), v.size, start, modulus, ffi.from_buffer("int64_t[]", unwrapped), largest
    )
    return unwrapped
