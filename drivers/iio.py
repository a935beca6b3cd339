"""The ``iio`` driver: a Linux industrial-I/O accelerometer, through sysfs or the buffered device.

The kernel has IIO drivers for most accelerometers (adxl345, adxl355, adxl372, lis3dh via
st_accel, mpu6050 via inv_mpu6050, bmi160, bmi088, sca3300, ...). This driver reads any of them
by the IIO ABI (Documentation/ABI/testing/sysfs-bus-iio), under ``[sensor.iio] root``
(``/`` on a real system; tests point it at a directory laid out the same way):

* device: ``ROOT/sys/bus/iio/devices/iio:deviceN`` with ``name``, picked by name, index or as
  the first one that has ``in_accel_x_raw`` or ``scan_elements/in_accel_x_en``.
* values: ``(raw + offset) * scale`` with ``in_accel_{x,y,z}_{scale,offset}`` or the shared
  ``in_accel_{scale,offset}``: m/s^2, the IIO unit for acceleration (driver unit m/s^2, so
  ``[calibration] gain`` is about 9.80665). Temperature ``in_temp_*``: milli-degC -> degC.
* ``mode = "sysfs"``: polls ``in_accel_{x,y,z}_raw`` at ``rate_hz`` (or the device's
  ``sampling_frequency``) on the host clock, one sample per poll. For low rates (<= ~200 Hz).
* ``mode = "buffered"``: full rate. Enables ``scan_elements/in_accel_{x,y,z}_en`` (and
  ``in_temp_en`` and ``in_timestamp_en`` where they exist), sets ``trigger/current_trigger``
  (if given), ``sampling_frequency`` (if given), ``buffer/length``, ``current_timestamp_clock =
  monotonic``, then ``buffer/enable = 1``, and reads ``ROOT/dev/iio:deviceN``: scans laid out
  by ``*_index``, each element aligned to its storage size, the scan padded to the largest one,
  each decoded by its ``*_type`` (``[be|le]:[s|u]bits/storagebits>>shift``), with numpy over
  whole reads. Times: the timestamp channel (kernel CLOCK_MONOTONIC, the same clock as
  ``time.monotonic_ns``) when there is one; otherwise the sample index at the device's rate mapped
  to the host clock (``timing.ClockMap``).
* gyro: when the device has all three ``in_anglvel_{x,y,z}`` channels (``_raw`` in sysfs mode,
  ``scan_elements/in_anglvel_*_en`` in buffered mode), they are read too, ``(raw + offset) * scale``
  with ``in_anglvel_{x,y,z}_{scale,offset}`` or the shared ``in_anglvel_{scale,offset}``: rad/s,
  the IIO unit for angular velocity, on the chip's axes (``SampleBlock.gyro_rad_s``).
"""

from __future__ import annotations

import logging
import os
import select
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from tiltlink.drivers.base import Driver, DriverError
from tiltlink.drivers.iio_abi import (
    AXES,
    GYRO_CHANNELS,
    ScanElement,
    channel_number,
    device_rate,
    number_or,
    read_number,
    read_text,
    select_device,
)
from tiltlink.drivers.iio_setup import prepare_buffer, set_rate, write_attribute
from tiltlink.drivers.iio_stamps import KernelStamps
from tiltlink.drivers.timing import ClockMap, WakeMargin

from tiltlink.config import IioSettings
from tiltlink.samples import GAP_CLOCK_JUMP, Gap, SampleBlock

log = logging.getLogger(__name__)


