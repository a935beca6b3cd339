"""The ``mpu6050`` driver: an InvenSense MPU-6050 on I2C (smbus2), accelerometer and gyro through the FIFO.

Register use (MPU-6000/6050 Register Map Rev. 4.2): WHO_AM_I 0x75 must read 0x68; PWR_MGMT_1
0x6B = DEVICE_RESET, then CLKSEL = 1 (PLL on the X gyro) and out of SLEEP; CONFIG 0x1A
DLPF_CFG sets the on-chip low-pass (accel bandwidth 260/184/94/44/21/10/5 Hz for 0..6);
SMPLRT_DIV 0x19: rate = gyro rate / (1 + div), the gyro rate being 8 kHz with DLPF_CFG 0 and
1 kHz otherwise (the accelerometer itself outputs 1 kHz); ACCEL_CONFIG 0x1C AFS_SEL: 16384 /
8192 / 4096 / 2048 LSB/g for +-2/4/8/16 g; GYRO_CONFIG 0x1B FS_SEL: 131 / 65.5 / 32.8 / 16.4
LSB/(deg/s) for +-250/500/1000/2000 deg/s (DLPF_CFG sets the gyro's bandwidth too: 256/188/98/
42/20/10/5 Hz); FIFO_EN 0x23 = ACCEL (0x08), TEMP (0x80), XG YG ZG (0x70): 6, 8, 12 or 14 bytes
per sample, big-endian int16, in register order (accel x y z, temp, gyro x y z); a gyro count at
either rail reads as the full scale, so that ``[gyro] gyro_range_deg_s`` at the same value flags
it as saturated; INT_ENABLE 0x38 FIFO_OFLOW_EN; USER_CTRL 0x6A FIFO_RESET,
then FIFO_EN. Each poll reads INT_STATUS 0x3A and FIFO_COUNT 0x72-0x73 in one combined transfer,
then the whole frames in the FIFO with one read of FIFO_R_W 0x74 (which does not auto-increment),
decoded with numpy. On FIFO_OFLOW_INT the FIFO (1024 bytes: 73 to 170 samples) is reset,
because it has lost its oldest bytes and no longer starts on a frame; the samples lost are
estimated from the clock. Temperature = TEMP_OUT / 340 + 36.53 degC. Driver unit: g.
"""

from __future__ import annotations

import ctypes
import dataclasses

import numpy as np
from smbus2 import i2c_msg
from tiltlink.drivers.base import DriverError
from tiltlink.drivers.i2c_bus import FifoChipDriver, check_chip

from tiltlink.samples import SampleBlock

SMPLRT_DIV, CONFIG, GYRO_CONFIG, ACCEL_CONFIG, FIFO_EN = 0x19, 0x1A, 0x1B, 0x1C, 0x23
INT_ENABLE, INT_STATUS, USER_CTRL, PWR_MGMT_1 = 0x38, 0x3A, 0x6A, 0x6B
FIFO_COUNTH, FIFO_R_W, WHO_AM_I = 0x72, 0x74, 0x75
WHO_AM_I_MPU6050 = 0x68
DLPF_CFG = {260: 0, 184: 1, 94: 2, 44: 3, 21: 4, 10: 5, 5: 6}
FIFO_BYTES = 1024
FIFO_OFLOW = 0x10
FIFO_EN_ACCEL, FIFO_EN_TEMP, FIFO_EN_GYRO = 0x08, 0x80, 0x70  # XG_FIFO_EN | YG_FIFO_EN | ZG_FIFO_EN
FS_SEL = {250: 0, 500: 1, 1000: 2, 2000: 3}  # GYRO_CONFIG bits 4:3
GYRO_LSB_PER_DEG_S = (131.0, 65.5, 32.8, 16.4)  # by FS_SEL


