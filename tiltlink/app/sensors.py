"""`tiltlink sensors`: what accelerometers this machine can read, and the config for each.

A new user's first question is "which device is mine". This lists:

* serial ports (pyserial's ``list_ports`` on the real system, plus ``ROOT/dev/serial/by-id``
  links, which survive re-plugging and are what ``[sensor.serial] port`` should name);
* IIO accelerometers (``ROOT/sys/bus/iio/devices``: name, rate, buffered or sysfs only);
* I2C buses (``ROOT/dev/i2c-N``) and, unless told not to, the chips answering at the
  ADXL345 and MPU-6050 addresses (0x53, 0x1D, 0x68, 0x69), named by their id registers. Probing
  only reads id registers.

Each find comes with the config lines that select it.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

PROBE_ADDRESSES = (0x53, 0x1D, 0x68, 0x69)
_DRIVER_FOR_CHIP = {"ADXL345": "adxl345", "MPU-6050": "mpu6050"}
_WITH_GYRO = {"MPU-6050"}  # chips with a driver that reads their gyro ([sensor.mpu6050] gyro)


@dataclass(frozen=True)
class Found:
    kind: str  # "serial" | "iio" | "i2c"
    where: str  # the path a person recognises
    what: str  # one line: description
    config: str = ""  # TOML that selects it ("" when tiltlink cannot read it)


def discover(
    root: str | Path = "/",
    *,
    probe_i2c: bool = True,
    bus_factory: Callable[[int], Any] | None = None,
) -> list[Found]:
    """Everything found under ``root``; ``bus_factory(n)`` opens bus n (default smbus2.SMBus)."""
    root = Path(root)
    return [*_serial_ports(root), *_iio_devices(root), *_i2c_buses(root, probe_i2c, bus_factory)]


def _serial_ports(root: Path) -> list[Found]:
    by_id = root / "dev" / "serial" / "by-id"
    links: dict[str, str] = {}
    if by_id.is_dir():
        for link in sorted(by_id.iterdir()):
            links[os.path.realpath(link)] = str(link)
    ports: dict[str, str] = {}
    if root == Path("/"):
        from serial.tools import list_ports

        for port in list_ports.comports():
            ports[port.device] = port.description if port.description != "n/a" else ""
    else:
        for pattern in ("ttyUSB*", "ttyACM*", "ttyAMA*"):
            for path in sorted((root / "dev").glob(pattern)):
                ports[str(path)] = ""
    for target in links:
        ports.setdefault(target, "")
    found = []
    for device, description in sorted(ports.items()):
        name = links.get(device, device)
        shown = f"{name} -> {device}" if name != device else device
        config = f'[sensor]\ndriver = "serial"\n[sensor.serial]\nport = "{name}"\nformat = "binary"  # or "ascii"'
        found.append(Found("serial", shown, description or "serial port", config))
    return found


def _iio_devices(root: Path) -> list[Found]:
    from tiltlink.drivers.iio_abi import has_gyro, list_devices

    found = []
    for path, name in list_devices(root):
        rate = ""
        for attr in ("sampling_frequency", "in_accel_sampling_frequency"):
            try:
                rate = f"{float((path / attr).read_text().strip()):g} Hz"
                break
            except (OSError, ValueError):
                continue
        buffered = (path / "scan_elements").is_dir() and (root / "dev" / path.name).exists()
        mode = "buffered" if buffered else "sysfs"
        what = f"{name}, {rate or 'rate unknown'}, {mode}" + (", with gyro" if has_gyro(path) else "")
        config = f'[sensor]\ndriver = "iio"\n[sensor.iio]\ndevice = "{name}"\nmode = "{mode}"'
        if root != Path("/"):
            config += f'\nroot = "{root}"'
        found.append(Found("iio", path.name, what, config))
    return found


def _i2c_buses(root: Path, probe: bool, bus_factory: Callable[[int], Any] | None) -> list[Found]:
    from tiltlink.drivers.i2c_bus import identify

    found = []
    numbers = sorted(int(m.group(1)) for p in (root / "dev").glob("i2c-*") if (m := re.fullmatch(r"i2c-(\d+)", p.name)))
    for number in numbers:
        path = f"/dev/i2c-{number}" if root == Path("/") else str(root / "dev" / f"i2c-{number}")
        if not probe or (bus_factory is None and root != Path("/")):
            found.append(Found("i2c", path, "I2C bus (not probed)"))
            continue
        try:
            if bus_factory is not None:
                bus = bus_factory(number)
            else:
                from smbus2 import SMBus

                bus = SMBus(number)
        except OSError as exc:
            found.append(Found("i2c", path, f"I2C bus, cannot open: {exc.strerror or exc}"))
            continue
        chips = []
        try:
            for address in PROBE_ADDRESSES:
                try:
                    matches = identify(bus, address)
                except OSError:
                    continue  # nothing answers there
                for chip, register, value in matches[:1]:
                    chips.append((address, chip, register, value))
                if not matches:
                    chips.append((address, "", 0, 0))
        finally:
            bus.close()
        if not chips:
            found.append(Found("i2c", path, "I2C bus: nothing at 0x53, 0x1D, 0x68, 0x69"))
        for address, chip, register, value in chips:
            if not chip:
                found.append(Found("i2c", path, f"0x{address:02X}: a device that is no chip tiltlink knows"))
                continue
            what = f"0x{address:02X}: {chip} (register 0x{register:02X} = 0x{value:02X})"
            if chip in _WITH_GYRO:
                what += ", with gyro"
            driver = _DRIVER_FOR_CHIP.get(chip)
            config = ""
            if driver:
                config = f'[sensor]\ndriver = "{driver}"\n[sensor.{driver}]\nbus = {number}\naddress = 0x{address:02X}'
            else:
                what += '; no tiltlink driver for it (its kernel IIO driver may work: driver = "iio")'
            found.append(Found("i2c", path, what, config))
    return found


_HEADINGS = {"serial": "Serial ports", "iio": "IIO accelerometers", "i2c": "I2C buses"}
_NONE = {
    "serial": "none (plug the bridge in; USB bridges appear as /dev/ttyACM* or /dev/ttyUSB*)",
    "iio": "none (no kernel driver bound; a device-tree overlay loads one, see docs/hardware.md)",
    "i2c": "none (enable I2C: dtparam=i2c_arm=on on a Raspberry Pi)",
}


def format_report(found: list[Found]) -> str:
    """The text `tiltlink sensors` prints."""
    lines = []
    for kind, heading in _HEADINGS.items():
        lines.append(f"{heading}:")
        items = [f for f in found if f.kind == kind]
        if not items:
            lines.append(f"  {_NONE[kind]}")
        for item in items:
            lines.append(f"  {item.where}  {item.what}")
            lines.extend(f"      {line}" for line in item.config.splitlines())
        lines.append("")
    return "\n".join(lines)


__all__ = [
    "PROBE_ADDRESSES",
    "Found",
    "discover",
    "format_report",
]
