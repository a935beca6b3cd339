"""What the I2C drivers share: opening a bus (smbus2), telling chips apart by their id registers,
and turning the kernel's errors into one-line DriverErrors.

The bus object is anything with smbus2's ``SMBus`` methods (``read_byte_data``,
``write_byte_data``, ``i2c_rdwr``, ``close``), so tests hand the drivers a register-level chip
model instead of ``/dev/i2c-N``.
"""

from __future__ import annotations

import errno
import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from tiltlink.drivers.base import Driver, DriverError
from tiltlink.drivers.timing import ClockMap

from tiltlink.samples import GAP_FIFO_OVERRUN, Gap, SampleBlock

log = logging.getLogger(__name__)

# A read sleeps until the FIFO holds what it asks for, but never past this fraction of the FIFO
# (the host's wake-up is late by scheduling; a full FIFO overruns).
FIFO_FILL = 0.75
POLL_MARGIN_S = 0.0003  # after the last sample is due (plus half a sample period): the bus transfer

# (id register, value, chip) for chips found at the addresses tiltlink's drivers use. Sources:
# ADXL345/343 DEVID 0x00 = 0xE5, ADXL346 0xE6 (Analog Devices data sheets); MPU-6050 WHO_AM_I
# 0x75 = 0x68, MPU-6500 0x70, MPU-9250 0x71, MPU-9255 0x73, ICM-20602 0x12, ICM-20608 0xAF,
# ICM-20689 0x98 (InvenSense register maps); ICM-20948 WHO_AM_I 0x00 = 0xEA; BMI160 CHIP_ID
# 0x00 = 0xD1; LIS3DH / LIS2DH WHO_AM_I 0x0F = 0x33; LSM6DS3 0x0F = 0x69; MMA8452Q 0x0D = 0x2A.
KNOWN_CHIPS: tuple[tuple[int, int, str], ...] = (
    (0x00, 0xE5, "ADXL345"),
    (0x00, 0xE6, "ADXL346"),
    (0x75, 0x68, "MPU-6050"),
    (0x75, 0x70, "MPU-6500"),
    (0x75, 0x71, "MPU-9250"),
    (0x75, 0x73, "MPU-9255"),
    (0x75, 0x12, "ICM-20602"),
    (0x75, 0xAF, "ICM-20608"),
    (0x75, 0x98, "ICM-20689"),
    (0x00, 0xEA, "ICM-20948"),
    (0x00, 0xD1, "BMI160"),
    (0x0F, 0x33, "LIS3DH"),
    (0x0F, 0x69, "LSM6DS3"),
    (0x0D, 0x2A, "MMA8452Q"),
)


def open_bus(number: int) -> Any:
    """smbus2.SMBus(number), with the usual failures as one-line DriverErrors."""
    from smbus2 import SMBus

    path = f"/dev/i2c-{number}"
    try:
        return SMBus(number)
    except FileNotFoundError:
        raise DriverError(
            f"{path} does not exist (enable I2C: dtparam=i2c_arm=on on a Raspberry Pi; `tiltlink sensors` lists buses)"
        ) from None
    except PermissionError:
        raise DriverError(f"{path}: permission denied (add the user to the i2c group)") from None
    except OSError as exc:
        raise DriverError(f"{path}: cannot open: {exc.strerror or exc}") from exc


def bus_error(where: str, exc: OSError) -> DriverError:
    """The kernel's error for a failed transfer, as the driver's one-line error."""
    if exc.errno in (errno.EREMOTEIO, errno.ENXIO, errno.EIO, errno.ENODEV, errno.ETIMEDOUT):
        return DriverError(f"{where}: the chip stopped answering ({exc.strerror or exc}); unplugged or wiring loose?")
    return DriverError(f"{where}: I2C transfer failed: {exc.strerror or exc}")


def identify(bus: Any, address: int) -> list[tuple[str, int, int]]:
    """Every known chip whose id register at ``address`` holds its id: [(chip, register, value)].

    Reading an id register is harmless on every chip listed; an address that does not answer
    raises OSError (the caller turns it into "nothing answers").
    """
    found = []
    values: dict[int, int] = {}
    for register, value, chip in KNOWN_CHIPS:
        if register not in values:
            try:
                values[register] = bus.read_byte_data(address, register)
            except OSError:
                if not values:
                    raise
                values[register] = -1
        if values[register] == value:
            found.append((chip, register, value))
    return found


