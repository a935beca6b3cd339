"""Register-level models of the ADXL345 and the MPU-6050 on an I2C bus, on a replayed clock.

Built from the data sheets (ADXL345 data sheet Rev. G, Analog Devices; MPU-6000/6050 Register
Map and Descriptions Rev. 4.2 and Product Specification Rev. 3.4, InvenSense), for what the
tiltlink drivers touch:

* ``I2cBusModel`` has the smbus2 ``SMBus`` methods (``read_byte_data``, ``write_byte_data``,
  ``read_i2c_block_data`` (at most 32 bytes, as smbus2), ``write_i2c_block_data``,
  ``i2c_rdwr`` with real ``smbus2.i2c_msg`` objects, ``close``). Every transfer costs bus time
  on the ``ReplayClock`` (9 bits per byte incl. ACK, plus start/stop, at ``bus_hz``), so a
  driver that talks too much loses samples exactly as it would on the wire. An address nobody
  holds, or a chip ``unplug()``-ed, NACKs: OSError EREMOTEIO, as the Linux i2c-bcm2835 driver.
* The chips make samples at their output data rate, off by ``osc_error`` (their oscillators are
  not crystals), from ``accel_g(t_s) -> (N, 3)`` (specific force, g, sensor frame) quantised to
  the selected range, and keep a FIFO that behaves as the data sheets say: the ADXL345's 32-level
  FIFO in bypass/FIFO/stream mode, one level popped per read of the data registers, OVERRUN in
  INT_SOURCE; the MPU-6050's 1024-byte FIFO filled in register order for the FIFO_EN bits
  (accel, temperature, gyro: 6 to 14 bytes a sample), the gyro from ``gyro_deg_s(t_s) -> (N, 3)``
  quantised at GYRO_CONFIG's full scale, FIFO_COUNT, FIFO_R_W popping without address increment, the
  oldest bytes lost on overflow with FIFO_OFLOW_INT, FIFO_RESET, DEVICE_RESET, SLEEP.
* Each model records every sample it made (``made``), so a test can check that the driver got
  all of them and nothing else.
* ``RealClock`` puts a model on the host's clock instead, behind a real-time ``tiltlink run``
  (end-to-end tests); there the bus time is what the Python transfers take, not the wire's.
"""

from __future__ import annotations

import ctypes
import errno
import time
from collections import deque
from collections.abc import Callable

import numpy as np
from smbus2 import i2c_msg

I2C_M_RD = 0x0001


class ReplayClock:
    """Time that passes only when someone sleeps or the bus transfers: deterministic tests."""

    def __init__(self, start_ns: int = 1_000_000_000) -> None:
        self.now_ns = start_ns

    def monotonic_ns(self) -> int:
        return self.now_ns

    def sleep(self, seconds: float) -> None:
        self.now_ns += max(0, round(seconds * 1e9))

    def advance_ns(self, ns: int) -> None:
        self.now_ns += ns


class RealClock:
    """The host's monotonic clock, for a model read in real time: bus transfers add no time of their own."""

    @property
    def now_ns(self) -> int:
        return time.monotonic_ns()

    def monotonic_ns(self) -> int:
        return time.monotonic_ns()

    def sleep(self, seconds: float) -> None:
        time.sleep(max(0.0, seconds))

    def advance_ns(self, ns: int) -> None:
        """The bus's time on the wire: already spent by the Python that modelled the transfer."""


def _static(m_g: tuple[float, float, float]) -> Callable[[np.ndarray], np.ndarray]:
    m = np.asarray(m_g, dtype=np.float64)
    return lambda t: np.broadcast_to(m, (len(t), 3)).copy()