class Mpu6050Sensor(FifoChipDriver):
    name = "mpu6050"
    chip = "MPU-6050"
    fifo_depth = 128

    def read(self, duration_s: float) -> SampleBlock:
        """The base class's block (accel, temperature), with the gyro rows of the same polls."""
        block = super().read(duration_s)
        if not self.settings.gyro:
            return block
        gyro, self._gyro_parts = self._gyro_parts, []
        rows = np.concatenate(gyro) if gyro else np.zeros((0, 3))
        return dataclasses.replace(block, gyro_rad_s=rows)

    def describe(self) -> str:
        return super().describe() + (" with gyro" if self.settings.gyro else "")

    def _configure(self) -> float:
        s, bus, a = self.settings, self._bus, self.address
        self._gyro_parts: list[np.ndarray] = []  # (n, 3) rad/s per poll, taken by read()
        check_chip(bus, self.bus_number, a, self.chip, WHO_AM_I, WHO_AM_I_MPU6050)
        self._identified = True
        bus.write_byte_data(a, PWR_MGMT_1, 0x80)  # DEVICE_RESET
        self._sleep(0.1)  # the register map asks for 100 ms after a reset
        bus.write_byte_data(a, PWR_MGMT_1, 0x01)  # awake, clock from the X gyro's PLL
        dlpf = DLPF_CFG[s.dlpf_hz]
        gyro_rate = 8000.0 if dlpf == 0 else 1000.0
        div = round(gyro_rate / s.rate_hz) - 1
        afs = {2: 0, 4: 1, 8: 2, 16: 3}[s.range_g]
        self._lsb_per_g = float(16384 >> afs)
        fs_sel = FS_SEL[s.gyro_range_deg_s]
        self._rad_s_per_lsb = np.pi / 180.0 / GYRO_LSB_PER_DEG_S[fs_sel]
        self._gyro_full_scale_rad_s = np.radians(float(s.gyro_range_deg_s))
        self._frame = 6 + (2 if s.temperature else 0) + (6 if s.gyro else 0)
        self.fifo_depth = FIFO_BYTES // self._frame
        fifo_en = FIFO_EN_ACCEL | (FIFO_EN_TEMP if s.temperature else 0) | (FIFO_EN_GYRO if s.gyro else 0)
        settings = [
            (CONFIG, dlpf),
            (SMPLRT_DIV, div),
            (GYRO_CONFIG, fs_sel << 3),
            (ACCEL_CONFIG, afs << 3),
            (FIFO_EN, fifo_en),
        ]
        bus.write_byte_data(a, USER_CTRL, 0x00)
        for register, value in settings:
            bus.write_byte_data(a, register, value)
        for register, value in settings:
            got = bus.read_byte_data(a, register)
            if got != value:
                raise DriverError(
                    f"{self.where}: register 0x{register:02X} reads 0x{got:02X} after writing 0x{value:02X}; "
                    "the chip does not take its settings"
                )
        bus.write_byte_data(a, INT_ENABLE, FIFO_OFLOW)
        bus.read_byte_data(a, INT_STATUS)  # clear
        bus.write_byte_data(a, USER_CTRL, 0x04)  # FIFO_RESET
        bus.write_byte_data(a, USER_CTRL, 0x40)  # FIFO_EN
        self.range_low = np.full(3, -32768 / self._lsb_per_g)
        self.range_high = np.full(3, 32767 / self._lsb_per_g)
        self._status = [
            i2c_msg.write(a, [INT_STATUS]),
            i2c_msg.read(a, 1),
            i2c_msg.write(a, [FIFO_COUNTH]),
            i2c_msg.read(a, 2),
        ]
        self._fifo_pointer = i2c_msg.write(a, [FIFO_R_W])
        return gyro_rate / (1 + div)

    def _poll(self) -> tuple[int, bool, np.ndarray, np.ndarray | None]:
        bus, a = self._bus, self.address
        bus.i2c_rdwr(*self._status)
        status_ns = self._clock_ns()
        int_status = self._status[1].buf[0][0]
        count_bytes = ctypes.string_at(self._status[3].buf, 2)
        count = (count_bytes[0] << 8) | count_bytes[1]
        temperature = self.settings.temperature
        if int_status & FIFO_OFLOW or count > FIFO_BYTES:
            bus.write_byte_data(a, USER_CTRL, 0x44)  # FIFO_RESET, keep FIFO_EN: start again on a frame
            bus.read_byte_data(a, INT_STATUS)  # an overflow flagged after the status read is this one
            return status_ns, True, np.zeros((0, 3)), (np.zeros(0) if temperature else None)
        nbytes = (count // self._frame) * self._frame
        if nbytes == 0:
            return status_ns, False, np.zeros((0, 3)), (np.zeros(0) if temperature else None)
        read = i2c_msg.read(a, nbytes)
        bus.i2c_rdwr(self._fifo_pointer, read)
        words = np.frombuffer(ctypes.string_at(read.buf, nbytes), dtype=">i2").reshape(-1, self._frame // 2)
        accel_g = words[:, :3] / self._lsb_per_g
        temp_c = words[:, 3] / 340.0 + 36.53 if temperature else None
        if self.settings.gyro:
            self._gyro_parts.append(self._gyro_rad_s(words[:, -3:]))
        return status_ns, False, accel_g, temp_c

    def _gyro_rad_s(self, counts: np.ndarray) -> np.ndarray:
        """int16 gyro counts -> rad/s; a count at either rail reads as the full scale (saturated)."""
        rate = counts * self._rad_s_per_lsb
        rate[counts == 32767] = self._gyro_full_scale_rad_s
        rate[counts == -32768] = -self._gyro_full_scale_rad_s
        return rate

    def _standby(self) -> None:
        self._bus.write_byte_data(self.address, USER_CTRL, 0x00)
        self._bus.write_byte_data(self.address, PWR_MGMT_1, 0x40)  # SLEEP


__all__ = [
    "ACCEL_CONFIG",
    "CONFIG",
    "DLPF_CFG",
    "FIFO_BYTES",
    "FIFO_COUNTH",
    "FIFO_EN",
    "FIFO_EN_ACCEL",
    "FIFO_EN_GYRO",
    "FIFO_EN_TEMP",
    "FIFO_OFLOW",
    "FIFO_R_W",
    "FS_SEL",
    "GYRO_CONFIG",
    "GYRO_LSB_PER_DEG_S",
    "INT_ENABLE",
    "INT_STATUS",
    "PWR_MGMT_1",
    "SMPLRT_DIV",
    "USER_CTRL",
    "WHO_AM_I",
    "WHO_AM_I_MPU6050",
    "Mpu6050Sensor",
]