def check_chip(bus: Any, bus_number: int, address: int, want: str, id_register: int, id_value: int) -> None:
    """Refuses anything but ``want`` at the address, naming what is there instead."""
    where = f"/dev/i2c-{bus_number} address 0x{address:02X}"
    id_name = "DEVID" if id_register == 0x00 else "WHO_AM_I"
    try:
        value = bus.read_byte_data(address, id_register)
    except OSError as exc:
        raise DriverError(
            f"{want}: nothing answers at {where} ({exc.strerror or exc}); check wiring, power and the address"
        ) from exc
    if value == id_value:
        return
    try:
        others = [c for c in identify(bus, address) if c[0] != want]
    except OSError as exc:
        raise bus_error(where, exc) from exc
    if others:
        chip, register, found = others[0]
        other_name = "DEVID" if register == 0x00 else ("CHIP_ID" if chip == "BMI160" else "WHO_AM_I")
        raise DriverError(
            f"{want}: {where} holds {_a(chip)} ({other_name} 0x{found:02X}), not {_a(want)} "
            f"({id_name} 0x{id_value:02X})"
        )
    raise DriverError(
        f"{want}: {where} answers but is not {_a(want)} ({id_name} reads 0x{value:02X}, expected 0x{id_value:02X}) "
        "and matches no chip tiltlink knows"
    )


def _a(chip: str) -> str:
    """The article as the name is spoken ("an ADXL345", "an MPU-6050", "a BMI160")."""
    return ("an " if chip[0] in "AEFHILMNORSX" else "a ") + chip