class ChipModel:
    """Common parts: the register file, the register pointer, sample production."""

    address = 0x00
    registers_size = 0x80

    def __init__(
        self,
        clock: ReplayClock,
        accel_g: Callable[[np.ndarray], np.ndarray] | None = None,
        *,
        osc_error: float = 0.0,
        temp_c: float = 25.0,
        address: int | None = None,
    ) -> None:
        self.clock = clock
        self.accel_g = accel_g or _static((0.0, 0.0, 1.0))
        self.osc_error = osc_error
        self.temp_c = temp_c
        if address is not None:
            self.address = address
        self.plugged = True
        self.reg = bytearray(self.registers_size)
        self.pointer = 0
        self.made: list[np.ndarray] = []  # (k, 3) int counts of every sample made, in order
        self.made_t: list[np.ndarray] = []  # (k,) their true times, host seconds
        self.lost = 0  # samples the FIFO lost (overwritten or not stored when full)
        self._reset_registers()
        self._rate_start_ns: int | None = None  # when the current sampling started
        self._produced = 0  # samples made since _rate_start_ns

    # -- to be provided by a chip
    def _reset_registers(self) -> None: ...
    def sample_rate_hz(self) -> float: ...
    def measuring(self) -> bool: ...
    def _store(self, counts: np.ndarray, t_s: np.ndarray) -> None: ...
    def read_register(self, register: int) -> int: ...
    def write_register(self, register: int, value: int) -> None: ...
    def next_pointer(self, register: int) -> int:
        return (register + 1) % self.registers_size

    def end_of_read(self, first_register: int, count: int) -> None:
        """Called when a read transaction that started at ``first_register`` ends."""

    # -- sample production
    def restart_sampling(self) -> None:
        self._rate_start_ns = self.clock.now_ns if self.measuring() else None
        self._produced = 0

    def update(self) -> None:
        """Makes the samples due by now (vectorised), in order."""
        if self._rate_start_ns is None:
            return
        rate = self.sample_rate_hz() * (1 + self.osc_error)
        due = int((self.clock.now_ns - self._rate_start_ns) * rate // 1e9)
        if due <= self._produced:
            return
        k = np.arange(self._produced + 1, due + 1)
        t_s = (self._rate_start_ns + k * 1e9 / rate) / 1e9
        self._produced = due
        g = np.asarray(self.accel_g(t_s), dtype=np.float64).reshape(-1, 3)
        counts = self.quantise(g)
        self.made.append(counts)
        self.made_t.append(t_s)
        self._store(counts, t_s)

    def quantise(self, g: np.ndarray) -> np.ndarray: ...

    def all_made(self) -> np.ndarray:
        return np.concatenate(self.made) if self.made else np.zeros((0, 3), np.int64)

    def all_made_t(self) -> np.ndarray:
        return np.concatenate(self.made_t) if self.made_t else np.zeros(0)


class I2cBusModel:
    """An I2C bus with chip models on it, exposing smbus2's SMBus methods (see the module docstring)."""

    def __init__(self, clock: ReplayClock, *chips: ChipModel, bus_hz: float = 400_000.0) -> None:
        self.clock = clock
        self.bus_hz = bus_hz
        self.chips = {c.address: c for c in chips}
        self.closed = False
        self.transfers = 0  # ioctl-level calls (each a Python call in the driver)
        self.messages = 0

    def _chip(self, address: int) -> ChipModel:
        if self.closed:
            raise OSError(errno.EBADF, "Bad file descriptor")
        chip = self.chips.get(address)
        if chip is None or not chip.plugged:
            self._spend(1, ack=False)
            raise OSError(errno.EREMOTEIO, "Remote I/O error")
        chip.update()
        return chip

    def _spend(self, nbytes: int, ack: bool = True) -> None:
        self.clock.advance_ns(round((nbytes * 9 + 2) * 1e9 / self.bus_hz))

    def _read(self, chip: ChipModel, register: int, length: int) -> list[int]:
        chip.pointer = register
        out = []
        for _ in range(length):
            out.append(chip.read_register(chip.pointer) & 0xFF)
            chip.pointer = chip.next_pointer(chip.pointer)
        chip.end_of_read(register, length)
        return out

    def _write(self, chip: ChipModel, register: int, data: list[int]) -> None:
        chip.pointer = register
        for value in data:
            chip.write_register(chip.pointer, value & 0xFF)
            chip.pointer = chip.next_pointer(chip.pointer)

    # -- smbus2 SMBus methods
    def read_byte_data(self, i2c_addr: int, register: int, force: bool | None = None) -> int:
        self.transfers += 1
        chip = self._chip(i2c_addr)
        self._spend(2)
        self._spend(1)
        value = self._read(chip, register, 1)[0]
        self._spend(1)
        return value

    def write_byte_data(self, i2c_addr: int, register: int, value: int, force: bool | None = None) -> None:
        self.transfers += 1
        chip = self._chip(i2c_addr)
        self._spend(3)
        self._write(chip, register, [value])

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int, force: bool | None = None) -> list[int]:
        if length > 32:
            raise ValueError("Desired block length over 32 bytes")  # smbus2's own check
        self.transfers += 1
        chip = self._chip(i2c_addr)
        self._spend(2)
        self._spend(1)
        data = self._read(chip, register, length)
        self._spend(length)
        return data

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: list[int], force: bool | None = None) -> None:
        self.transfers += 1
        chip = self._chip(i2c_addr)
        self._spend(2 + len(data))
        self._write(chip, register, list(data))

    def i2c_rdwr(self, *messages: i2c_msg) -> None:
        """Combined transfer: a write sets the register pointer (and writes), a read continues from it."""
        if len(messages) > 42:  # I2C_RDWR_IOCTL_MAX_MSGS
            raise OSError(errno.EINVAL, "Invalid argument")
        self.transfers += 1
        for msg in messages:
            self.messages += 1
            chip = self._chip(msg.addr)
            length = msg.len
            if msg.flags & I2C_M_RD:
                self._spend(1)
                data = self._read(chip, chip.pointer, length)
                self._spend(length)
                ctypes.memmove(msg.buf, bytes(data), length)
            else:
                self._spend(1 + length)
                payload = bytes(ctypes.string_at(msg.buf, length))
                chip.pointer = payload[0]
                if length > 1:
                    self._write(chip, payload[0], list(payload[1:]))

    def close(self) -> None:
        self.closed = True