class IioSensor(Driver):
    """See the module docstring."""

    name = "iio"
    unit = "m/s^2"

    def __init__(
        self,
        settings: IioSettings,
        *,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.settings = settings
        self.root = Path(settings.root)
        self._clock_ns = clock_ns
        self._sleep = sleep
        self.device_dir: Path | None = None
        self.device_name = ""
        self._fd: int | None = None
        self._pending = b""
        self._clock = ClockMap()
        self._index = 0
        self._next_poll_ns = 0
        self._last_data_ns = 0
        self._last_sample_ns: int | None = None  # time of the newest sample handed out (buffered)
        self._margin = WakeMargin()
        self.waits = 0  # buffered: sleeps and polls with a timeout (wake-ups), counted for the tests
        self.node_reads = 0  # buffered: reads of the device node
        self.short_reads = 0
        self._stamps = KernelStamps(realtime=False, backlog_s=0.0)  # buffered: the kernel's timestamp channel
        self.range_low = np.full(3, -np.inf)
        self.range_high = np.full(3, np.inf)
        self._has_gyro = False

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> None:
        self.device_dir, self.device_name = select_device(self.root, self.settings.device)
        d = self.device_dir
        try:
            self._scale = np.array([channel_number(d, axis, "scale", 1.0) for axis in AXES])
            self._offset = np.array([channel_number(d, axis, "offset", 0.0) for axis in AXES])
            self._has_temp = (d / "in_temp_raw").exists()
            self._temp_scale = number_or(d / "in_temp_scale", 1.0)  # to milli-degC
            self._temp_offset = number_or(d / "in_temp_offset", 0.0)
            self._gyro_scale = np.array([channel_number(d, axis, "scale", 1.0, "anglvel") for axis in AXES])
            self._gyro_offset = np.array([channel_number(d, axis, "offset", 0.0, "anglvel") for axis in AXES])
            if self.settings.mode == "buffered":
                self._open_buffered()
            else:
                self._open_sysfs()
        except OSError as exc:
            self.close()
            raise self._gone(exc) from exc
        except BaseException:
            self.close()
            raise
        self._last_data_ns = self._clock_ns()

    def _write(self, relative: str, value: str) -> None:
        write_attribute(self._dir, self.device_name, relative, value)

    def _open_sysfs(self) -> None:
        if self.settings.rate_hz > 0 and device_rate(self._dir):
            set_rate(self._dir, self.device_name, self.settings.rate_hz)
        rate = self.settings.rate_hz or device_rate(self._dir) or 100.0
        self.sample_rate_hz = float(rate)
        d = self._dir
        self._raw_paths = [d / f"in_accel_{axis}_raw" for axis in AXES]
        self._temp_path = d / "in_temp_raw"
        self._gyro_paths = [d / f"{c}_raw" for c in GYRO_CHANNELS]
        self._has_gyro = all(p.exists() for p in self._gyro_paths)
        scan = d / "scan_elements"
        if (scan / "in_accel_x_type").exists():
            self._set_ranges(
                [ScanElement.parse(f"in_accel_{a}", 0, read_text(scan / f"in_accel_{a}_type")) for a in AXES]
            )
        self._next_poll_ns = self._clock_ns()

    def _open_buffered(self) -> None:
        setup = prepare_buffer(self.root, self._dir, self.device_name, self.settings)
        self._elements, self._scan_bytes = setup.elements, setup.scan_bytes
        self._by_name = {e.name: e for e in self._elements}
        self._set_ranges([self._by_name[f"in_accel_{a}"] for a in AXES])
        self._has_gyro = setup.has_gyro
        self.sample_rate_hz = setup.sample_rate_hz
        self._stamps.realtime = setup.realtime_stamps
        self._stamps.backlog_ns = round(1e9 * (self.settings.buffer_samples / self.sample_rate_hz + 1.0))
        self._buffer_attr = setup.buffer_attr
        self._fd = setup.fd
        self._write(f"{setup.buffer_attr}/enable", "1")
        log.info(
            "IIO %s (%s): %d-byte scans %s at %g Hz",
            self._dir.name,
            self.device_name,
            self._scan_bytes,
            ",".join(e.name for e in self._elements),
            self.sample_rate_hz,
        )

    def _set_ranges(self, elements: list[ScanElement]) -> None:
        low = np.array([e.raw_limits[0] for e in elements], dtype=np.float64)
        high = np.array([e.raw_limits[1] for e in elements], dtype=np.float64)
        a, b = (low + self._offset) * self._scale, (high + self._offset) * self._scale
        self.range_low, self.range_high = np.minimum(a, b), np.maximum(a, b)

    def close(self) -> None:
        if self._fd is not None:
            try:
                self._write(f"{self._buffer_attr}/enable", "0")
            except DriverError:
                log.debug("IIO %s: could not disable the buffer (device gone)", self.device_name)
            os.close(self._fd)
            self._fd = None

    @property
    def clock_jumps(self) -> int:
        """Timestamps that went back (or, CLOCK_REALTIME, off the host clock): resynced."""
        return self._stamps.jumps

    def describe(self) -> str:
        where = self.device_dir.name if self.device_dir else "?"
        gyro = " with gyro" if self._has_gyro else ""
        return f"iio {where} ({self.device_name}) {self.settings.mode} {self.sample_rate_hz:g} Hz{gyro}"

    @property
    def _dir(self) -> Path:
        if self.device_dir is None:
            raise RuntimeError("IioSensor used before open()")  # a programming error, not a user's
        return self.device_dir

    @property
    def _where(self) -> str:
        return f"IIO {self.device_dir.name if self.device_dir else '?'} ({self.device_name})"

    def _gone(self, exc: OSError) -> DriverError:
        return DriverError(f"{self._where}: device gone ({exc.strerror or exc})")

    # ------------------------------------------------------------------ reading

    def read(self, duration_s: float) -> SampleBlock:
        if self.settings.mode == "buffered":
            return self._read_buffered(duration_s)
        return self._read_sysfs(duration_s)

    def _read_sysfs(self, duration_s: float) -> SampleBlock:
        deadline = self._clock_ns() + round(duration_s * 1e9)
        period_ns = round(1e9 / self.sample_rate_hz)
        times, rows, temps, gyros = [], [], [], []
        while True:  # polls on the grid in [now, deadline)
            now = self._clock_ns()
            if self._next_poll_ns >= deadline or (now >= deadline and rows):
                if deadline > now:  # paced: a read covers its duration
                    self._sleep((deadline - now) / 1e9)
                break
            if self._next_poll_ns > now:
                self._sleep((self._next_poll_ns - now) / 1e9)
            try:
                rows.append([read_number(p) for p in self._raw_paths])
                if self._has_temp:
                    temps.append(read_number(self._temp_path))
                if self._has_gyro:
                    gyros.append([read_number(p) for p in self._gyro_paths])
            except OSError as exc:
                raise self._gone(exc) from exc
            except ValueError as exc:
                raise DriverError(f"IIO {self.device_name}: unreadable value ({exc})") from exc
            times.append(self._clock_ns())
            self._next_poll_ns += period_ns
            if self._next_poll_ns < times[-1] - 10 * period_ns:  # fell far behind: do not burst
                self._next_poll_ns = times[-1] + period_ns
        raw = np.array(rows, dtype=np.float64).reshape(-1, 3)
        t_ns = self._index_times(len(rows), times[-1]) if rows else np.zeros(0, np.int64)
        temp = (np.array(temps) + self._temp_offset) * self._temp_scale / 1000.0 if self._has_temp else None
        gyro = None
        if self._has_gyro:
            gyro = (np.array(gyros, dtype=np.float64).reshape(-1, 3) + self._gyro_offset) * self._gyro_scale
        return SampleBlock(
            t_ns,
            (raw + self._offset) * self._scale,
            temp_c=temp,
            range_low=self.range_low,
            range_high=self.range_high,
            gyro_rad_s=gyro,
        )

    def _index_times(self, n: int, host_ns: int) -> np.ndarray:
        index = self._index + np.arange(n)
        self._index += n
        self._clock.observe(float(index[-1]) / self.sample_rate_hz, host_ns)
        return self._clock.to_host_ns(index / self.sample_rate_hz)

    def _read_buffered(self, duration_s: float) -> SampleBlock:
        """Once the newest sample's time is known: one sleep until the read's last sample is due
        (plus a ``WakeMargin``), one read of what the buffer holds; a short read polls for the rest,
        for at most ``duration_s`` more. Before that (the first read), polls until ``duration_s``."""
        assert self._fd is not None
        poller = select.poll()
        poller.register(self._fd, select.POLLIN | select.POLLPRI)
        chunks = [self._pending]
        now_ns = self._clock_ns()
        if self._last_sample_ns is None:
            deadline = now_ns + round(duration_s * 1e9)
            while (remaining_ms := (deadline - self._clock_ns()) / 1e6) > 0:
                self.waits += 1
                poller.poll(max(1, int(remaining_ms)))
                chunks.append(self._read_node())
            return self._decode_buffered(b"".join(chunks))
        want = max(1, round(duration_s * self.sample_rate_hz))
        margin_ns = round(self._margin.for_read(duration_s) * 1e9)
        due_ns = self._last_sample_ns + round(want / self.sample_rate_hz * 1e9) + margin_ns
        due_ns = min(due_ns, now_ns + round(duration_s * 1e9) + margin_ns)  # stamps ahead of the host: no long sleep
        give_up_ns = max(due_ns, now_ns) + round(duration_s * 1e9)
        if due_ns > now_ns:
            self.waits += 1
            self._sleep((due_ns - now_ns) / 1e9)
        got = len(self._pending)
        while True:
            chunks.append(self._read_node())
            got += len(chunks[-1])
            if got >= want * self._scan_bytes:
                if len(chunks) == 2:
                    self._margin.full()
                break
            now_ns = self._clock_ns()
            if now_ns >= give_up_ns:
                break
            if len(chunks) == 2:  # the first read after the sleep was short
                self.short_reads += 1
                self._margin.short()
            self.waits += 1
            poller.poll(max(1, round((give_up_ns - now_ns) / 1e6)))
        return self._decode_buffered(b"".join(chunks))

    def _read_node(self) -> bytes:
        """What the kernel buffer holds now, without waiting."""
        self.node_reads += 1
        try:
            data = os.read(self._fd, max(self._scan_bytes, self._scan_bytes * self.settings.buffer_samples))
        except BlockingIOError:
            return b""
        except OSError as exc:  # ENODEV: the device was removed
            raise self._gone(exc) from exc
        if not data:
            raise DriverError(f"{self._where}: device gone (end of stream)")
        return data

    def _decode_buffered(self, data: bytes) -> SampleBlock:
        host_ns = self._clock_ns()
        n = len(data) // self._scan_bytes
        self._pending = data[n * self._scan_bytes :]
        if n == 0:
            if (host_ns - self._last_data_ns) / 1e9 > self.settings.timeout_s:
                raise DriverError(
                    f"{self._where}: no data for {self.settings.timeout_s:g} s (trigger stopped or device gone)"
                )
            return SampleBlock(
                np.zeros(0, np.int64), np.zeros((0, 3)), range_low=self.range_low, range_high=self.range_high
            )
        self._last_data_ns = host_ns
        scans = np.frombuffer(data, dtype=np.uint8, count=n * self._scan_bytes).reshape(n, self._scan_bytes)
        raw = np.column_stack([self._by_name[f"in_accel_{a}"].decode(scans) for a in AXES]).astype(np.float64)
        gaps: tuple[Gap, ...] = ()
        if "in_timestamp" in self._by_name:
            stamps_ns = self._by_name["in_timestamp"].decode(scans)
            t_ns, jumped = self._stamps.host_times(stamps_ns, host_ns, self.sample_rate_hz)
            if jumped:
                log.warning("%s: timestamps jumped; sample times resynced", self._where)
                gaps = (Gap(int(t_ns[0]), 0, GAP_CLOCK_JUMP),)
        else:
            t_ns = self._index_times(n, host_ns)
        self._last_sample_ns = int(t_ns[-1])
        temp = None
        if "in_temp" in self._by_name:
            temp = (self._by_name["in_temp"].decode(scans) + self._temp_offset) * self._temp_scale / 1000.0
        gyro = None
        if self._has_gyro:
            gyro = np.column_stack([self._by_name[c].decode(scans) for c in GYRO_CHANNELS]).astype(np.float64)
            gyro = (gyro + self._gyro_offset) * self._gyro_scale
        return SampleBlock(
            t_ns,
            (raw + self._offset) * self._scale,
            temp_c=temp,
            range_low=self.range_low,
            range_high=self.range_high,
            gaps=gaps,
            gyro_rad_s=gyro,
        )


__all__ = [
    "IioSensor",
]
