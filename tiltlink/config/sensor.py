"""The [sensor] section: which driver reads the accelerometer, and each driver's own settings."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from tiltlink.config.checks import check, check_all_in, check_backoff, check_in


@dataclass(frozen=True)
class SimSettings:
    """The simulated sensor: an analog accelerometer (ADXL330-like) read through a 12-bit ADC."""

    seed: int = 1  # seeds the motion profile, the vibration lines and the noise
    rate_hz: float = 400.0  # sample rate
    realtime: bool = True  # pace samples on the host clock (false: as fast as read)
    offset: tuple[float, float, float] = (1.502, 1.497, 1.510)  # true zero-g output, volts
    gain: tuple[float, float, float] = (0.300, 0.297, 0.303)  # true output for 1 g, volts
    range_g: float = 3.6  # the part saturates beyond +/- this specific force, g
    bandwidth_hz: float = 50.0  # output RC filter (the ADXL330's C_X/C_Y/C_Z), first order
    noise_density_ug: float = 300.0  # white noise density, micro-g per sqrt(Hz)
    adc_bits: int = 12  # ADC resolution (0: no quantisation)
    adc_ref_v: float = 3.0  # ADC full-scale input, volts
    vibration_rms_g: float = 1.0  # total RMS of the motor lines at the mount, g
    vibration_min_hz: float = 80.0  # motor fundamentals are drawn in [min, max]
    vibration_max_hz: float = 250.0  # upper end of the motor fundamentals, Hz
    motors: int = 4  # number of motor lines (each with 2nd and 3rd harmonics)
    vibration_sweep_s: float = 0.0  # > 0: the motor lines sweep between vibration_min/max_hz with this period, s
    ext_accel: bool = True  # episodes of external (non-gravity) acceleration
    ext_accel_g: tuple[float, float] = (0.2, 0.5)  # range of an episode's peak, g
    ext_accel_every_s: float = 15.0  # mean time between episodes
    rotation_deg_s: tuple[float, float] = (2.0, 6.0)  # range of slow-rotation rates, deg/s
    hold_s: tuple[float, float] = (2.0, 5.0)  # range of hold durations, s
    # Cross-axis coupling: the symmetric off-diagonal terms [xy, xz, yz] of the matrix T that undoes
    # it (the [calibration] misalignment a six-plus-pose calibration finds); 0.01 is about 0.6 deg.
    misalignment: tuple[float, float, float] = (0.0, 0.0, 0.0)
    temp_start_c: float = 25.0  # chip temperature at t = 0, deg C
    temp_end_c: float = 25.0  # the temperature ramps linearly to this over temp_ramp_s, then holds
    temp_ramp_s: float = 600.0  # duration of the temperature ramp, s
    temp_ref_c: float = 25.0  # temperature at which offset and gain are the values above
    offset_temp_g: tuple[float, float, float] = (0.0, 0.0, 0.0)  # zero-g drift, g per deg C (MPU-6050: ~1e-3)
    offset_temp2_g: tuple[float, float, float] = (0.0, 0.0, 0.0)  # quadratic zero-g drift, g per deg C^2
    gain_temp: tuple[float, float, float] = (0.0, 0.0, 0.0)  # relative sensitivity drift per deg C (~2e-4)
    report_temp: bool = False  # the sim reports temp_c with its samples (as an MPU-6050 driver does)
    # Motion and external-acceleration variants (benchmarks); the defaults are the tour above.
    # "tour" (holds + slow rotations) | "static" (holds, jumps between poses) | "rotate" | motion that fools
    # eq. 13: "handheld" (swings about a pivot) | "translate" (horizontal strokes) | "turn" (a vehicle's
    # constant-speed turns) | "flight" (a multirotor: specific force along its thrust axis)
    profile: str = "tour"
    rotation_axis: str = "x"  # profile "rotate": full turns about this body axis ("x" roll, "y" pitch)
    ext_accel_s: tuple[float, float] = (0.5, 4.0)  # range of an episode's duration, s
    ext_accel_direction: str = "vertical"  # "vertical" (mainly, 0-25 % horizontal) | "horizontal" | "any"
    # Profile "handheld": holds, then swings to the next pose (minimum-jerk) about a pivot (wrist, elbow).
    lever_arm_m: tuple[float, float, float] = (0.3, 0.1, 0.05)  # the sensor from the pivot, body frame FLU, m
    handheld_rate_deg_s: tuple[float, float] = (90.0, 200.0)  # range of a swing's peak angular rate, deg/s
    handheld_hold_s: tuple[float, float] = (0.5, 2.0)  # range of the pauses between swings, s
    # Profile "translate": the tour's rotations, with back-and-forth horizontal strokes (minimum-jerk).
    translate_accel_g: tuple[float, float] = (0.08, 0.22)  # range of a stroke's peak acceleration, g
    translate_stroke_m: tuple[float, float] = (0.1, 0.4)  # range of a stroke's length, m
    translate_strokes: tuple[int, int] = (2, 6)  # strokes per episode (episodes hold_s apart)
    # Profile "turn": a level vehicle at constant speed, straights (hold_s) and turns, yaw rate eased in/out.
    turn_speed_m_s: float = 10.0  # forward speed, m/s
    turn_accel_g: tuple[float, float] = (0.1, 0.25)  # range of a turn's centripetal acceleration, g
    turn_angle_deg: tuple[float, float] = (45.0, 270.0)  # range of a turn's heading change, deg (left or right)
    # Profile "flight": hover (hold_s), then a horizontal move (minimum-snap); the attitude is the thrust's.
    flight_tilt_deg: tuple[float, float] = (5.0, 25.0)  # range of a move's peak tilt (from its peak acceleration)
    flight_move_m: tuple[float, float] = (2.0, 8.0)  # range of a move's length, m
    flight_drag_per_s: float = 0.15  # rotor drag: -k v in the rotor plane, (m/s^2) per (m/s)
    # Gyro (MPU-6050-like): w_out = clip((1 + scale_error) w + bias + walk + noise, +/- gyro_range_deg_s).
    gyro: bool = False  # the sim reports gyro_rad_s with its samples (chip axes, as the accelerometer's)
    gyro_range_deg_s: float = 500.0  # full scale, deg/s (MPU-6050: 250, 500, 1000 or 2000)
    gyro_noise_density_deg_s: float = 0.005  # white rate noise, deg/s per sqrt(Hz) (sampled at rate_hz)
    gyro_bias_deg_s: tuple[float, float, float] = (0.5, -0.8, 0.3)  # zero-rate offset at t = 0, deg/s
    gyro_bias_walk_deg_s: float = 0.002  # bias random walk, deg/s per sqrt(s)
    gyro_scale_error: tuple[float, float, float] = (0.01, -0.015, 0.02)  # relative sensitivity error per axis

    def validate(self, key: str) -> None:
        check_in(f"{key}.seed", self.seed, 0, 2**63 - 1)
        check_in(f"{key}.rate_hz", self.rate_hz, 1, 100_000, "Hz")
        check_all_in(f"{key}.offset", self.offset, -1000, 1000, "V")
        check(
            all(1e-6 <= abs(b) <= 1000 for b in self.gain),
            f"{key}.gain",
            list(self.gain),
            "every gain must be non-zero, 1e-6 to 1000 V/g in size",
        )
        check(1 < self.range_g <= 1000, f"{key}.range_g", self.range_g, "must be in (1, 1000] g")
        check_in(f"{key}.bandwidth_hz", self.bandwidth_hz, 0.01, 100_000, "Hz")
        check_in(f"{key}.noise_density_ug", self.noise_density_ug, 0, 1e6, "ug/sqrt(Hz)")
        check(0 <= self.adc_bits <= 32, f"{key}.adc_bits", self.adc_bits, "must be in 0..32")
        check_in(f"{key}.adc_ref_v", self.adc_ref_v, 0.001, 1000, "V")
        check_in(f"{key}.vibration_rms_g", self.vibration_rms_g, 0, 100, "g")
        check_in(f"{key}.vibration_max_hz", self.vibration_max_hz, 0.01, 100_000, "Hz")
        check(
            0.01 <= self.vibration_min_hz <= self.vibration_max_hz,
            f"{key}.vibration_min_hz",
            self.vibration_min_hz,
            "must be >= 0.01 Hz and <= vibration_max_hz",
        )
        check(1 <= self.motors <= 16, f"{key}.motors", self.motors, "must be in 1..16")
        check_in(f"{key}.vibration_sweep_s", self.vibration_sweep_s, 0.1, 1e6, "s (0: fixed lines)", off=True)
        check(
            0 <= self.ext_accel_g[0] <= self.ext_accel_g[1] <= 100,
            f"{key}.ext_accel_g",
            list(self.ext_accel_g),
            "must be [low, high] with 0 <= low <= high <= 100 g",
        )
        check_in(f"{key}.ext_accel_every_s", self.ext_accel_every_s, 0.01, 1e6, "s")
        check(
            0.001 <= self.rotation_deg_s[0] <= self.rotation_deg_s[1] <= 3600,
            f"{key}.rotation_deg_s",
            list(self.rotation_deg_s),
            "must be [low, high] with 0.001 <= low <= high <= 3600 deg/s",
        )
        profiles = ("tour", "static", "rotate", "handheld", "translate", "turn", "flight")
        check(self.profile in profiles, f"{key}.profile", self.profile, f"one of {', '.join(profiles)}")
        check(self.rotation_axis in ("x", "y"), f"{key}.rotation_axis", self.rotation_axis, 'one of "x", "y"')
        check(
            0.001 <= self.ext_accel_s[0] <= self.ext_accel_s[1] <= 1e6,
            f"{key}.ext_accel_s",
            list(self.ext_accel_s),
            "must be [low, high] with 0.001 <= low <= high <= 1e6 s",
        )
        check(
            self.ext_accel_direction in ("vertical", "horizontal", "any"),
            f"{key}.ext_accel_direction",
            self.ext_accel_direction,
            'one of "vertical", "horizontal", "any"',
        )
        check(
            0.001 <= self.hold_s[0] <= self.hold_s[1] <= 1e6,
            f"{key}.hold_s",
            list(self.hold_s),
            "must be [low, high], 0.001 <= low <= high <= 1e6 s",
        )
        check(
            all(abs(v) <= 0.2 for v in self.misalignment),
            f"{key}.misalignment",
            list(self.misalignment),
            "every term must be within +/-0.2",
        )
        for name in ("temp_start_c", "temp_end_c", "temp_ref_c"):
            check_in(f"{key}.{name}", getattr(self, name), -60, 150, "deg C")
        check_in(f"{key}.temp_ramp_s", self.temp_ramp_s, 0.001, 1e7, "s")
        check_all_in(f"{key}.offset_temp_g", self.offset_temp_g, -1, 1, "g/deg C")
        check_all_in(f"{key}.offset_temp2_g", self.offset_temp2_g, -0.01, 0.01, "g/deg C^2")
        check_all_in(f"{key}.gain_temp", self.gain_temp, -0.005, 0.005, "per deg C")
        check(
            all(math.isfinite(v) and abs(v) <= 2.0 for v in self.lever_arm_m),
            f"{key}.lever_arm_m",
            list(self.lever_arm_m),
            "every term must be within +/-2 m",
        )
        for name, unit in (
            ("handheld_rate_deg_s", "deg/s"),
            ("handheld_hold_s", "s"),
            ("translate_accel_g", "g"),
            ("translate_stroke_m", "m"),
            ("turn_accel_g", "g"),
            ("turn_angle_deg", "deg"),
            ("flight_move_m", "m"),
        ):
            low, high = getattr(self, name)
            check(
                0 < low <= high < math.inf, f"{key}.{name}", [low, high], f"must be [low, high] {unit}, 0 < low <= high"
            )
        check(
            1 <= self.translate_strokes[0] <= self.translate_strokes[1] <= 100,
            f"{key}.translate_strokes",
            list(self.translate_strokes),
            "must be [low, high] with 1 <= low <= high <= 100",
        )
        check(0 < self.turn_speed_m_s <= 100, f"{key}.turn_speed_m_s", self.turn_speed_m_s, "must be in (0, 100] m/s")
        check(
            0 < self.flight_tilt_deg[0] <= self.flight_tilt_deg[1] <= 60,
            f"{key}.flight_tilt_deg",
            list(self.flight_tilt_deg),
            "must be [low, high] with 0 < low <= high <= 60 deg",
        )
        check(0 <= self.flight_drag_per_s <= 5, f"{key}.flight_drag_per_s", self.flight_drag_per_s, "must be in [0, 5]")
        check(
            0 < self.gyro_range_deg_s <= 10_000,
            f"{key}.gyro_range_deg_s",
            self.gyro_range_deg_s,
            "must be in (0, 10000] deg/s",
        )
        check(
            self.gyro_noise_density_deg_s >= 0,
            f"{key}.gyro_noise_density_deg_s",
            self.gyro_noise_density_deg_s,
            "must be >= 0",
        )
        check(
            all(math.isfinite(v) for v in self.gyro_bias_deg_s),
            f"{key}.gyro_bias_deg_s",
            list(self.gyro_bias_deg_s),
            "every term must be finite",
        )
        check(self.gyro_bias_walk_deg_s >= 0, f"{key}.gyro_bias_walk_deg_s", self.gyro_bias_walk_deg_s, "must be >= 0")
        check(
            all(abs(v) < 0.5 for v in self.gyro_scale_error),
            f"{key}.gyro_scale_error",
            list(self.gyro_scale_error),
            "every term must be within +/-0.5",
        )


@dataclass(frozen=True)
class CsvSettings:
    """A recorded input CSV (docs/design.md §7) played as a sensor."""

    path: str = ""  # the CSV file (columns time_s,x,y,z[,temp_c])
    realtime: bool = True  # pace samples at their recorded times (false: as fast as read)
    block_samples: int = 4096  # samples per block when not paced

    def validate(self, key: str) -> None:
        check_in(f"{key}.block_samples", self.block_samples, 1, 1_000_000)


@dataclass(frozen=True)
class SerialSettings:
    """A microcontroller bridge on a serial port (drivers/PROTOCOL.md): ascii lines or binary frames."""

    port: str = ""  # e.g. /dev/serial/by-id/usb-Arduino_..., /dev/ttyACM0, /dev/ttyUSB0
    baud: int = 230400  # line speed (binary at 1 kHz needs >= 230400; USB CDC ignores it)
    format: str = "binary"  # "ascii" (one sample per text line) | "binary" (CRC-checked frames)
    columns: str = ""  # ascii: "" = by field count (PROTOCOL.md: 3 to 8 fields) or e.g. "x,y,z,temp_c,gx,gy,gz"
    scale: float = 1.0  # driver unit per raw count (x, y, z are multiplied by this; e.g. ADC volts per count)
    gyro_scale: float = 0.001  # rad/s per raw gyro count (gx, gy, gz; 0.001: the bridge sends mrad/s)
    raw_min: float = -32768.0  # raw value (before scale) at which the part or ADC saturates low (clipping)
    raw_max: float = 32767.0  # raw value (before scale) at which it saturates high
    rate_hz: float = 0.0  # nominal sample rate; 0: measured from the first probe_s of data at open
    probe_s: float = 0.5  # how long open() listens to measure the rate and check the format
    timeout_s: float = 2.0  # no valid sample for this long: the bridge is gone (DriverError)

    def validate(self, key: str) -> None:
        formats = ("ascii", "binary")
        check(self.format in formats, f"{key}.format", self.format, f"must be one of {', '.join(formats)}")
        check_in(f"{key}.baud", self.baud, 50, 10_000_000, "baud")
        names = [c.strip() for c in self.columns.split(",")] if self.columns else []
        allowed = ("t_us", "x", "y", "z", "temp_c", "gx", "gy", "gz")
        gyro = {"gx", "gy", "gz"} & set(names)
        check(
            not names
            or (
                {"x", "y", "z"} <= set(names) <= set(allowed) and len(set(names)) == len(names) and len(gyro) in (0, 3)
            ),
            f"{key}.columns",
            self.columns,
            "must be empty or a comma list of x,y,z with optional t_us, temp_c and gx,gy,gz (all three), each once",
        )
        check(1e-12 <= abs(self.scale) <= 1e12, f"{key}.scale", self.scale, "must be non-zero, 1e-12 to 1e12 in size")
        check(
            1e-12 <= abs(self.gyro_scale) <= 1e12,
            f"{key}.gyro_scale",
            self.gyro_scale,
            "must be non-zero, 1e-12 to 1e12 in size (rad/s per count)",
        )
        check_in(f"{key}.raw_min", self.raw_min, -(2.0**32), 2.0**32)
        check_in(f"{key}.raw_max", self.raw_max, -(2.0**32), 2.0**32)
        check(self.raw_min < self.raw_max, f"{key}.raw_min", self.raw_min, "must be < raw_max")
        check_in(f"{key}.rate_hz", self.rate_hz, 1, 100_000, "Hz (0: measure)", off=True)
        check(0.05 <= self.probe_s <= 10, f"{key}.probe_s", self.probe_s, "must be in [0.05, 10] s")
        check_in(f"{key}.timeout_s", self.timeout_s, 0.01, 3600, "s")


@dataclass(frozen=True)
class IioSettings:
    """A Linux industrial-I/O accelerometer: sysfs attributes or the buffered character device."""

    root: str = "/"  # device root: sysfs under ROOT/sys/bus/iio/devices, nodes under ROOT/dev
    device: str = ""  # IIO name (e.g. "adxl345"), index ("0") or "iio:device0"; "" = the first accelerometer
    mode: str = "buffered"  # "buffered" (/dev/iio:deviceN, full rate) | "sysfs" (polls in_accel_*_raw, low rates)
    rate_hz: float = 0.0  # sampling_frequency to set; 0 keeps the device's (sysfs mode polls at it, else 100 Hz)
    trigger: str = ""  # buffered: trigger name written to trigger/current_trigger; "" leaves it as it is
    buffer_samples: int = 1024  # buffered: kernel buffer length (buffer/length), samples
    timeout_s: float = 2.0  # buffered: no data for this long: the device is gone (DriverError)

    def validate(self, key: str) -> None:
        modes = ("buffered", "sysfs")
        check(self.mode in modes, f"{key}.mode", self.mode, f"must be one of {', '.join(modes)}")
        check(bool(self.root), f"{key}.root", self.root, "must be a directory ('/' on a real system)")
        check_in(f"{key}.rate_hz", self.rate_hz, 1, 100_000, "Hz (0: keep the device's)", off=True)
        check_in(f"{key}.buffer_samples", self.buffer_samples, 2, 1_000_000)
        check_in(f"{key}.timeout_s", self.timeout_s, 0.01, 3600, "s")


@dataclass(frozen=True)
class Adxl345Settings:
    """An ADXL345 on I2C (smbus2), FIFO in stream mode, full resolution (256 LSB/g); driver unit g."""

    bus: int = 1  # I2C bus number: /dev/i2c-N (1 on a Raspberry Pi's GPIO header)
    address: int = 0x53  # 0x53 (SDO/ALT low) or 0x1D (SDO/ALT high)
    range_g: int = 16  # measurement range: 2, 4, 8 or 16 g
    rate_hz: float = 3200.0  # output data rate 3200 / 2^k (BW_RATE); the chip's anti-alias bandwidth is rate/2

    def validate(self, key: str) -> None:
        check(0 <= self.bus <= 255, f"{key}.bus", self.bus, "must be in 0..255 (/dev/i2c-N)")
        check(self.address in (0x53, 0x1D), f"{key}.address", self.address, "must be 0x53 (83) or 0x1D (29)")
        check(self.range_g in (2, 4, 8, 16), f"{key}.range_g", self.range_g, "must be 2, 4, 8 or 16")
        rates = [3200.0 / 2**k for k in range(16)]
        allowed = "must be 3200, 1600, 800, 400, 200, 100, ... (3200/2^k)"
        check(self.rate_hz in rates, f"{key}.rate_hz", self.rate_hz, allowed)


@dataclass(frozen=True)
class Mpu6050Settings:
    """An MPU-6050 on I2C (smbus2), accelerometer, gyro and temperature through the FIFO; driver unit g."""

    bus: int = 1  # I2C bus number: /dev/i2c-N
    address: int = 0x68  # 0x68 (AD0 low) or 0x69 (AD0 high)
    range_g: int = 4  # accelerometer full scale: 2, 4, 8 or 16 g (ACCEL_CONFIG.AFS_SEL)
    rate_hz: float = 1000.0  # sample rate 1000 / (1 + SMPLRT_DIV), at most 1000 (the accelerometer's output rate)
    dlpf_hz: int = 44  # on-chip low-pass (CONFIG.DLPF_CFG), accel bandwidth: 260, 184, 94, 44, 21, 10 or 5 Hz
    temperature: bool = True  # put TEMP_OUT in the FIFO too (2 more bytes per sample)
    gyro: bool = True  # put the gyro in the FIFO too (6 more bytes per sample): gyro-aided tilt ([gyro])
    gyro_range_deg_s: int = 2000  # gyro full scale: 250, 500, 1000 or 2000 deg/s (GYRO_CONFIG.FS_SEL)

    def validate(self, key: str) -> None:
        check(0 <= self.bus <= 255, f"{key}.bus", self.bus, "must be in 0..255 (/dev/i2c-N)")
        check(self.address in (0x68, 0x69), f"{key}.address", self.address, "must be 0x68 (104) or 0x69 (105)")
        check(self.range_g in (2, 4, 8, 16), f"{key}.range_g", self.range_g, "must be 2, 4, 8 or 16")
        check(
            1000.0 / 256 <= self.rate_hz <= 1000.0  # first: 1000 / 5e-324 is inf, and round(inf) raises
            and abs(1000.0 / self.rate_hz - round(1000.0 / self.rate_hz)) < 1e-9
            and 1 <= round(1000.0 / self.rate_hz) <= 256,
            f"{key}.rate_hz",
            self.rate_hz,
            "must be 1000 / n for n in 1..256 (1000, 500, 333.33.., 250, 200, ...)",
        )
        bandwidths = (260, 184, 94, 44, 21, 10, 5)
        check(self.dlpf_hz in bandwidths, f"{key}.dlpf_hz", self.dlpf_hz, "must be one of 260, 184, 94, 44, 21, 10, 5")
        check(
            self.gyro_range_deg_s in (250, 500, 1000, 2000),
            f"{key}.gyro_range_deg_s",
            self.gyro_range_deg_s,
            "must be 250, 500, 1000 or 2000",
        )


DRIVERS = ("sim", "csv", "serial", "iio", "adxl345", "mpu6050")


@dataclass(frozen=True)
class SensorSettings:
    driver: str = "sim"  # which driver reads the accelerometer: sim | csv | serial | iio | adxl345 | mpu6050
    block_s: float = 0.02  # the main loop asks the driver for at most this much data at a time
    align_reads: bool = True  # each read ends on the sample of the next output tick (sent as soon as it arrives)
    reconnect_min_s: float = 0.1  # a lost or missing sensor is reopened after this wait, doubling each failure
    reconnect_max_s: float = 0.5  # ... up to this wait (with probe_s, it bounds the recovery after a replug)
    gap_burst_s: float = 1.0  # lost-sample gaps closer than this are one burst: one warning, not one per gap
    stuck_s: float = 0.5  # all axes bitwise unchanged for longer than this: a stuck sensor (lost); 0: off; not sim/csv
    rate_tolerance: float = 0.2  # samples/s this far (a fraction) from the expected rate: warned once; 0: off
    rate_stop_factor: float = 2.0  # beyond this factor either way no tilt is sent until the rate is back; 0: off
    rate_window_s: float = 2.0  # the sample rate is measured over windows of this much host time
    sim: SimSettings = field(default_factory=SimSettings)
    csv: CsvSettings = field(default_factory=CsvSettings)
    serial: SerialSettings = field(default_factory=SerialSettings)
    iio: IioSettings = field(default_factory=IioSettings)
    adxl345: Adxl345Settings = field(default_factory=Adxl345Settings)
    mpu6050: Mpu6050Settings = field(default_factory=Mpu6050Settings)

    def validate(self, key: str) -> None:
        check(self.driver in DRIVERS, f"{key}.driver", self.driver, f"must be one of {', '.join(DRIVERS)}")
        check_in(f"{key}.block_s", self.block_s, 0.001, 1, "s")
        check_backoff(key, self.reconnect_min_s, self.reconnect_max_s)
        check(0 <= self.gap_burst_s <= 3600, f"{key}.gap_burst_s", self.gap_burst_s, "must be in [0, 3600] s")
        check_in(f"{key}.stuck_s", self.stuck_s, 0.01, 3600, "s", off=True)
        check(0 <= self.rate_tolerance < 1, f"{key}.rate_tolerance", self.rate_tolerance, "must be in [0, 1) (0: off)")
        check(
            self.rate_stop_factor == 0 or 1 + self.rate_tolerance < self.rate_stop_factor <= 100,
            f"{key}.rate_stop_factor",
            self.rate_stop_factor,
            "must be 0 (off) or in (1 + rate_tolerance, 100]",
        )
        check(0.1 <= self.rate_window_s <= 600, f"{key}.rate_window_s", self.rate_window_s, "must be in [0.1, 600] s")
        self.sim.validate(f"{key}.sim")
        self.csv.validate(f"{key}.csv")
        self.serial.validate(f"{key}.serial")
        self.iio.validate(f"{key}.iio")
        self.adxl345.validate(f"{key}.adxl345")
        self.mpu6050.validate(f"{key}.mpu6050")


__all__ = [
    "DRIVERS",
    "Adxl345Settings",
    "CsvSettings",
    "IioSettings",
    "Mpu6050Settings",
    "SensorSettings",
    "SerialSettings",
    "SimSettings",
]
