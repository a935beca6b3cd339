"""The serial bridge's sample times and events: device counters to host times; losses, repeats, restarts, jumps."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tiltlink.core._kernel import ffi, lib
from tiltlink.drivers.serial_wire import SEQ_MODULUS, T_US_MODULUS, Decoded
from tiltlink.drivers.timing import ClockMap, unwrap_counter

from tiltlink.samples import GAP_CLOCK_JUMP, GAP_DEVICE_RESTART, GAP_LOST_FRAMES, Gap

__all__ = ["CLOCK_JUMP_MARGIN_S", "BridgeStamps", "Stamped"]

# t_us stepping forward by more than the host time since the previous read plus this is a clock jump
# (no sample can be taken later than it is read); it covers the last sample's transfer delay.
CLOCK_JUMP_MARGIN_S = 0.1


@dataclass(frozen=True)
class Stamped:
    """One read's samples that are kept, on the host's monotonic clock, with the events found."""

    t_mono_ns: np.ndarray  # (N,) int64
    raw: np.ndarray  # (N, 3) float64, before scale
    temp_c: np.ndarray | None
    gyro: np.ndarray | None  # (N, 3) raw counts, before gyro_scale
    gaps: tuple[Gap, ...]


class BridgeStamps:
    """Times a bridge's decoded reads: ``t_us`` mapped by a drift-corrected ``ClockMap``, else the sample index.

    A read that continues the last one without an event (no repeat, loss, restart or jump) is timed
    as one clock segment; the others sample by sample. ``binary``: the sequence counter tells losses
    and restarts; ``ascii``: ``t_us``'s steps do (a step back is a restart).
    """

    def __init__(self, binary: bool, rate_hz: float) -> None:
        self.binary = binary
        self.rate_hz = rate_hz  # [sensor.serial] rate_hz: the rate until one is measured (0: unknown)
        self.clock = ClockMap()
        self.last_seq: int | None = None
        self.last_t_us: int | None = None
        self.index = 0  # samples since open (incl. lost ones): the device clock without t_us
        self.last_read_ns: int | None = None  # host time of the previous read with device times
        # The rate probe's device clock: sample periods (incl. lost samples) over device microseconds
        self.probing = False
        self.probe_periods = 0
        self.probe_span_us = 0
        self.lost_frames = 0
        self.restarts = 0
        self.clock_jumps = 0  # t_us jumped (back with the sequence counter going on, or forward): resynced

    def stamp(self, decoded: Decoded, host_ns: int, sample_rate_hz: float) -> Stamped | None:
        """The samples of ``decoded`` (read at ``host_ns``) to keep, with host times and gaps; None when none."""
        raw, temp, t_us, gyro = decoded.raw, decoded.temp_c, decoded.t_us, decoded.gyro
        rate = sample_rate_hz or self.rate_hz
        steady_ns = self._steady_times(t_us, decoded.seq, host_ns, rate)
        if steady_ns is not None:  # nothing repeated, lost, restarted or jumped: one clock segment
            return Stamped(steady_ns, raw, temp, gyro, ())
        n = raw.shape[0]
        if decoded.seq is None and t_us is not None:  # ascii: a line repeated (same t_us) is dropped
            previous = np.concatenate([[self.last_t_us if self.last_t_us is not None else t_us[0] - 1], t_us[:-1]])
            fresh = (t_us - previous) % T_US_MODULUS != 0
            if not fresh.all():
                raw, t_us = raw[fresh], t_us[fresh]
                temp = temp[fresh] if temp is not None else None
                gyro = gyro[fresh] if gyro is not None else None
                n = raw.shape[0]
                if n == 0:
                    return None
        if decoded.seq is not None:
            keep, lost_before, restart_at = self._sequence(decoded.seq)
            raw, lost_before, restart_at = raw[keep], lost_before[keep], restart_at[keep]
            temp = temp[keep] if temp is not None else None
            gyro = gyro[keep] if gyro is not None else None
            t_us = t_us[keep] if t_us is not None else None
            n = raw.shape[0]
            if n == 0:
                return None
        elif t_us is not None:  # ascii with t_us: a lost line shows as a longer step of t_us
            lost_before = self._lost_from_t_us(t_us, rate)
            restart_at = np.zeros(n, bool)
        else:  # ascii without t_us: the index clock counts the samples received, bad lines are not periods
            lost_before = np.zeros(n, np.int64)
            restart_at = np.zeros(n, bool)
        index_offset = np.cumsum(lost_before)  # lost samples before each sample (for the index clock)
        t_ns, restart_at, jump_at = self._times(t_us, index_offset, restart_at, host_ns, rate)
        lost_before = np.where(restart_at, 0, lost_before)  # a restarted counter says nothing of losses
        if decoded.seq is None:  # ascii: a t_us that restarted or jumped says nothing of losses either
            lost_before = np.where(jump_at, 0, lost_before)
        gaps = [Gap(int(t_ns[i]), int(lost_before[i]), GAP_LOST_FRAMES) for i in np.flatnonzero(lost_before)]
        gaps += [Gap(int(t_ns[i]), 0, GAP_DEVICE_RESTART) for i in np.flatnonzero(restart_at)]
        gaps += [Gap(int(t_ns[i]), 0, GAP_CLOCK_JUMP) for i in np.flatnonzero(jump_at)]
        self.lost_frames += int(lost_before.sum())
        gaps.sort(key=lambda g: g.t_mono_ns)
        return Stamped(t_ns, raw, temp, gyro, tuple(gaps))

    def restart_clock(self) -> None:
        """Maps the clock afresh (a restart or a jump); times still never go back."""
        self.clock = self.clock.restarted()

    def _steady_times(
        self, t_us: np.ndarray | None, seq: np.ndarray | None, host_ns: int, rate: float
    ) -> np.ndarray | None:
        """Host times of a read that continues the last one without an event, else None (``stamp`` then
        looks at each sample). Without an event (the conditions of ``_sequence``, ``_lost_from_t_us`` and
        ``_times`` checked on the extreme steps) every step is kept and the whole read is one segment of
        the clock, unwrapped from the last sample: the same times, from a few whole-array operations."""
        last = self.last_t_us
        if t_us is None or last is None or self.probing:
            return None
        largest = ffi.new("int64_t *")
        if seq is not None:  # binary: the counter steps by one frame each time
            seq_c = ffi.from_buffer("int64_t[]", seq)
            if (
                self.last_seq is None
                or lib.tl_counter_steps(seq_c, len(seq), self.last_seq, SEQ_MODULUS, ffi.NULL, largest) != 1
                or largest[0] != 1
            ):
                return None
        unwrapped = np.empty(len(t_us), np.int64)
        t_c, out_c = ffi.from_buffer("int64_t[]", t_us), ffi.from_buffer("int64_t[]", unwrapped)
        low = lib.tl_counter_steps(t_c, len(t_us), last, T_US_MODULUS, out_c, largest)
        high = largest[0]
        elapsed_us = (host_ns - self.last_read_ns) / 1e3 if self.last_read_ns is not None else np.inf
        if high > elapsed_us + CLOCK_JUMP_MARGIN_S * 1e6 or high >= T_US_MODULUS // 2:  # a jump, or back
            return None
        if seq is None:  # ascii: no repeated line, no lost one (at most 1.5 sample periods a step)
            if low == 0 or rate <= 0 or np.rint(high / (1e6 / rate)) > 1:
                return None
        else:
            self.last_seq = int(seq[-1])
        self.last_read_ns = host_ns
        self.last_t_us = int(unwrapped[-1])
        device_s = unwrapped / 1e6
        self.clock.observe(float(device_s[-1]), host_ns)
        return self.clock.to_host_ns(device_s)

    def _lost_from_t_us(self, t_us: np.ndarray, rate: float) -> np.ndarray:
        """ascii with t_us: the samples missing before each (a step of k sample periods: k - 1 lost)."""
        previous = np.concatenate([[self.last_t_us if self.last_t_us is not None else t_us[0]], t_us[:-1]])
        step_us = (t_us - previous) % T_US_MODULUS
        forward = (step_us > 0) & (step_us < T_US_MODULUS // 2)
        if rate > 0:
            period_us = 1e6 / rate
        elif np.count_nonzero(forward) >= 2:  # probing: the block's typical step
            period_us = float(np.median(step_us[forward]))
        else:
            return np.zeros(t_us.shape[0], np.int64)
        lost = np.rint(step_us / period_us).astype(np.int64) - 1
        return np.where(forward, np.maximum(lost, 0), 0)

    def _sequence(self, seq: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sequence counter -> (keep, lost frames before each, restart flags): duplicates dropped."""
        previous = np.concatenate([[self.last_seq if self.last_seq is not None else seq[0] - 1], seq[:-1]])
        step = (seq - previous) % SEQ_MODULUS
        restart = step > SEQ_MODULUS // 2  # the counter went back: the bridge restarted
        keep = step != 0  # a repeated frame
        lost = np.where(restart | ~keep, 0, step - 1)
        self.last_seq = int(seq[-1])
        return keep, lost, restart

    def _times(
        self, t_us: np.ndarray | None, index_offset: np.ndarray, restart: np.ndarray, host_ns: int, rate: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Host times of the samples, where the device restarted, and where its clock jumped.

        A restart: the sequence counter went back (binary), or t_us did (ascii: no counter to tell).
        A clock jump: t_us went back while the counter went on (binary), or t_us stepped forward by
        more than the host time since the previous read plus CLOCK_JUMP_MARGIN_S (either format).
        Either way the clock is mapped afresh from that sample on: times never go back or run ahead.
        """
        n = index_offset.shape[0]
        jump = np.zeros(n, bool)
        if t_us is None:
            index = self.index + np.arange(n) + index_offset
            self.index = int(index[-1]) + 1
            device_s = index / (rate or 1000.0)
            self.clock.observe(float(device_s[-1]), host_ns)
            # The index clock is only as good as the rate: never let it run ahead of the reads.
            return self.clock.to_host_ns(device_s, not_after_ns=host_ns), restart, jump
        # A step back of more than half the counter's range is a restart or a jump, not a wrap.
        previous = np.concatenate([[self.last_t_us if self.last_t_us is not None else t_us[0]], t_us[:-1]])
        step_us = (t_us - previous) % T_US_MODULUS
        back = step_us > T_US_MODULUS // 2
        elapsed_us = (host_ns - self.last_read_ns) / 1e3 if self.last_read_ns is not None else np.inf
        self.last_read_ns = host_ns
        jump = ~back & (step_us > elapsed_us + CLOCK_JUMP_MARGIN_S * 1e6)
        if self.binary:
            jump |= back & ~restart  # the counter goes on: the clock jumped, the bridge did not restart
        else:
            restart = restart | back
        cuts = np.flatnonzero(restart | jump)
        parts = []
        for first, last in zip(np.concatenate([[0], cuts]), np.concatenate([cuts, [n]])):
            if first == last:
                continue
            if restart[first] or jump[first]:  # map the clock afresh; earlier samples keep their times
                self.restarts += int(restart[first])
                self.clock_jumps += int(jump[first] and not restart[first])
                self.restart_clock()
                self.last_t_us = None
            unwrapped = unwrap_counter(t_us[first:last], self.last_t_us, T_US_MODULUS)
            if self.probing:  # sample periods (the lost ones too) and device time, for the rate
                offsets = index_offset[first:last]
                self.probe_periods += last - first - 1 + int(offsets[-1] - offsets[0])
                self.probe_span_us += int(unwrapped[-1] - unwrapped[0])
                if self.last_t_us is not None:  # the step from the previous read's last sample
                    self.probe_periods += 1 + int(offsets[0])
                    self.probe_span_us += int(unwrapped[0]) - self.last_t_us
            self.last_t_us = int(unwrapped[-1])
            device_s = unwrapped / 1e6
            self.clock.observe(float(device_s[-1]), host_ns)
            parts.append(self.clock.to_host_ns(device_s))
        return np.concatenate(parts), restart, jump & ~restart
