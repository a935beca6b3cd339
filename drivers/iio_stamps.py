"""The IIO buffer's kernel timestamps as sample times on the host's monotonic clock, a jump found and resynced."""

from __future__ import annotations

import time

import numpy as np


class KernelStamps:
    """Per block: the kernel's timestamp channel to host monotonic nanoseconds that go on from the last block.

    CLOCK_MONOTONIC stamps (the usual case) are the host's own clock; CLOCK_REALTIME ones (kernels
    before 4.10) are moved onto it by the wall clock's offset at each block. Stamps that jump
    (``plausible``) are replaced by the raw stamps when those go on, else by the nominal spacing
    ending at the read (``resync``), and the correction is kept for the blocks after.
    """

    def __init__(self, *, realtime: bool, backlog_s: float) -> None:
        self.realtime = realtime
        self.backlog_ns = round(1e9 * backlog_s)  # CLOCK_REALTIME: the oldest a stamp may be (buffer + 1 s)
        self.jumps = 0  # timestamps that went back (or, CLOCK_REALTIME, off the host clock): resynced
        self.last_t_ns: int | None = None
        self._correction_ns = 0  # added to the stamps since the last jump, so that they go on

    def host_times(self, stamps_ns: np.ndarray, host_ns: int, sample_rate_hz: float) -> tuple[np.ndarray, bool]:
        """(sample times, True when the stamps jumped) for one block's stamps, read at ``host_ns``."""
        if self.realtime:  # the offset follows a step of the wall clock (NTP, RTC)
            stamps_ns = stamps_ns + (time.monotonic_ns() - time.time_ns())
        t_ns = stamps_ns + self._correction_ns
        if self._correction_ns and t_ns[-1] > host_ns:  # a correction from a delayed read: lowered
            self._correction_ns -= int(t_ns[-1] - host_ns)
            t_ns = stamps_ns + self._correction_ns
        jumped = not self.plausible(t_ns, host_ns)
        if jumped:  # the stamps jumped: back to the raw ones, or resynced
            t_ns = stamps_ns if self.plausible(stamps_ns, host_ns) else self.resync(len(t_ns), host_ns, sample_rate_hz)
            self._correction_ns = int(t_ns[-1] - stamps_ns[-1])
            self.jumps += 1
        self.last_t_ns = int(t_ns[-1])
        return t_ns, jumped

    def plausible(self, t_ns: np.ndarray, host_ns: int) -> bool:
        """Kernel timestamps that go on from the last ones; CLOCK_REALTIME ones also within the host's reach.

        CLOCK_MONOTONIC stamps (the usual case) are the host's own clock: only a step back shows a fault.
        CLOCK_REALTIME stamps (kernels before 4.10) jump with the wall clock: a stamp later than the
        read, or older than the kernel buffer plus a second, is a jump.
        """
        if np.any(np.diff(t_ns) <= 0) or (self.last_t_ns is not None and t_ns[0] <= self.last_t_ns):
            return False
        if self.realtime:
            return bool(t_ns[-1] <= host_ns + 5_000_000 and t_ns[0] >= host_ns - self.backlog_ns)
        return True

    def resync(self, n: int, host_ns: int, sample_rate_hz: float) -> np.ndarray:
        """A block whose stamps jumped: the nominal spacing, the last sample at the read, after the last time."""
        period_ns = 1e9 / sample_rate_hz
        t = host_ns - np.round(period_ns * np.arange(n - 1, -1, -1)).astype(np.int64)
        if self.last_t_ns is not None:
            t = np.maximum(t, self.last_t_ns + 1 + np.arange(n, dtype=np.int64))
        return t


__all__ = ["KernelStamps"]