# ----------------------------------------------------------------------------- ADXL345

ADXL_DEVID, ADXL_BW_RATE, ADXL_POWER_CTL, ADXL_INT_ENABLE, ADXL_INT_SOURCE = 0x00, 0x2C, 0x2D, 0x2E, 0x30
ADXL_DATA_FORMAT, ADXL_DATAX0, ADXL_FIFO_CTL, ADXL_FIFO_STATUS = 0x31, 0x32, 0x38, 0x39


class Adxl345Model(ChipModel):
    """ADXL345 (data sheet Rev. G): registers 0x00-0x39, 32-level FIFO, right-justified data."""

    address = 0x53
    registers_size = 0x40
    devid = 0xE5

    def __init__(self, *args, devid: int = 0xE5, **kwargs) -> None:
        self.devid = devid
        self.fifo: deque[np.ndarray] = deque()
        self.output = np.zeros(3, np.int64)  # the output data registers when the FIFO is empty
        self.overrun = False
        super().__init__(*args, **kwargs)

    def _reset_registers(self) -> None:
        self.reg[:] = bytes(self.registers_size)
        self.reg[ADXL_DEVID] = self.devid
        self.reg[ADXL_BW_RATE] = 0x0A  # 100 Hz
        self.reg[ADXL_INT_SOURCE] = 0x02

    def sample_rate_hz(self) -> float:
        return 3200.0 / 2 ** (15 - (self.reg[ADXL_BW_RATE] & 0x0F))

    def measuring(self) -> bool:
        return bool(self.reg[ADXL_POWER_CTL] & 0x08) and not self.reg[ADXL_POWER_CTL] & 0x04

    @property
    def fifo_mode(self) -> int:
        return self.reg[ADXL_FIFO_CTL] >> 6

    def quantise(self, g: np.ndarray) -> np.ndarray:
        fmt = self.reg[ADXL_DATA_FORMAT]
        r = fmt & 0x03
        if fmt & 0x08:  # FULL_RES: 3.9 mg/LSB (256 LSB/g), 10 + r bits
            bits, lsb_g = 10 + r, 1 / 256
        else:  # 10 bits over the range
            bits, lsb_g = 10, (2 * 2 ** (r + 1)) / 1024
        limit = 2 ** (bits - 1)
        return np.clip(np.round(g / lsb_g), -limit, limit - 1).astype(np.int64)

    def _store(self, counts: np.ndarray, t_s: np.ndarray) -> None:
        mode = self.fifo_mode
        if mode == 0:  # bypass: only the newest sample, in the output registers
            self.output = counts[-1]
            return
        for row in counts:
            if len(self.fifo) >= 32:
                if mode == 1:  # FIFO mode: stops collecting when full
                    self.lost += 1
                    self.overrun = True
                    continue
                self.fifo.popleft()  # stream: the oldest is overwritten
                self.lost += 1
                self.overrun = True
            self.fifo.append(row)

    def _data_bytes(self) -> bytes:
        sample = self.fifo[0] if self.fifo else self.output
        return np.asarray(sample, dtype="<i2").tobytes()

    def read_register(self, register: int) -> int:
        if register == ADXL_INT_SOURCE:
            entries = len(self.fifo)
            watermark = self.reg[ADXL_FIFO_CTL] & 0x1F
            value = (0x80 if entries or self.fifo_mode == 0 else 0) | (0x02 if entries >= max(watermark, 1) else 0)
            return value | (0x01 if self.overrun else 0)
        if register == ADXL_FIFO_STATUS:
            return min(len(self.fifo), 32) & 0x3F
        if ADXL_DATAX0 <= register <= ADXL_DATAX0 + 5:
            if self._latched is None:
                self._latched = self._data_bytes()
            return self._latched[register - ADXL_DATAX0]
        return self.reg[register] if register < self.registers_size else 0

    _latched: bytes | None = None

    def end_of_read(self, first_register: int, count: int) -> None:
        touched = range(first_register, first_register + count)
        if any(ADXL_DATAX0 <= r <= ADXL_DATAX0 + 5 for r in touched):
            if self.fifo:
                self.output = self.fifo.popleft()
            self.overrun = False  # DATA_READY, watermark and overrun clear by reading the data
        self._latched = None

    def write_register(self, register: int, value: int) -> None:
        if register in (ADXL_DEVID, ADXL_INT_SOURCE, ADXL_FIFO_STATUS) or ADXL_DATAX0 <= register <= 0x37:
            return  # read-only
        if register >= self.registers_size:
            return
        was_measuring = self.measuring()
        old_rate = self.reg[ADXL_BW_RATE]
        self.reg[register] = value
        if register == ADXL_FIFO_CTL and (value >> 6) == 0:
            self.fifo.clear()  # bypass mode clears the FIFO
        if self.measuring() != was_measuring or (register == ADXL_BW_RATE and value != old_rate):
            self.restart_sampling()

    def next_pointer(self, register: int) -> int:
        return register + 1 if register + 1 < self.registers_size else register


