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

import errno
import logging
import os
import re
import select
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tiltlink.drivers.base import Driver, DriverError
from tiltlink.drivers.timing import ClockMap

from tiltlink.config import IioSettings
from tiltlink.samples import GAP_CLOCK_JUMP, Gap, SampleBlock

log = logging.getLogger(__name__)

AXES = ("x", "y", "z")
GYRO_CHANNELS = tuple(f"in_anglvel_{a}" for a in AXES)
_TYPE = re.compile(r"^(be|le):([su])(\d+)/(\d+)(?:X(\d+))?>>(\d+)$")


@dataclass(frozen=True)
class ScanElement:
    """One channel of a scan: where it sits and how to decode it (``*_index``, ``*_type``)."""

    name: str  # e.g. "in_accel_x", "in_timestamp"
    index: int
    big_endian: bool
    signed: bool
    bits: int
    storage_bytes: int
    shift: int
    offset_bytes: int = 0

    @classmethod
    def parse(cls, name: str, index: int, type_text: str) -> ScanElement:
        m = _TYPE.match(type_text.strip())
        if not m or int(m.group(4)) not in (8, 16, 32, 64):
            raise DriverError(f"IIO scan element {name}: cannot decode type {type_text.strip()!r}")
        if m.group(5) and int(m.group(5)) != 1:
            raise DriverError(f"IIO scan element {name}: repeated elements ({type_text.strip()}) are not supported")
        return cls(
            name=name,
            index=index,
            big_endian=m.group(1) == "be",
            signed=m.group(2) == "s",
            bits=int(m.group(3)),
            storage_bytes=int(m.group(4)) // 8,
            shift=int(m.group(6)),
        )

    def decode(self, scans: np.ndarray) -> np.ndarray:
        """(N, scan_bytes) uint8 -> (N,) int64 values of this element."""
        raw = np.ascontiguousarray(scans[:, self.offset_bytes : self.offset_bytes + self.storage_bytes])
        dtype = np.dtype(f"{'>' if self.big_endian else '<'}u{self.storage_bytes}")
        value = raw.view(dtype)[:, 0].astype(np.uint64) >> np.uint64(self.shift)
        if self.bits < 64:
            value &= np.uint64((1 << self.bits) - 1)
        if not self.signed:
            return value.astype(np.int64)
        signed = value.astype(np.int64)  # a 64-bit pattern reinterpreted, two's complement
        if self.bits < 64:
            signed = np.where(signed >= (1 << (self.bits - 1)), signed - (1 << self.bits), signed)
        return signed

    @property
    def raw_limits(self) -> tuple[int, int]:
        if self.signed:
            return -(1 << (self.bits - 1)), (1 << (self.bits - 1)) - 1
        return 0, (1 << self.bits) - 1


def layout(elements: list[ScanElement]) -> tuple[list[ScanElement], int]:
    """Kernel scan layout (iio_compute_scan_bytes): by index, each aligned to its own size."""
    placed, offset, largest = [], 0, 1
    for element in sorted(elements, key=lambda e: e.index):
        size = element.storage_bytes
        offset = (offset + size - 1) // size * size
        placed.append(ScanElement(**{**element.__dict__, "offset_bytes": offset}))
        offset += size
        largest = max(largest, size)
    return placed, (offset + largest - 1) // largest * largest


def _read_text(path: Path) -> str:
    with open(path, encoding="ascii") as f:  # opened per read: sysfs attributes are re-read from 0
        return f.read().strip()


def _read_number(path: Path) -> float:
    return float(_read_text(path))


def has_gyro(device_dir: Path) -> bool:
    """True when the device has all three in_anglvel channels (sysfs attributes or scan elements)."""
    scan = device_dir / "scan_elements"
    return all((device_dir / f"{c}_raw").exists() for c in GYRO_CHANNELS) or all(
        (scan / f"{c}_en").exists() for c in GYRO_CHANNELS
    )


