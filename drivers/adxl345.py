"""The ``adxl345`` driver: an Analog Devices ADXL345 on I2C (smbus2), read through its FIFO.

Register use (ADXL345 data sheet Rev. G, register map table 19): DEVID 0x00 must read 0xE5;
BW_RATE 0x2C rate code = 15 - log2(3200 / rate) (the output data rate; the chip's own
anti-alias bandwidth is fixed at rate / 2); DATA_FORMAT 0x31 = FULL_RES | range code (so the
scale is 256 LSB/g, 3.9 mg, at every range, right-justified, sign-extended); FIFO_CTL 0x38 =
stream mode with a watermark of 16; POWER_CTL 0x2D = Measure. Each poll reads INT_SOURCE 0x30
(OVERRUN) and FIFO_STATUS 0x39 (entries) in one combined transfer, then pops the entries: every
FIFO level is one 6-byte read of DATAX0..DATAZ1 (0x32-0x37) — the chip pops one level per read
transaction — batched 21 levels per ``i2c_rdwr`` call (the kernel allows 42 messages) into one
buffer decoded with numpy. At 400 kHz a level costs about 210 us of bus time, so 3200 Hz uses
two thirds of the bus; a 100 kHz bus cannot keep up (overruns are reported as gaps).
The ADXL345 has no temperature sensor. Driver unit: g.
"""

from __future__ import annotations

import ctypes
import math

import numpy as np
from smbus2 import i2c_msg
from tiltlink.drivers.base import DriverError
from tiltlink.drivers.i2c_bus import FifoChipDriver, check_chip

DEVID, BW_RATE, POWER_CTL, INT_ENABLE, INT_SOURCE = 0x00, 0x2C, 0x2D, 0x2E, 0x30
DATA_FORMAT, DATAX0, FIFO_CTL, FIFO_STATUS = 0x31, 0x32, 0x38, 0x39
DEVID_ADXL345 = 0xE5
MEASURE = 0x08
FULL_RES = 0x08
FIFO_STREAM = 0x80
WATERMARK = 16
LSB_PER_G = 256.0  # full resolution, all ranges (typ. 3.9 mg/LSB)
LEVELS_PER_TRANSFER = 21  # 2 messages per level, I2C_RDWR_IOCTL_MAX_MSGS = 42


class Adxl345Sensor(FifoChipDriver):
    name = "adxl345"
    chip = "ADXL345"
    fifo_depth = 32

    def _configure(self) -> float:
        s, bus, a = self.settings, self._bus, self.address
        check_chip(bus, self.bus_number, a, self.chip, DEVID, DEVID_ADXL345)
        self._identified = True
        rate_code = 15 - round(math.log2(3200.0 / s.rate_hz))
        range_code = round(math.log2(s.range_g / 2))
        bus.write_byte_data(a, POWER_CTL, 0x00)  # standby while configuring
        settings = [
            (BW_RATE, rate_code),
            (DATA_FORMAT, FULL_RES | range_code),
            (INT_ENABLE, 0x00),
            (FIFO_CTL, 0x00),  # bypass: empties the FIFO
            (FIFO_CTL, FIFO_STREAM | WATERMARK),
        ]
        for register, value in settings:
            bus.write_byte_data(a, register, value)
        for register, value in settings[:2] + settings[-1:]:
            got = bus.read_byte_data(a, register)
            if got != value:
                raise DriverError(
                    f"{self.where}: register 0x{register:02X} reads 0x{got:02X} after writing 0x{value:02X}; "
                    "the chip does not take its settings"
                )
        bits = 10 + range_code
        self.range_low = np.full(3, -(2 ** (bits - 1)) / LSB_PER_G)
        self.range_high = np.full(3, (2 ** (bits - 1) - 1) / LSB_PER_G)
        self._status = [
            i2c_msg.write(a, [INT_SOURCE]),
            i2c_msg.read(a, 1),
            i2c_msg.write(a, [FIFO_STATUS]),
            i2c_msg.read(a, 1),
        ]
        # One arena for a whole batch: each read message points into it, numpy decodes it in one go.
        self._arena = (ctypes.c_char * (6 * LEVELS_PER_TRANSFER))()
        self._levels = []
        for i in range(LEVELS_PER_TRANSFER):
            read = i2c_msg.read(a, 6)
            read.buf = ctypes.cast(ctypes.byref(self._arena, 6 * i), ctypes.POINTER(ctypes.c_char))
            self._levels += [i2c_msg.write(a, [DATAX0]), read]
        bus.write_byte_data(a, POWER_CTL, MEASURE)
        return float(s.rate_hz)

    def _poll(self) -> tuple[int, bool, np.ndarray, None]:
        bus = self._bus
        bus.i2c_rdwr(*self._status)
        status_ns = self._clock_ns()
        int_source = self._status[1].buf[0][0]
        entries = self._status[3].buf[0][0] & 0x3F
        chunks = []
        while entries > 0:
            k = min(entries, LEVELS_PER_TRANSFER)
            bus.i2c_rdwr(*self._levels[: 2 * k])
            chunks.append(np.frombuffer(self._arena, dtype="<i2", count=3 * k).copy())
            entries -= k
        counts = np.concatenate(chunks).reshape(-1, 3) if chunks else np.zeros((0, 3), np.int16)
        return status_ns, bool(int_source & 0x01), counts / LSB_PER_G, None

    def _standby(self) -> None:
        self._bus.write_byte_data(self.address, POWER_CTL, 0x00)


__all__ = [
    "BW_RATE",
    "DATAX0",
    "DATA_FORMAT",
    "DEVID",
    "DEVID_ADXL345",
    "FIFO_CTL",
    "FIFO_STATUS",
    "FIFO_STREAM",
    "FULL_RES",
    "INT_ENABLE",
    "INT_SOURCE",
    "LEVELS_PER_TRANSFER",
    "LSB_PER_G",
    "MEASURE",
    "POWER_CTL",
    "WATERMARK",
    "Adxl345Sensor",
]
