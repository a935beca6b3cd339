"""The serial bridge's sample times and events: device counters to host times; losses, repeats, restarts, jumps."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from tiltlink.core._kernel import ffi, lib
from tiltlink.drivers.serial_wire import SEQ_MODULUS, SHORTEST_FRAME, T_US_MODULUS, Decoded
from tiltlink.drivers.timing import ClockMap, unwrap_counter

from tiltlink.samples import GAP_CLOCK_JUMP, GAP_DEVICE_RESTART, GAP_LOST_FRAMES, Gap

__all__ = ["CLOCK_JUMP_MARGIN_S", "BridgeStamps", "Stamped"]

# t_us stepping forward by more than the host time since the previous read plus this is a clock jump
# (no sample can be taken later than it is read); it covers the last sample's transfer delay.
CLOCK_JUMP_MARGIN_S = 0.1


class Stamped(NamedTuple):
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
        # The counters' state, the probe flag and the read's layout live in bridge_read.c's struct
        c = ffi.new("tl_bridge *")
        c.binary, c.steady_path, c.jump_margin_us = binary, True, CLOCK_JUMP_MARGIN_S * 1e6
        c.t_us_column = c.temp_column = c.gyro_columns[0] = -1
        c.scale = c.gyro_scale = 1.0
        self.c = c
        self._counts = ffi.new("int64_t[8]")
        self.index = 0  # samples since open (incl. lost ones): the device clock without t_us
        # The rate probe's device clock: sample periods (incl. lost samples) over device microseconds
        self.probe_periods = 0
        self.probe_span_us = 0
        self.lost_frames = 0
        self.restarts = 0
        self.clock_jumps = 0  # t_us jumped (back with the sequence counter going on, or forward): resynced
        self.bad_crc = 0  # binary: frames with a valid header whose CRC failed
        self.noise_bytes = 0  # binary: bytes outside any valid frame
        self.bad_lines = 0  # ascii: lines that are not a sample (wrong field count, not numbers)
        self._width = 0  # ascii: the fields of a line
        self._ascii_fields = (False, False, False)  # ascii: t_us, temp_c, gx,gy,gz among them

    last_seq = property(
        lambda self: self.c.last_seq if self.c.has_last_seq else None,
        lambda self, v: _set_optional(self.c, "last_seq", v),
    )
    last_t_us = property(
        lambda self: self.c.last_t_us if self.c.has_last_t_us else None,
        lambda self, v: _set_optional(self.c, "last_t_us", v),
    )
    last_read_ns = property(  # host time of the previous read with device times
        lambda self: self.c.last_read_ns if self.c.has_last_read else None,
        lambda self, v: _set_optional(self.c, "last_read", v, "last_read_ns"),
    )
    probing = property(lambda self: bool(self.c.probing), lambda self, v: setattr(self.c, "probing", v))
    steady_path = property(  # False: every read through the sample-by-sample path (the tests' oracle)
        lambda self: bool(self.c.steady_path), lambda self, v: setattr(self.c, "steady_path", v)
    )

    def set_layout(self, columns: tuple[str, ...], scale: float, gyro_scale: float) -> None:
        """The ascii columns (by name; () for binary) and the factors into the driver unit and rad/s."""
        c = self.c
        c.scale, c.gyro_scale = scale, gyro_scale
        if self.binary:
            return
        place = {name: k for k, name in enumerate(columns)}
        c.columns = self._width = len(columns)
        c.t_us_column, c.temp_column = place.get("t_us", -1), place.get("temp_c", -1)
        c.xyz_columns = [place["x"], place["y"], place["z"]]
        c.gyro_columns = [place["gx"], place["gy"], place["gz"]] if "gx" in place else [-1, -1, -1]
        self._ascii_fields = ("t_us" in place, "temp_c" in place, "gx" in place)

    def read(self, data: bytes, host_ns: int, sample_rate_hz: float) -> tuple[int, list[str], Stamped | None]:
        """One read's bytes to (the bytes used up, its '#' lines, its samples scaled and on the host clock, or
        None when none are kept), in one kernel call (bridge_read.c) when the read continues the last one
        without an event, else through ``stamp``, sample by sample. Adds to the damage counters."""
        binary = self.binary
        if binary:
            most, max_comments, width = len(data) // SHORTEST_FRAME + 1, 0, 0
        else:
            most, max_comments, width = data.count(b"\n"), data.count(b"#"), self._width
        ints = np.empty(3 * most + 2 * max_comments, np.int64)  # seq, t_us, t_ns, comment spans
        floats = np.empty((9 + width) * most)  # raw, gyro (3 each), temp_c, device_s, scratch, the ascii table
        counts = self._counts
        n = lib.tl_bridge_read(
            self.c,
            self.clock.c,
            data,
            len(data),
            host_ns,
            sample_rate_hz or self.rate_hz,
            most,
            max_comments,
            ffi.from_buffer("int64_t[]", ints),
            ffi.from_buffer("double[]", floats),
            counts,
        )
        if n < 0:  # cannot happen: no more frames than len / 17 + 1, no more rows or comments than lines
            raise RuntimeError("tl_bridge_read: more samples or comments than the buffer holds")
        consumed, noise, bad_crc, with_temp, with_gyro, bad_lines, comments, status = counts
        if binary:
            self.noise_bytes += noise
            self.bad_crc += bad_crc
            with_t_us = True
        else:
            self.bad_lines += bad_lines
            with_t_us, with_temp, with_gyro = self._ascii_fields
        notes: list[str] = []
        if comments:
            ends = ints[3 * most : 3 * most + 2 * comments].tolist()
            notes = [data[a:b].decode("utf-8", "replace") for a, b in zip(ends[::2], ends[1::2])]
        if n == 0:
            # A damaged line is not a lost sample period: without t_us nothing tells whether it
            # replaced a sample or came on top; with t_us the next sample's step tells.
            return consumed, notes, None
        raw = floats[: 3 * n].reshape(n, 3)
        temp = floats[6 * most : 6 * most + n] if with_temp else None
        gyro = floats[3 * most : 3 * most + 3 * n].reshape(n, 3) if with_gyro else None
        if status == 2:  # TL_BRIDGE_EVENTS: sample by sample
            t_us = ints[most : most + n] if with_t_us else None
            decoded = Decoded(raw=raw, t_us=t_us, seq=ints[:n] if binary else None, temp_c=temp, gyro=gyro)
            return consumed, notes, self.stamp(decoded, host_ns, sample_rate_hz)
        t_ns = ints[2 * most : 2 * most + n]
        if status == 1:  # TL_BRIDGE_FIT: the clock observed the read and must refit before mapping it
            self.clock.fit()
            self.clock.map_into(floats[7 * most : 7 * most + n], t_ns)
        return consumed, notes, Stamped(t_ns, raw, temp, gyro, ())

    def stamp(self, decoded: Decoded, host_ns: int, sample_rate_hz: float) -> Stamped | None:
        """The samples of ``decoded`` (read at ``host_ns``) to keep, with host times and gaps; None when none."""
        raw, temp, t_us, gyro = decoded.raw, decoded.temp_c, decoded.t_us, decoded.gyro
        rate = sample_rate_hz or self.rate_hz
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


def _set_optional(c, name: str, value: int | None, field_name: str | None = None) -> None:
    """A state field of ``c`` that may be unknown: ``has_<name>`` and the value (``field_name``, else ``name``)."""
    setattr(c, f"has_{name}", value is not None)
    if value is not None:
        setattr(c, field_name or name, value)