def list_devices(root: str | Path) -> list[tuple[Path, str]]:
    """[(device dir, name)] of IIO accelerometers under root, in index order."""
    base = Path(root) / "sys" / "bus" / "iio" / "devices"
    found = []
    if not base.is_dir():
        return found
    for path in sorted(base.glob("iio:device*"), key=lambda p: int(p.name[len("iio:device") :] or 0)):
        if (path / "in_accel_x_raw").exists() or (path / "scan_elements" / "in_accel_x_en").exists():
            try:
                name = _read_text(path / "name")
            except OSError:
                name = "?"
            found.append((path, name))
    return found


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
        self._last_t_ns: int | None = None
        self.clock_jumps = 0  # timestamps that went back (or, CLOCK_REALTIME, off the host clock): resynced
        self._stamp_correction_ns = 0  # added to the stamps since the last jump, so that they go on
        self._realtime_to_mono_ns = 0
        self.range_low = np.full(3, -np.inf)
        self.range_high = np.full(3, np.inf)
        self._has_gyro = False

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> None:
        self.device_dir, self.device_name = self._select()
        d = self.device_dir
        try:
            self._scale = np.array([self._channel_number(axis, "scale", 1.0) for axis in AXES])
            self._offset = np.array([self._channel_number(axis, "offset", 0.0) for axis in AXES])
            self._has_temp = (d / "in_temp_raw").exists()
            self._temp_scale = self._number_or(d / "in_temp_scale", 1.0)  # to milli-degC
            self._temp_offset = self._number_or(d / "in_temp_offset", 0.0)
            self._gyro_scale = np.array([self._channel_number(axis, "scale", 1.0, "anglvel") for axis in AXES])
            self._gyro_offset = np.array([self._channel_number(axis, "offset", 0.0, "anglvel") for axis in AXES])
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

    def _select(self) -> tuple[Path, str]:
        want = self.settings.device.strip()
        devices = list_devices(self.root)
        where = self.root / "sys" / "bus" / "iio" / "devices"
        if not devices:
            raise DriverError(
                f"no IIO accelerometer under {where} "
                "(is the kernel driver loaded? `tiltlink sensors` lists what is found)"
            )
        if not want:
            return devices[0]
        by_index = want[len("iio:device") :] if want.startswith("iio:device") else want
        for path, name in devices:
            if (by_index.isdigit() and path.name == f"iio:device{int(by_index)}") or name == want:
                return path, name
        listing = ", ".join(f"{name} ({path.name})" for path, name in devices)
        raise DriverError(f"[sensor.iio] device {want!r}: no such IIO accelerometer; found: {listing}")

    def _channel_number(self, axis: str, what: str, default: float, kind: str = "accel") -> float:
        d = self.device_dir
        assert d is not None
        for path in (d / f"in_{kind}_{axis}_{what}", d / f"in_{kind}_{what}"):
            if path.exists():
                return _read_number(path)
        return default

    @staticmethod
    def _number_or(path: Path, default: float) -> float:
        return _read_number(path) if path.exists() else default

    def _device_rate(self) -> float:
        d = self.device_dir
        assert d is not None
        for path in (d / "sampling_frequency", d / "in_accel_sampling_frequency"):
            if path.exists():
                return _read_number(path)
        return 0.0

    def _write(self, relative: str, value: str) -> None:
        assert self.device_dir is not None
        path = self.device_dir / relative
        try:
            with open(path, "w", encoding="ascii") as f:
                f.write(value)
        except OSError as exc:
            raise DriverError(
                f"IIO {self.device_dir.name} ({self.device_name}): cannot write {value!r} to "
                f"{relative}: {exc.strerror or exc}"
            ) from exc

    def _open_sysfs(self) -> None:
        if self.settings.rate_hz > 0 and self._device_rate():
            self._set_rate()
        rate = self.settings.rate_hz or self._device_rate() or 100.0
        self.sample_rate_hz = float(rate)
        d = self._dir
        self._raw_paths = [d / f"in_accel_{axis}_raw" for axis in AXES]
        self._temp_path = d / "in_temp_raw"
        self._gyro_paths = [d / f"{c}_raw" for c in GYRO_CHANNELS]
        self._has_gyro = all(p.exists() for p in self._gyro_paths)
        scan = d / "scan_elements"
        if (scan / "in_accel_x_type").exists():
            self._set_ranges(
                [ScanElement.parse(f"in_accel_{a}", 0, _read_text(scan / f"in_accel_{a}_type")) for a in AXES]
            )
        self._next_poll_ns = self._clock_ns()

    def _set_rate(self) -> None:
        shared = (self._dir / "sampling_frequency").exists()
        name = "sampling_frequency" if shared else "in_accel_sampling_frequency"
        self._write(name, f"{self.settings.rate_hz:g}")
        got = self._device_rate()
        if abs(got - self.settings.rate_hz) > 1e-6 * self.settings.rate_hz:
            raise DriverError(
                f"IIO {self.device_name}: sampling_frequency reads {got:g} Hz after writing "
                f"{self.settings.rate_hz:g} Hz (see sampling_frequency_available)"
            )

    def _open_buffered(self) -> None:
        s, d = self.settings, self.device_dir
        assert d is not None
        scan = d / "scan_elements"
        node = self.root / "dev" / d.name
        if not scan.is_dir():
            raise DriverError(
                f'IIO {d.name} ({self.device_name}) has no scan_elements: use [sensor.iio] mode = "sysfs"'
            )
        buffer = "buffer" if (d / "buffer").is_dir() else "buffer0"
        self._write(f"{buffer}/enable", "0")
        channels = [f"in_accel_{a}" for a in AXES]
        self._has_gyro = all((scan / f"{c}_en").exists() for c in GYRO_CHANNELS)
        gyro = list(GYRO_CHANNELS) if self._has_gyro else []
        extra = gyro + [c for c in ("in_temp", "in_timestamp") if (scan / f"{c}_en").exists()]
        for entry in sorted(scan.glob("*_en")):  # only ours: not a magnetometer, not a lone gyro axis
            self._write(f"scan_elements/{entry.name}", "1" if entry.name[:-3] in channels + extra else "0")
        elements = [
            ScanElement.parse(c, int(_read_text(scan / f"{c}_index")), _read_text(scan / f"{c}_type"))
            for c in channels + extra
        ]
        self._elements, self._scan_bytes = layout(elements)
        self._by_name = {e.name: e for e in self._elements}
        self._set_ranges([self._by_name[c] for c in channels])
        if s.trigger:
            if not (d / "trigger" / "current_trigger").exists():
                raise DriverError(
                    f"IIO {d.name} ({self.device_name}) takes no trigger; leave [sensor.iio] trigger empty"
                )
            self._write("trigger/current_trigger", s.trigger)
        if s.rate_hz > 0:
            self._set_rate()
        self.sample_rate_hz = float(s.rate_hz or self._device_rate())
        if not self.sample_rate_hz > 0:
            raise DriverError(f"IIO {self.device_name}: no sampling_frequency attribute; set [sensor.iio] rate_hz")
        self._timestamp_is_realtime = False
        if "in_timestamp" in self._by_name:
            if (d / "current_timestamp_clock").exists():
                self._write("current_timestamp_clock", "monotonic")
            else:  # kernels before 4.10 stamp with CLOCK_REALTIME
                self._timestamp_is_realtime = True
                self._realtime_to_mono_ns = time.monotonic_ns() - time.time_ns()
        self._write(f"{buffer}/length", str(s.buffer_samples))
        if (d / buffer / "watermark").exists():  # wake up for ~5 ms of scans, not for every one
            watermark = max(1, min(s.buffer_samples // 2, round(self.sample_rate_hz * 0.005)))
            self._write(f"{buffer}/watermark", str(watermark))
        self._buffer_attr = buffer
        try:
            self._fd = os.open(node, os.O_RDONLY | os.O_NONBLOCK)
        except FileNotFoundError:
            raise DriverError(
                f'{node} does not exist (no buffered interface; try [sensor.iio] mode = "sysfs")'
            ) from None
        except OSError as exc:
            if exc.errno == errno.EBUSY:
                raise DriverError(f"{node} is busy: another program reads this IIO buffer") from exc
            if exc.errno == errno.EACCES:
                raise DriverError(f"{node}: permission denied (a udev rule or the iio group)") from exc
            raise
        self._write(f"{buffer}/enable", "1")
        log.info(
            "IIO %s (%s): %d-byte scans %s at %g Hz",
            d.name,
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
                rows.append([_read_number(p) for p in self._raw_paths])
                if self._has_temp:
                    temps.append(_read_number(self._temp_path))
                if self._has_gyro:
                    gyros.append([_read_number(p) for p in self._gyro_paths])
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
        assert self._fd is not None
        deadline = self._clock_ns() + round(duration_s * 1e9)
        chunks = [self._pending]
        poller = select.poll()
        poller.register(self._fd, select.POLLIN | select.POLLPRI)
        while True:
            remaining_ms = (deadline - self._clock_ns()) / 1e6
            if remaining_ms <= 0:
                break
            poller.poll(max(1, int(remaining_ms)))
            try:
                data = os.read(self._fd, max(self._scan_bytes, self._scan_bytes * self.settings.buffer_samples))
            except BlockingIOError:
                continue
            except OSError as exc:  # ENODEV: the device was removed
                raise self._gone(exc) from exc
            if not data:
                raise DriverError(f"{self._where}: device gone (end of stream)")
            chunks.append(data)
        host_ns = self._clock_ns()
        data = b"".join(chunks)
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
            t_ns = self._by_name["in_timestamp"].decode(scans)
            if self._timestamp_is_realtime:  # the offset follows a step of the wall clock (NTP, RTC)
                self._realtime_to_mono_ns = time.monotonic_ns() - time.time_ns()
                t_ns = t_ns + self._realtime_to_mono_ns
            stamps_ns = t_ns
            t_ns = stamps_ns + self._stamp_correction_ns
            if self._stamp_correction_ns and t_ns[-1] > host_ns:  # a correction from a delayed read: lowered
                self._stamp_correction_ns -= int(t_ns[-1] - host_ns)
                t_ns = stamps_ns + self._stamp_correction_ns
            if not self._plausible(t_ns, host_ns):  # the stamps jumped: back to the raw ones, or resynced
                t_ns = stamps_ns if self._plausible(stamps_ns, host_ns) else self._resync_times(n, host_ns)
                self._stamp_correction_ns = int(t_ns[-1] - stamps_ns[-1])
                self.clock_jumps += 1
                log.warning("%s: timestamps jumped; sample times resynced", self._where)
                gaps = (Gap(int(t_ns[0]), 0, GAP_CLOCK_JUMP),)
            self._last_t_ns = int(t_ns[-1])
        else:
            t_ns = self._index_times(n, host_ns)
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

    def _plausible(self, t_ns: np.ndarray, host_ns: int) -> bool:
        """Kernel timestamps that go on from the last ones; CLOCK_REALTIME ones also within the host's reach.

        CLOCK_MONOTONIC stamps (the usual case) are the host's own clock: only a step back shows a fault.
        CLOCK_REALTIME stamps (kernels before 4.10) jump with the wall clock: a stamp later than the
        read, or older than the kernel buffer plus a second, is a jump.
        """
        if np.any(np.diff(t_ns) <= 0) or (self._last_t_ns is not None and t_ns[0] <= self._last_t_ns):
            return False
        if self._timestamp_is_realtime:
            backlog_ns = round(1e9 * (self.settings.buffer_samples / self.sample_rate_hz + 1.0))
            return bool(t_ns[-1] <= host_ns + 5_000_000 and t_ns[0] >= host_ns - backlog_ns)
        return True

    def _resync_times(self, n: int, host_ns: int) -> np.ndarray:
        """A block whose stamps jumped: the nominal spacing, the last sample at the read, after the last time."""
        period_ns = 1e9 / self.sample_rate_hz
        t = host_ns - np.round(period_ns * np.arange(n - 1, -1, -1)).astype(np.int64)
        if self._last_t_ns is not None:
            t = np.maximum(t, self._last_t_ns + 1 + np.arange(n, dtype=np.int64))
        return t