# ----------------------------------------------------------------------------- MPU-6050

MPU_SMPLRT_DIV, MPU_CONFIG, MPU_GYRO_CONFIG, MPU_ACCEL_CONFIG, MPU_FIFO_EN = 0x19, 0x1A, 0x1B, 0x1C, 0x23
MPU_INT_ENABLE, MPU_INT_STATUS, MPU_ACCEL_XOUT_H, MPU_TEMP_OUT_H, MPU_GYRO_XOUT_H = 0x38, 0x3A, 0x3B, 0x41, 0x43
MPU_USER_CTRL, MPU_PWR_MGMT_1, MPU_FIFO_COUNTH, MPU_FIFO_R_W, MPU_WHO_AM_I = 0x6A, 0x6B, 0x72, 0x74, 0x75
MPU_FIFO_SIZE = 1024


class Mpu6050Model(ChipModel):
    """MPU-6050 (register map Rev. 4.2): accel/temp/gyro data, 1024-byte FIFO, interrupt status."""

    address = 0x68
    registers_size = 0x76

    def __init__(
        self,
        *args,
        who_am_i: int = 0x68,
        gyro_deg_s: Callable[[np.ndarray], np.ndarray] | None = None,
        **kwargs,
    ) -> None:
        self.who_am_i = who_am_i
        self.gyro_deg_s = gyro_deg_s or _static((0.0, 0.0, 0.0))  # angular rate, deg/s, chip axes
        self.made_gyro: list[np.ndarray] = []  # (k, 3) int gyro counts of every sample made, in order
        self.latest_gyro = np.zeros(3, np.int64)
        self.fifo = bytearray()
        self.last_fifo_byte = 0
        self.int_status = 0
        self.latest = np.zeros(3, np.int64)
        self.resets = 0
        super().__init__(*args, **kwargs)

    def _reset_registers(self) -> None:
        self.reg[:] = bytes(self.registers_size)
        self.reg[MPU_PWR_MGMT_1] = 0x40  # SLEEP after power-up and reset
        self.reg[MPU_WHO_AM_I] = self.who_am_i
        self.reg[0x00] = 0x81  # XG_OFFS_TC: factory trim, not an id
        self.fifo.clear()
        self.int_status = 0

    def sample_rate_hz(self) -> float:
        dlpf = self.reg[MPU_CONFIG] & 0x07
        gyro_rate = 8000.0 if dlpf in (0, 7) else 1000.0
        return gyro_rate / (1 + self.reg[MPU_SMPLRT_DIV])

    def measuring(self) -> bool:
        return not self.reg[MPU_PWR_MGMT_1] & 0x40

    def quantise(self, g: np.ndarray) -> np.ndarray:
        lsb_per_g = 16384 >> ((self.reg[MPU_ACCEL_CONFIG] >> 3) & 0x03)
        return np.clip(np.round(g * lsb_per_g), -32768, 32767).astype(np.int64)

    def quantise_gyro(self, deg_s: np.ndarray) -> np.ndarray:
        """GYRO_CONFIG FS_SEL 0..3: 131 / 65.5 / 32.8 / 16.4 LSB per deg/s, int16 (the rails saturate)."""
        lsb = (131.0, 65.5, 32.8, 16.4)[(self.reg[MPU_GYRO_CONFIG] >> 3) & 0x03]
        return np.clip(np.round(deg_s * lsb), -32768, 32767).astype(np.int64)

    def all_made_gyro(self) -> np.ndarray:
        return np.concatenate(self.made_gyro) if self.made_gyro else np.zeros((0, 3), np.int64)

    def temp_raw(self) -> int:
        return int(round((self.temp_c - 36.53) * 340))  # Temp = TEMP_OUT / 340 + 36.53 degC

    def frame_bytes(self, counts: np.ndarray, gyro: np.ndarray | None = None) -> np.ndarray:
        """(k, 3) accel and gyro counts -> (k, B) FIFO bytes in register order for the enabled FIFO_EN bits."""
        k = counts.shape[0]
        gyro = np.zeros((k, 3), np.int64) if gyro is None else gyro
        parts = []
        enables = self.reg[MPU_FIFO_EN]
        if enables & 0x08:  # ACCEL_FIFO_EN: 0x3B-0x40
            parts.append(counts.astype(">i2").view(np.uint8).reshape(k, 6))
        if enables & 0x80:  # TEMP_FIFO_EN: 0x41-0x42
            parts.append(np.tile(np.array([self.temp_raw()], dtype=">i2").view(np.uint8), (k, 1)))
        for axis, bit in enumerate((0x40, 0x20, 0x10)):  # XG 0x43-0x44, YG 0x45-0x46, ZG 0x47-0x48
            if enables & bit:
                parts.append(np.ascontiguousarray(gyro[:, axis]).astype(">i2").view(np.uint8).reshape(k, 2))
        return np.concatenate(parts, axis=1) if parts else np.zeros((k, 0), np.uint8)

    def _store(self, counts: np.ndarray, t_s: np.ndarray) -> None:
        gyro = self.quantise_gyro(np.asarray(self.gyro_deg_s(t_s), dtype=np.float64).reshape(-1, 3))
        self.made_gyro.append(gyro)
        self.latest = counts[-1]
        self.latest_gyro = gyro[-1]
        self.int_status |= 0x01  # DATA_RDY_INT
        if not self.reg[MPU_USER_CTRL] & 0x40:  # FIFO_EN in USER_CTRL
            return
        frames = self.frame_bytes(counts, gyro)
        if frames.shape[1] == 0:
            return
        data = frames.tobytes()
        self.fifo += data
        if len(self.fifo) > MPU_FIFO_SIZE:
            excess = len(self.fifo) - MPU_FIFO_SIZE
            del self.fifo[:excess]  # the oldest data is lost
            self.lost += int(np.ceil(excess / frames.shape[1]))
            if self.reg[MPU_INT_ENABLE] & 0x10:
                self.int_status |= 0x10  # FIFO_OFLOW_INT

    def read_register(self, register: int) -> int:
        if register == MPU_INT_STATUS:
            value = self.int_status
            self.int_status = 0  # cleared on read (INT_RD_CLEAR = 0: cleared by reading INT_STATUS)
            return value
        if register == MPU_FIFO_COUNTH:
            self._count_latched = len(self.fifo)
            return (self._count_latched >> 8) & 0xFF
        if register == MPU_FIFO_COUNTH + 1:
            count = self._count_latched if self._count_latched is not None else len(self.fifo)
            self._count_latched = None
            return count & 0xFF
        if register == MPU_FIFO_R_W:
            if self.fifo:
                self.last_fifo_byte = self.fifo.pop(0)
            return self.last_fifo_byte
        if MPU_ACCEL_XOUT_H <= register < MPU_ACCEL_XOUT_H + 6:
            return int(np.asarray(self.latest, dtype=">i2").view(np.uint8)[register - MPU_ACCEL_XOUT_H])
        if register in (MPU_TEMP_OUT_H, MPU_TEMP_OUT_H + 1):
            return int(np.array([self.temp_raw()], dtype=">i2").view(np.uint8)[register - MPU_TEMP_OUT_H])
        if MPU_GYRO_XOUT_H <= register < MPU_GYRO_XOUT_H + 6:
            return int(np.asarray(self.latest_gyro, dtype=">i2").view(np.uint8)[register - MPU_GYRO_XOUT_H])
        return self.reg[register] if register < self.registers_size else 0

    _count_latched: int | None = None

    def write_register(self, register: int, value: int) -> None:
        if register in (MPU_WHO_AM_I, MPU_INT_STATUS) or MPU_ACCEL_XOUT_H <= register <= 0x48:
            return  # read-only
        if register >= self.registers_size or register == MPU_FIFO_R_W:
            return
        if register == MPU_PWR_MGMT_1 and value & 0x80:  # DEVICE_RESET
            self.resets += 1
            self._reset_registers()
            self.restart_sampling()
            return
        was_measuring = self.measuring()
        old = (self.reg[MPU_CONFIG], self.reg[MPU_SMPLRT_DIV])
        self.reg[register] = value
        if register == MPU_USER_CTRL and value & 0x04:  # FIFO_RESET, self-clearing
            self.fifo.clear()
            self.reg[MPU_USER_CTRL] &= ~0x04 & 0xFF
        if self.measuring() != was_measuring or (self.reg[MPU_CONFIG], self.reg[MPU_SMPLRT_DIV]) != old:
            self.restart_sampling()

    def next_pointer(self, register: int) -> int:
        if register == MPU_FIFO_R_W:
            return register  # burst reads of FIFO_R_W keep popping the FIFO
        return (register + 1) % self.registers_size
