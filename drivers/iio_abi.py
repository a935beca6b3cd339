"""The Linux IIO sysfs ABI as tiltlink reads it: scan elements and their layout, attributes, the devices present.

Documentation/ABI/testing/sysfs-bus-iio; ``root`` is ``/`` on a real system, a directory laid out the
same way in the tests.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tiltlink.drivers.base import DriverError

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


def read_text(path: Path) -> str:
    with open(path, encoding="ascii") as f:  # opened per read: sysfs attributes are re-read from 0
        return f.read().strip()


def read_number(path: Path) -> float:
    return float(read_text(path))


def number_or(path: Path, default: float) -> float:
    """The attribute's number, or ``default`` when the device has no such attribute."""
    return read_number(path) if path.exists() else default


def channel_number(device_dir: Path, axis: str, what: str, default: float, kind: str = "accel") -> float:
    """A channel's ``scale`` or ``offset``: ``in_<kind>_<axis>_<what>``, else the shared ``in_<kind>_<what>``."""
    for path in (device_dir / f"in_{kind}_{axis}_{what}", device_dir / f"in_{kind}_{what}"):
        if path.exists():
            return read_number(path)
    return default


def device_rate(device_dir: Path) -> float:
    """The device's ``sampling_frequency`` (or ``in_accel_sampling_frequency``), 0 when it has neither."""
    for path in (device_dir / "sampling_frequency", device_dir / "in_accel_sampling_frequency"):
        if path.exists():
            return read_number(path)
    return 0.0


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
                name = read_text(path / "name")
            except OSError:
                name = "?"
            found.append((path, name))
    return found


def select_device(root: str | Path, want: str) -> tuple[Path, str]:
    """(device dir, name) of the IIO accelerometer ``want`` names (its name, its index, ``iio:deviceN``), or the
    first one for an empty ``want``. Raises DriverError listing what is there."""
    want = want.strip()
    devices = list_devices(root)
    where = Path(root) / "sys" / "bus" / "iio" / "devices"
    if not devices:
        raise DriverError(
            f"no IIO accelerometer under {where} (is the kernel driver loaded? `tiltlink sensors` lists what is found)"
        )
    if not want:
        return devices[0]
    by_index = want[len("iio:device") :] if want.startswith("iio:device") else want
    for path, name in devices:
        if (by_index.isdigit() and path.name == f"iio:device{int(by_index)}") or name == want:
            return path, name
    listing = ", ".join(f"{name} ({path.name})" for path, name in devices)
    raise DriverError(f"[sensor.iio] device {want!r}: no such IIO accelerometer; found: {listing}")


__all__ = [
    "AXES",
    "GYRO_CHANNELS",
    "ScanElement",
    "channel_number",
    "device_rate",
    "has_gyro",
    "layout",
    "list_devices",
    "number_or",
    "read_number",
    "read_text",
    "select_device",
]
