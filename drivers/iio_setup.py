"""An IIO device set up for reading: attribute writes, the sampling rate, the buffer prepared and its node opened."""

from __future__ import annotations

import errno
import os
from dataclasses import dataclass
from pathlib import Path

from tiltlink.drivers.base import DriverError
from tiltlink.drivers.iio_abi import AXES, GYRO_CHANNELS, ScanElement, device_rate, layout, read_text

from tiltlink.config import IioSettings

__all__ = ["BufferSetup", "prepare_buffer", "set_rate", "write_attribute"]


@dataclass(frozen=True)
class BufferSetup:
    """A prepared (not yet enabled) IIO buffer: the scan layout, the rate, the timestamp clock, the open node."""

    elements: list[ScanElement]  # in scan order, with their byte offsets
    scan_bytes: int
    has_gyro: bool
    sample_rate_hz: float
    realtime_stamps: bool  # the timestamp channel is CLOCK_REALTIME (kernels before 4.10)
    buffer_attr: str  # "buffer" or "buffer0": where enable, length and watermark are
    fd: int  # the device node, opened non-blocking


def write_attribute(device_dir: Path, device_name: str, relative: str, value: str) -> None:
    """Writes one sysfs attribute of the device; a failure is a DriverError naming the device and the attribute."""
    path = device_dir / relative
    try:
        with open(path, "w", encoding="ascii") as f:
            f.write(value)
    except OSError as exc:
        raise DriverError(
            f"IIO {device_dir.name} ({device_name}): cannot write {value!r} to {relative}: {exc.strerror or exc}"
        ) from exc


def set_rate(device_dir: Path, device_name: str, rate_hz: float) -> None:
    """Writes the sampling frequency (shared or the accelerometer's) and checks that the device took it."""
    shared = (device_dir / "sampling_frequency").exists()
    name = "sampling_frequency" if shared else "in_accel_sampling_frequency"
    write_attribute(device_dir, device_name, name, f"{rate_hz:g}")
    got = device_rate(device_dir)
    if abs(got - rate_hz) > 1e-6 * rate_hz:
        raise DriverError(
            f"IIO {device_name}: sampling_frequency reads {got:g} Hz after writing "
            f"{rate_hz:g} Hz (see sampling_frequency_available)"
        )


def prepare_buffer(root: Path, d: Path, device_name: str, s: IioSettings) -> BufferSetup:
    """Everything for buffered reading but ``buffer/enable``: the scan elements, trigger, rate, clock, length, node."""
    scan = d / "scan_elements"
    node = root / "dev" / d.name
    if not scan.is_dir():
        raise DriverError(f'IIO {d.name} ({device_name}) has no scan_elements: use [sensor.iio] mode = "sysfs"')
    buffer = "buffer" if (d / "buffer").is_dir() else "buffer0"
    write_attribute(d, device_name, f"{buffer}/enable", "0")
    channels = [f"in_accel_{a}" for a in AXES]
    has_gyro = all((scan / f"{c}_en").exists() for c in GYRO_CHANNELS)
    gyro = list(GYRO_CHANNELS) if has_gyro else []
    extra = gyro + [c for c in ("in_temp", "in_timestamp") if (scan / f"{c}_en").exists()]
    for entry in sorted(scan.glob("*_en")):  # only ours: not a magnetometer, not a lone gyro axis
        write_attribute(
            d, device_name, f"scan_elements/{entry.name}", "1" if entry.name[:-3] in channels + extra else "0"
        )
    elements = [
        ScanElement.parse(c, int(read_text(scan / f"{c}_index")), read_text(scan / f"{c}_type"))
        for c in channels + extra
    ]
    placed, scan_bytes = layout(elements)
    if s.trigger:
        if not (d / "trigger" / "current_trigger").exists():
            raise DriverError(f"IIO {d.name} ({device_name}) takes no trigger; leave [sensor.iio] trigger empty")
        write_attribute(d, device_name, "trigger/current_trigger", s.trigger)
    if s.rate_hz > 0:
        set_rate(d, device_name, s.rate_hz)
    sample_rate_hz = float(s.rate_hz or device_rate(d))
    if not sample_rate_hz > 0:
        raise DriverError(f"IIO {device_name}: no sampling_frequency attribute; set [sensor.iio] rate_hz")
    realtime_stamps = False
    if "in_timestamp" in extra:
        if (d / "current_timestamp_clock").exists():
            write_attribute(d, device_name, "current_timestamp_clock", "monotonic")
        else:  # kernels before 4.10 stamp with CLOCK_REALTIME
            realtime_stamps = True
    write_attribute(d, device_name, f"{buffer}/length", str(s.buffer_samples))
    if (d / buffer / "watermark").exists():  # wake up for ~5 ms of scans, not for every one
        watermark = max(1, min(s.buffer_samples // 2, round(sample_rate_hz * 0.005)))
        write_attribute(d, device_name, f"{buffer}/watermark", str(watermark))
    try:
        fd = os.open(node, os.O_RDONLY | os.O_NONBLOCK)
    except FileNotFoundError:
        raise DriverError(f'{node} does not exist (no buffered interface; try [sensor.iio] mode = "sysfs")') from None
    except OSError as exc:
        if exc.errno == errno.EBUSY:
            raise DriverError(f"{node} is busy: another program reads this IIO buffer") from exc
        if exc.errno == errno.EACCES:
            raise DriverError(f"{node}: permission denied (a udev rule or the iio group)") from exc
        raise
    return BufferSetup(placed, scan_bytes, has_gyro, sample_rate_hz, realtime_stamps, buffer, fd)
