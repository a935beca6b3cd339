"""The ``serial`` driver: a microcontroller bridge on a serial port (pyserial), ascii or binary.

The wire formats are specified in ``drivers/PROTOCOL.md`` (the firmware's contract) and in
``serial_wire``; ``serial_stamps`` takes a read's bytes to samples on the host's monotonic clock in
one kernel call (bridge_read.c: parsed, scaled and, when nothing happened, timed) and finds the
events (lost frames, restarts, clock jumps); ``serial_port`` opens and reads the port. This module
is the driver: the probe at open, the buffering between reads, and when to wake.

x, y, z are multiplied by ``scale`` into the driver unit; gx, gy, gz by ``gyro_scale`` into rad/s,
on the chip's axes.

Reading wakes once per read in the steady state: once the rate and the last sample's time are
known, ``read(duration_s)`` sleeps until the read's last sample is due (plus a margin for the
bridge's transfer bursts), takes everything waiting in one go and decodes it once; only a short
read waits again, for the next bytes, and for at most ``duration_s`` more (a bridge that stopped
still raises after ``timeout_s``, an unplugged one at the next read).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from tiltlink.drivers.base import Driver, DriverError
from tiltlink.drivers.serial_port import BridgePort
from tiltlink.drivers.serial_stamps import CLOCK_JUMP_MARGIN_S, BridgeStamps
from tiltlink.drivers.serial_wire import (
    AUTO_COLUMNS,
    FRAME_LENGTHS,
    GYRO_FRAME_TYPE,
    SYNC,
    Decoded,
    auto_columns,
    crc16_ccitt_false,
    decode_ascii,
    decode_binary,
    encode_frame,
)
from tiltlink.drivers.timing import WakeMargin

from tiltlink.config import SerialSettings
from tiltlink.samples import SampleBlock

__all__ = [
    "AUTO_COLUMNS",
    "CLOCK_JUMP_MARGIN_S",
    "FRAME_LENGTHS",
    "GYRO_FRAME_TYPE",
    "SYNC",
    "Decoded",
    "SerialSensor",
    "crc16_ccitt_false",
    "decode_ascii",
    "decode_binary",
    "encode_frame",
]

log = logging.getLogger(__name__)

_MAX_BUFFER = 1 << 16  # no line end / frame in 64 KiB: garbage, dropped


class SerialSensor(Driver):
    """A bridge on ``[sensor.serial] port``; see the module docstring and PROTOCOL.md."""

    name = "serial"

    def __init__(
        self,
        settings: SerialSettings,
        *,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        serial_factory: Callable[..., Any] | None = None,
    ) -> None:
        self.settings = settings
        self.port = settings.port
        self._clock_ns = clock_ns
        self._port = BridgePort(settings.port, settings.baud, serial_factory)
        self._buffer = b""
        self._columns: tuple[str, ...] = ()
        self._layout: tuple[str, ...] | None = None  # the columns the kernel's read was last set up for
        self._stamps = BridgeStamps(settings.format == "binary", settings.rate_hz)
        # ascii: the next bytes may start inside a line (after open, after dropping garbage): skip to a line end
        self._resync = True
        self._pending: list[SampleBlock] = []
        self._last_data_ns = 0
        scale = settings.scale
        low, high = sorted((settings.raw_min * scale, settings.raw_max * scale))
        self._range = (np.full(3, low), np.full(3, high))
        # Diagnostics (the reliability issue reads these); lost frames, restarts and clock jumps: _stamps.
        self.has_gyro = False  # the probe at open saw gyro samples (gx,gy,gz columns or gyro frames)
        self.resync_bytes = 0  # ascii: bytes skipped up to a line end after open or a resync (a cut line)
        self._last_sample_ns: int | None = None  # host time of the newest sample handed out
        self._margin = WakeMargin()  # after a read's last sample is due: the bridge's bursts (USB CDC ~2 ms)
        self.short_reads = 0  # reads that found fewer samples than asked for when due

    @property
    def lost_frames(self) -> int:
        return self._stamps.lost_frames

    @property
    def bad_crc(self) -> int:
        return self._stamps.bad_crc

    @property
    def noise_bytes(self) -> int:
        return self._stamps.noise_bytes

    @property
    def bad_lines(self) -> int:
        return self._stamps.bad_lines

    @property
    def restarts(self) -> int:
        return self._stamps.restarts

    @property
    def clock_jumps(self) -> int:
        return self._stamps.clock_jumps

    @property
    def waits(self) -> int:
        """Blocking waits (a sleep or a select with a timeout): tests count these, not time."""
        return self._port.waits

    @property
    def port_reads(self) -> int:
        return self._port.reads

    def open(self) -> None:
        s = self.settings
        self._port.open()
        self._buffer, self._resync = b"", True  # the first bytes after the reset may start inside a line
        if s.columns:
            self._columns = tuple(c.strip() for c in s.columns.split(","))
        try:
            self._probe()
        except BaseException:
            self.close()
            raise

    def _probe(self) -> None:
        """Listens for probe_s: checks the format and measures the rate; the data is kept."""
        s = self.settings
        stamps = self._stamps
        start_ns = self._clock_ns()
        self._last_data_ns = start_ns
        blocks = []
        measure = s.rate_hz <= 0
        stamps.probing = True
        try:
            while True:
                blocks.append(self._read_block(s.probe_s, allow_empty=True))
                got = sum(len(b) for b in blocks)
                waited_s = (self._clock_ns() - start_ns) / 1e9
                # Measuring from t_us: listen on until it has advanced over a few sample periods.
                timed = not (measure and self._device_time) or (stamps.probe_span_us > 0 and stamps.probe_periods >= 2)
                if got >= 2 and waited_s >= s.probe_s and timed:
                    break
                if waited_s >= s.timeout_s:
                    if got >= 2:
                        raise DriverError(
                            f"serial port {s.port}: t_us did not advance over {got} samples in {waited_s:.1f} s: "
                            "no sample rate (send the sample time in microseconds, drivers/PROTOCOL.md, "
                            "or set [sensor.serial] rate_hz)"
                        )
                    raise DriverError(
                        f"serial port {s.port}: no valid {s.format} samples in {waited_s:.1f} s "
                        f"(check the baud rate ({s.baud}), [sensor.serial] format and the bridge's power)"
                    )
        finally:
            stamps.probing = False
        self._pending = [b for b in blocks if len(b)]
        self.has_gyro = any(b.gyro_rad_s is not None for b in self._pending)
        listened_s = (self._clock_ns() - start_ns) / 1e9
        arrival_hz = (got + sum(g.lost for b in blocks for g in b.gaps)) / listened_s
        if s.rate_hz > 0:
            self.sample_rate_hz = float(s.rate_hz)
        elif self._device_time:
            # Sample periods (the counter's, incl. lost frames) per device second: a repeated or
            # jittery t_us cannot make it absurd, as the median interval could (1 ns: "1e9 Hz").
            self.sample_rate_hz = stamps.probe_periods / (stamps.probe_span_us / 1e6)
            if not 0.5 < self.sample_rate_hz / arrival_hz < 2.0:
                raise DriverError(
                    f"serial port {s.port}: t_us gives {self.sample_rate_hz:.6g} Hz but samples arrive at "
                    f"{arrival_hz:.6g} Hz (t_us must be the sample time in microseconds, drivers/PROTOCOL.md; "
                    "or set [sensor.serial] rate_hz)"
                )
        else:  # host arrival: samples over the time listened
            self.sample_rate_hz = float(got / listened_s)
        log.info(
            "serial %s: %s, %.1f Hz",
            s.port,
            s.format if s.format == "binary" else ",".join(self._columns),
            self.sample_rate_hz,
        )

    def close(self) -> None:
        if self._port.is_open:
            log.info(
                "serial %s: %d lost frames, %d bad CRC, %d noise bytes, %d bad lines, %d restarts, %d clock jumps",
                self.port,
                self.lost_frames,
                self.bad_crc,
                self.noise_bytes,
                self.bad_lines,
                self.restarts,
                self.clock_jumps,
            )
            self._port.close()

    def describe(self) -> str:
        gyro = " with gyro" if self.has_gyro else ""
        return f"serial {self.port} {self.settings.format} {self.sample_rate_hz:.6g} Hz{gyro}"

    def read(self, duration_s: float) -> SampleBlock:
        if self._pending:
            blocks, self._pending = self._pending, []
            return _concat(blocks, self._range)
        if self._last_sample_ns is None or self.sample_rate_hz <= 0:
            return self._read_block(duration_s)
        return self._read_when_due(duration_s)

    def _read_when_due(self, duration_s: float) -> SampleBlock:
        """The next ``duration_s`` of samples: one sleep until the last is due, one read of what is waiting.

        Short (the bridge's burst is late): waits on the port for the rest, at most ``duration_s``
        more, and reads again; what it has then is returned (empty blocks raise after timeout_s).
        """
        want = max(1, round(duration_s * self.sample_rate_hz))
        margin_ns = round(self._margin.for_read(duration_s) * 1e9)
        due_ns = self._last_sample_ns + round(want / self.sample_rate_hz * 1e9) + margin_ns
        now_ns = self._clock_ns()
        due_ns = min(due_ns, now_ns + round(duration_s * 1e9) + margin_ns)  # never a longer sleep than the read
        give_up_ns = max(due_ns, now_ns) + round(duration_s * 1e9)
        if due_ns > now_ns:
            self._port.waits += 1
            time.sleep((due_ns - now_ns) / 1e9)
        chunks = [self._buffer]
        binary = self.settings.format == "binary"
        got = self._buffer.count(SYNC) if binary else 0  # a frame begun in the last read ends in this one
        while True:
            data = self._port.read_waiting()
            chunks.append(data)
            got += data.count(SYNC) if binary else data.count(b"\n")
            if got >= want:
                break
            now_ns = self._clock_ns()
            if now_ns >= give_up_ns:
                break
            if len(chunks) == 2:  # the first read after the sleep was short
                self.short_reads += 1
                self._margin.short()
            self._port.wait_readable((give_up_ns - now_ns) / 1e9)
        if got >= want and len(chunks) == 2:
            self._margin.full()
        return self._finish_read(b"".join(chunks), allow_empty=False)

    def _read_block(self, duration_s: float, allow_empty: bool = False) -> SampleBlock:
        deadline = self._clock_ns() + round(duration_s * 1e9)
        chunks = [self._buffer]
        while True:
            remaining_s = (deadline - self._clock_ns()) / 1e9
            if remaining_s <= 0:
                break
            chunks.append(self._port.wait_and_read(remaining_s))
        return self._finish_read(b"".join(chunks), allow_empty)

    def _finish_read(self, data: bytes, allow_empty: bool) -> SampleBlock:
        host_ns = self._clock_ns()
        block = self._decode(data, host_ns)
        if len(block):
            self._last_data_ns = host_ns
            self._last_sample_ns = int(block.t_mono_ns[-1])
        elif not allow_empty and (host_ns - self._last_data_ns) / 1e9 > self.settings.timeout_s:
            raise DriverError(
                f"serial port {self.port}: no valid sample for {self.settings.timeout_s:g} s "
                "(bridge stopped or unplugged)"
            )
        return block

    def _decode(self, data: bytes, host_ns: int) -> SampleBlock:
        """One read's bytes (the kept rest of the last one first) to samples; the new rest is kept."""
        s = self.settings
        binary = s.format == "binary"
        if not binary:
            if self._resync:
                data = self._skip_to_line_end(data)
                if self._resync:
                    return _empty(self._range)
            if not self._columns:
                self._columns = auto_columns(data)
                if not self._columns:
                    self._buffer = data[-4096:]
                    return _empty(self._range)
            if self._columns != self._layout:
                self._stamps.set_layout(self._columns, s.scale, s.gyro_scale)
                self._layout = self._columns
        elif self._layout is None:
            self._stamps.set_layout((), s.scale, s.gyro_scale)
            self._layout = ()
        consumed, comments, stamped = self._stamps.read(data, host_ns, self.sample_rate_hz)
        for text in comments:
            log.info("serial %s: %s", self.port, text)
        self._buffer = data[consumed:]
        if len(self._buffer) > _MAX_BUFFER:
            self._buffer = b""
            self._resync = not binary  # and the line it ends inside
        if stamped is None:
            return _empty(self._range)
        return SampleBlock(
            t_mono_ns=stamped.t_mono_ns,
            accel_raw=stamped.raw,
            temp_c=stamped.temp_c,
            gyro_rad_s=stamped.gyro,
            range_low=self._range[0],
            range_high=self._range[1],
            gaps=stamped.gaps,
        )

    def _skip_to_line_end(self, data: bytes) -> bytes:
        """ascii after open or a resync: drops the bytes up to and including the first line end.

        They may be the tail of a line whose start was never received (``52,0,999`` from
        ``-52,0,999``), which would parse as a sample. No line end yet: all of it is dropped.
        """
        cut = data.find(b"\n") + 1
        if cut == 0:
            self.resync_bytes += len(data)
            return b""
        self.resync_bytes += cut
        self._resync = False
        return data[cut:]

    @property
    def _device_time(self) -> bool | None:
        if self.settings.format == "binary":
            return True
        return ("t_us" in self._columns) if self._columns else None


def _empty(ranges: tuple[np.ndarray, np.ndarray]) -> SampleBlock:
    return SampleBlock(np.zeros(0, np.int64), np.zeros((0, 3)), range_low=ranges[0], range_high=ranges[1])


def _concat(blocks: list[SampleBlock], ranges: tuple[np.ndarray, np.ndarray]) -> SampleBlock:
    if len(blocks) == 1:
        return blocks[0]
    temps = [b.temp_c for b in blocks]
    gyros = [b.gyro_rad_s if b.gyro_rad_s is not None else np.full((len(b), 3), np.nan) for b in blocks]
    has_gyro = any(b.gyro_rad_s is not None for b in blocks)
    return SampleBlock(
        t_mono_ns=np.concatenate([b.t_mono_ns for b in blocks]),
        accel_raw=np.concatenate([b.accel_raw for b in blocks]),
        temp_c=np.concatenate(temps) if all(t is not None for t in temps) else None,  # type: ignore[arg-type]
        gyro_rad_s=np.concatenate(gyros) if has_gyro else None,
        range_low=ranges[0],
        range_high=ranges[1],
        gaps=tuple(g for b in blocks for g in b.gaps),
    )