class FifoChipDriver(Driver):
    """An I2C accelerometer read through its FIFO in bursts; the chip specifics are in subclasses.

    The chip has no clock of its own that we can read, so a sample's device time is its index
    at the nominal rate, and ``timing.ClockMap`` maps it to the host clock from the time each
    FIFO level was read (the newest sample in the FIFO was made before that). The map's skew
    follows the chip's oscillator, which is a few percent off nominal on these parts. An
    overrun (the FIFO overflowed before it was read) is a ``fifo_overrun`` gap whose size is
    estimated from that clock.

    A read sleeps until the FIFO holds the samples asked for (from the rate and the newest
    sample's time), then reads the FIFO in one burst: one wake-up per read, or one per
    ``FIFO_FILL`` of the FIFO when a read asks for more than that (an ADXL345 at 3200 Hz holds
    10 ms). A poll that comes up short sleeps until the missing samples are due.

    Subclasses set ``name``, ``chip``, ``fifo_depth`` and implement ``_configure()`` (returns
    the sample rate), ``_poll()`` (one status read and the FIFO burst) and ``_standby()``.
    """

    chip = ""
    fifo_depth = 32
    unit = "g"

    def __init__(
        self,
        settings: Any,
        *,
        bus: Any = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.settings = settings
        self.bus_number = settings.bus
        self.address = settings.address
        self.where = f"{self.name} on /dev/i2c-{settings.bus} address 0x{settings.address:02X}"
        self._given_bus = bus
        self._bus: Any = None
        self._clock_ns = clock_ns
        self._sleep = sleep
        self._clock = ClockMap()
        self._index = 0
        self._last_count = 0
        self._identified = False
        self._last_sample_ns: int | None = None  # host time of the newest sample read
        self._last_poll_ns = 0  # host time of the last status read
        self._lag_ns = 0  # ... minus the newest sample's time then
        self.waits = 0  # sleeps (wake-ups), counted for the tests
        self.polls = 0  # status reads + FIFO bursts
        self.lost_samples = 0
        self.overruns = 0
        self.range_low = np.full(3, -np.inf)
        self.range_high = np.full(3, np.inf)

    def open(self) -> None:
        self._bus = self._given_bus if self._given_bus is not None else open_bus(self.bus_number)
        try:
            self.sample_rate_hz = self._configure()
        except OSError as exc:
            self.close()
            raise bus_error(self.where, exc) from exc
        except BaseException:
            self.close()
            raise
        self._fill_levels = max(1, int(self.fifo_depth * FIFO_FILL))

    def close(self) -> None:
        if self._bus is None:
            return
        if self._identified:  # never write to a chip that is not ours
            try:
                self._standby()
            except OSError:
                log.debug("%s: could not put the chip in standby (gone)", self.where)
        if self._given_bus is None:
            self._bus.close()
        self._bus = None
        if self.lost_samples:
            log.info("%s: %d FIFO overruns, %d samples lost", self.where, self.overruns, self.lost_samples)

    def describe(self) -> str:
        return f"{self.name} /dev/i2c-{self.bus_number} 0x{self.address:02X} {self.sample_rate_hz:g} Hz"

    def read(self, duration_s: float) -> SampleBlock:
        """The samples made until ``duration_s`` after the newest one read (or from now, at first).

        Sleeps until the FIFO holds them: the target on the samples' (mapped) clock plus how far
        the host was ahead of it at the last poll (the transfer, the clock map's settling), or
        until the FIFO is ``FIFO_FILL`` full if that comes first; then one status read and burst.
        """
        period_ns = round(1e9 / self.sample_rate_hz)
        margin_ns = period_ns // 2 + round(POLL_MARGIN_S * 1e9)
        fill_ns = self._fill_levels * period_ns
        start_ns = self._clock_ns()
        target_ns = (self._last_sample_ns or start_ns) + round(duration_s * 1e9)
        give_up_ns = start_ns + 2 * round(duration_s * 1e9) + margin_ns  # a chip that stopped: an empty block
        parts: list[tuple[np.ndarray, np.ndarray, np.ndarray | None, list[Gap]]] = []
        while True:
            now = self._clock_ns()
            if self._last_sample_ns is None:
                due_ns = min(target_ns, now + fill_ns)
            else:
                due_ns = min(target_ns + self._lag_ns, self._last_poll_ns + fill_ns) + margin_ns
                due_ns = max(due_ns, self._last_poll_ns + period_ns)  # at least one new sample
            if due_ns > now:
                self.waits += 1
                self._sleep((due_ns - now) / 1e9)
            part = self._poll_once()
            parts.append(part)
            newest = self._last_sample_ns
            if (newest is not None and newest >= target_ns - period_ns // 2) or self._clock_ns() >= give_up_ns:
                break
        temps = [p[2] for p in parts]
        return SampleBlock(
            t_mono_ns=np.concatenate([p[0] for p in parts]),
            accel_raw=np.concatenate([p[1] for p in parts]),
            temp_c=np.concatenate(temps) if temps[0] is not None else None,  # type: ignore[arg-type]
            range_low=self.range_low,
            range_high=self.range_high,
            gaps=tuple(g for p in parts for g in p[3]),
        )

    def _poll_once(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, list[Gap]]:
        self.polls += 1
        try:
            status_ns, overrun, accel_g, temp_c = self._poll()
        except OSError as exc:
            raise bus_error(self.where, exc) from exc
        n = accel_g.shape[0]
        rate = self.sample_rate_hz
        lost = 0
        if overrun:
            self.overruns += 1
            if self._clock.ready:
                newest_now = int(np.floor(self._clock.to_device_s(status_ns) * rate + 1e-6))
                lost = max(1, newest_now - (n - 1) - self._index)
            else:
                lost = 1
            self._index += lost
            self.lost_samples += lost
        index = self._index + np.arange(n)
        self._index += n
        self._last_poll_ns = status_ns
        if n:
            self._clock.observe(float(index[-1]) / rate, status_ns)
            t_ns = self._clock.to_host_ns(index / rate)
            self._last_sample_ns = int(t_ns[-1])
            self._lag_ns = max(0, status_ns - self._last_sample_ns)
        else:
            t_ns = np.zeros(0, np.int64)
        gaps = [Gap(int(t_ns[0]) if n else int(status_ns), lost, GAP_FIFO_OVERRUN)] if overrun else []
        return t_ns, accel_g, temp_c, gaps

    # -- chip specifics
    def _configure(self) -> float:
        raise NotImplementedError

    def _poll(self) -> tuple[int, bool, np.ndarray, np.ndarray | None]:
        """One status read and the FIFO burst: (host ns at the status read, overrun before
        these samples?, (n, 3) g, (n,) degC or None)."""
        raise NotImplementedError

    def _standby(self) -> None:
        raise NotImplementedError


__all__ = [
    "FIFO_FILL",
    "KNOWN_CHIPS",
    "POLL_MARGIN_S",
    "FifoChipDriver",
    "bus_error",
    "check_chip",
    "identify",
    "open_bus",
]
