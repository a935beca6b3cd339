"""TOML -> frozen dataclasses. Every setting has its default here; validation names the key.

The layout of the file is the layout of the dataclasses: a section per dataclass field of
``Config``, a sub-table per nested dataclass (``[sensor.sim]``). Unknown keys, wrong types and
out-of-range values raise ``ConfigError`` with the file, the key and what is allowed.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import ipaddress
import math
import os
import re
import stat
import sys
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

from tiltlink.errors import ConfigError

MOUNT_LETTERS = {"F": (1, 0, 0), "B": (-1, 0, 0), "L": (0, 1, 0), "R": (0, -1, 0), "U": (0, 0, 1), "D": (0, 0, -1)}


Matrix3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]


def _det3(m: Matrix3) -> float:
    (a, b, c), (d, e, f), (g, h, i) = m
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


_SHOWN_CHARS = 120  # an error quotes at most this much of a value (a 1 MB string is not echoed whole)


def _shown(value: Any) -> str:
    """repr(value) for an error message, cut to _SHOWN_CHARS."""
    try:
        text = repr(value)
    except RecursionError:  # a list nested too deep to print
        text = f"<{type(value).__name__} nested too deep to show>"
    return text if len(text) <= _SHOWN_CHARS else text[: _SHOWN_CHARS - 5] + "[...]"


def _check(ok: bool, key: str, value: Any, allowed: str) -> None:
    if not ok:
        raise ConfigError(f"{key} = {_shown(value)}: {allowed}")


def _check_in(key: str, value: float, lo: float, hi: float, unit: str = "", *, off: bool = False) -> None:
    """value in [lo, hi] (or exactly 0 when ``off``: the setting's "0: off"), with a message saying so."""
    unit_text = f" {unit}" if unit else ""
    allowed = f"must be 0 (off) or in [{lo:g}, {hi:g}]{unit_text}" if off else f"must be in [{lo:g}, {hi:g}]{unit_text}"
    _check((off and value == 0) or lo <= value <= hi, key, value, allowed)


def _check_all_in(key: str, values: tuple[float, ...], lo: float, hi: float, unit: str = "") -> None:
    """Every element of a list setting in [lo, hi]."""
    unit_text = f" {unit}" if unit else ""
    _check(all(lo <= v <= hi for v in values), key, list(values), f"every value must be in [{lo:g}, {hi:g}]{unit_text}")


MAX_TEXT_CHARS = 4096  # a setting's string (a path: Linux PATH_MAX) is at most this long
MAX_NESTING = 8  # tables and lists in a config file nest at most this deep (the deepest setting needs 4)


def _check_text(key: str, value: str) -> None:
    """A string setting: no control characters (a NUL cuts a path short in the C library), bounded length.

    The message never quotes the value (it may be the signing key)."""
    if len(value) > MAX_TEXT_CHARS:
        raise ConfigError(f"{key}: must be at most {MAX_TEXT_CHARS} characters, not {len(value)}")
    for position, char in enumerate(value, start=1):
        if ord(char) < 0x20 or 0x7F <= ord(char) < 0xA0:
            raise ConfigError(f"{key}: must not contain control characters (U+{ord(char):04X} at character {position})")


_LABEL = r"[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
_HOSTNAME = re.compile(rf"{_LABEL}(\.{_LABEL})*\.?")


def _is_host(text: str) -> bool:
    """An IPv4/IPv6 address or a DNS host name (RFC 1123)."""
    try:
        ipaddress.ip_address(text)
        return True
    except ValueError:
        return len(text) <= 253 and _HOSTNAME.fullmatch(text) is not None


def _check_host(key: str, value: str) -> None:
    _check(_is_host(value), key, value, "must be an IP address or a host name, e.g. '127.0.0.1' or '0.0.0.0'")


CONNECT_SCHEMES = ("udpin", "udpout", "udp", "udpbcast", "tcp", "tcpin")
_CONNECT_FORMS = (
    "must be udpin:HOST:PORT, udpout:HOST:PORT, udpbcast:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT "
    "(port 1-65535) or a serial device /dev/...[,BAUD]"
)


def check_connect(key: str, connect: str) -> None:
    """A MAVLink connection string tiltlink can open: a known scheme with a host and a port in 1..65535,
    or a serial device path with an optional baud rate. Syntax only: see ``check_connect_target``."""
    _check_text(key, connect)
    if connect.startswith("/"):
        device, sep, baud = connect.rpartition(",")
        if not sep:
            device = connect
        elif not (baud.isdigit() and 50 <= int(baud) <= 10_000_000):
            _check(False, key, connect, f"baud rate {baud!r} of {device} must be an integer in 50..10000000")
        _check(device not in ("/", ""), key, connect, _CONNECT_FORMS)
        return
    scheme, _, rest = connect.partition(":")
    host, _, port = rest.rpartition(":")
    if scheme not in CONNECT_SCHEMES or not _is_host(host):
        _check(False, key, connect, _CONNECT_FORMS)
    _check(port.isdigit() and 1 <= int(port) <= 65535, key, connect, f"port {port!r} must be an integer in 1..65535")


def check_connect_target(key: str, connect: str) -> None:
    """A serial-device connection string must not name something that exists and is not a device
    (a log file, a folder, a FIFO): pymavlink would read a regular file as a flight log."""
    if not connect.startswith("/"):
        return
    device = connect.rpartition(",")[0] if "," in connect else connect
    try:
        info = os.stat(device)
    except OSError:
        return  # missing: the output waits for it (a USB adapter plugged in later)
    if not stat.S_ISCHR(info.st_mode):
        raise ConfigError(f"{key} = {_shown(connect)}: {device} is {_file_kind(info.st_mode)}, not a serial device")


def _file_kind(mode: int) -> str:
    for test, name in (
        (stat.S_ISREG, "a regular file"),
        (stat.S_ISDIR, "a folder"),
        (stat.S_ISFIFO, "a FIFO (named pipe)"),
        (stat.S_ISSOCK, "a socket"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def check_regular_file(where: str, path: str | os.PathLike[str]) -> os.stat_result:
    """Stats a file the config names that tiltlink reads, before opening it: only a regular file will
    do (a FIFO would block the open forever, a device could be a serial port that resets its board).

    Returns the stat result; raises ConfigError (naming ``where``) when it is missing or not a regular file.
    """
    try:
        info = os.stat(path)
    except OSError as exc:
        raise ConfigError(f"{where}: cannot open: {exc.strerror}") from None
    if not stat.S_ISREG(info.st_mode):
        raise ConfigError(f"{where}: {_file_kind(info.st_mode)}, not a regular file")
    return info


# Operating range of the accelerometers tiltlink reads (ADXL345, MPU-6050, LIS3DH, ADXL335: -40..85 deg C).
CHIP_TEMP_RANGE_C = (-40.0, 85.0)
MIN_GAIN_SCALE = 0.5  # s(T) below this: a calibration that (nearly) divides by zero, not a real chip's drift


def _lowest_on(coeffs: tuple[float, ...], lo: float, hi: float) -> tuple[float, float]:
    """(min of 1 + sum_k c_k x^(k+1) over x in [lo, hi], the x where it is); k = 0..2 (up to cubic)."""
    c = (list(coeffs) + [0.0, 0.0, 0.0])[:3]

    def s(x: float) -> float:
        return 1.0 + c[0] * x + c[1] * x * x + c[2] * x**3

    xs = [lo, hi]
    a, b, d = 3.0 * c[2], 2.0 * c[1], c[0]  # s'(x) = a x^2 + b x + d
    if a != 0.0:
        disc = b * b - 4.0 * a * d
        if disc >= 0.0:
            xs += [(-b + sign * math.sqrt(disc)) / (2.0 * a) for sign in (1.0, -1.0)]
    elif b != 0.0:
        xs.append(-d / b)
    inside = [x for x in xs if lo <= x <= hi]
    return min((s(x), x) for x in inside)


def _check_backoff(key: str, min_s: float, max_s: float) -> None:
    """A reconnect backoff: reconnect_min_s in (0, 60], reconnect_max_s in [reconnect_min_s, 60]."""
    _check_in(f"{key}.reconnect_min_s", min_s, 0.01, 60, "s")
    _check(min_s <= max_s <= 60, f"{key}.reconnect_max_s", max_s, "must be in [reconnect_min_s, 60] s")


# ----------------------------------------------------------------------------- sensor drivers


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
        _check_in(f"{key}.seed", self.seed, 0, 2**63 - 1)
        _check_in(f"{key}.rate_hz", self.rate_hz, 1, 100_000, "Hz")
        _check_all_in(f"{key}.offset", self.offset, -1000, 1000, "V")
        _check(
            all(1e-6 <= abs(b) <= 1000 for b in self.gain),
            f"{key}.gain",
            list(self.gain),
            "every gain must be non-zero, 1e-6 to 1000 V/g in size",
        )
        _check(1 < self.range_g <= 1000, f"{key}.range_g", self.range_g, "must be in (1, 1000] g")
        _check_in(f"{key}.bandwidth_hz", self.bandwidth_hz, 0.01, 100_000, "Hz")
        _check_in(f"{key}.noise_density_ug", self.noise_density_ug, 0, 1e6, "ug/sqrt(Hz)")
        _check(0 <= self.adc_bits <= 32, f"{key}.adc_bits", self.adc_bits, "must be in 0..32")
        _check_in(f"{key}.adc_ref_v", self.adc_ref_v, 0.001, 1000, "V")
        _check_in(f"{key}.vibration_rms_g", self.vibration_rms_g, 0, 100, "g")
        _check_in(f"{key}.vibration_max_hz", self.vibration_max_hz, 0.01, 100_000, "Hz")
        _check(
            0.01 <= self.vibration_min_hz <= self.vibration_max_hz,
            f"{key}.vibration_min_hz",
            self.vibration_min_hz,
            "must be >= 0.01 Hz and <= vibration_max_hz",
        )
        _check(1 <= self.motors <= 16, f"{key}.motors", self.motors, "must be in 1..16")
        _check_in(f"{key}.vibration_sweep_s", self.vibration_sweep_s, 0.1, 1e6, "s (0: fixed lines)", off=True)
        _check(
            0 <= self.ext_accel_g[0] <= self.ext_accel_g[1] <= 100,
            f"{key}.ext_accel_g",
            list(self.ext_accel_g),
            "must be [low, high] with 0 <= low <= high <= 100 g",
        )
        _check_in(f"{key}.ext_accel_every_s", self.ext_accel_every_s, 0.01, 1e6, "s")
        _check(
            0.001 <= self.rotation_deg_s[0] <= self.rotation_deg_s[1] <= 3600,
            f"{key}.rotation_deg_s",
            list(self.rotation_deg_s),
            "must be [low, high] with 0.001 <= low <= high <= 3600 deg/s",
        )
        profiles = ("tour", "static", "rotate", "handheld", "translate", "turn", "flight")
        _check(self.profile in profiles, f"{key}.profile", self.profile, f"one of {', '.join(profiles)}")
        _check(self.rotation_axis in ("x", "y"), f"{key}.rotation_axis", self.rotation_axis, 'one of "x", "y"')
        _check(
            0.001 <= self.ext_accel_s[0] <= self.ext_accel_s[1] <= 1e6,
            f"{key}.ext_accel_s",
            list(self.ext_accel_s),
            "must be [low, high] with 0.001 <= low <= high <= 1e6 s",
        )
        _check(
            self.ext_accel_direction in ("vertical", "horizontal", "any"),
            f"{key}.ext_accel_direction",
            self.ext_accel_direction,
            'one of "vertical", "horizontal", "any"',
        )
        _check(
            0.001 <= self.hold_s[0] <= self.hold_s[1] <= 1e6,
            f"{key}.hold_s",
            list(self.hold_s),
            "must be [low, high], 0.001 <= low <= high <= 1e6 s",
        )
        _check(
            all(abs(v) <= 0.2 for v in self.misalignment),
            f"{key}.misalignment",
            list(self.misalignment),
            "every term must be within +/-0.2",
        )
        for name in ("temp_start_c", "temp_end_c", "temp_ref_c"):
            _check_in(f"{key}.{name}", getattr(self, name), -60, 150, "deg C")
        _check_in(f"{key}.temp_ramp_s", self.temp_ramp_s, 0.001, 1e7, "s")
        _check_all_in(f"{key}.offset_temp_g", self.offset_temp_g, -1, 1, "g/deg C")
        _check_all_in(f"{key}.offset_temp2_g", self.offset_temp2_g, -0.01, 0.01, "g/deg C^2")
        _check_all_in(f"{key}.gain_temp", self.gain_temp, -0.005, 0.005, "per deg C")
        _check(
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
            _check(
                0 < low <= high < math.inf, f"{key}.{name}", [low, high], f"must be [low, high] {unit}, 0 < low <= high"
            )
        _check(
            1 <= self.translate_strokes[0] <= self.translate_strokes[1] <= 100,
            f"{key}.translate_strokes",
            list(self.translate_strokes),
            "must be [low, high] with 1 <= low <= high <= 100",
        )
        _check(0 < self.turn_speed_m_s <= 100, f"{key}.turn_speed_m_s", self.turn_speed_m_s, "must be in (0, 100] m/s")
        _check(
            0 < self.flight_tilt_deg[0] <= self.flight_tilt_deg[1] <= 60,
            f"{key}.flight_tilt_deg",
            list(self.flight_tilt_deg),
            "must be [low, high] with 0 < low <= high <= 60 deg",
        )
        _check(
            0 <= self.flight_drag_per_s <= 5, f"{key}.flight_drag_per_s", self.flight_drag_per_s, "must be in [0, 5]"
        )
        _check(
            0 < self.gyro_range_deg_s <= 10_000,
            f"{key}.gyro_range_deg_s",
            self.gyro_range_deg_s,
            "must be in (0, 10000] deg/s",
        )
        _check(
            self.gyro_noise_density_deg_s >= 0,
            f"{key}.gyro_noise_density_deg_s",
            self.gyro_noise_density_deg_s,
            "must be >= 0",
        )
        _check(
            all(math.isfinite(v) for v in self.gyro_bias_deg_s),
            f"{key}.gyro_bias_deg_s",
            list(self.gyro_bias_deg_s),
            "every term must be finite",
        )
        _check(self.gyro_bias_walk_deg_s >= 0, f"{key}.gyro_bias_walk_deg_s", self.gyro_bias_walk_deg_s, "must be >= 0")
        _check(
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
        _check_in(f"{key}.block_samples", self.block_samples, 1, 1_000_000)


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
        _check(self.format in formats, f"{key}.format", self.format, f"must be one of {', '.join(formats)}")
        _check_in(f"{key}.baud", self.baud, 50, 10_000_000, "baud")
        names = [c.strip() for c in self.columns.split(",")] if self.columns else []
        allowed = ("t_us", "x", "y", "z", "temp_c", "gx", "gy", "gz")
        gyro = {"gx", "gy", "gz"} & set(names)
        _check(
            not names
            or (
                {"x", "y", "z"} <= set(names) <= set(allowed) and len(set(names)) == len(names) and len(gyro) in (0, 3)
            ),
            f"{key}.columns",
            self.columns,
            "must be empty or a comma list of x,y,z with optional t_us, temp_c and gx,gy,gz (all three), each once",
        )
        _check(1e-12 <= abs(self.scale) <= 1e12, f"{key}.scale", self.scale, "must be non-zero, 1e-12 to 1e12 in size")
        _check(
            1e-12 <= abs(self.gyro_scale) <= 1e12,
            f"{key}.gyro_scale",
            self.gyro_scale,
            "must be non-zero, 1e-12 to 1e12 in size (rad/s per count)",
        )
        _check_in(f"{key}.raw_min", self.raw_min, -(2.0**32), 2.0**32)
        _check_in(f"{key}.raw_max", self.raw_max, -(2.0**32), 2.0**32)
        _check(self.raw_min < self.raw_max, f"{key}.raw_min", self.raw_min, "must be < raw_max")
        _check_in(f"{key}.rate_hz", self.rate_hz, 1, 100_000, "Hz (0: measure)", off=True)
        _check(0.05 <= self.probe_s <= 10, f"{key}.probe_s", self.probe_s, "must be in [0.05, 10] s")
        _check_in(f"{key}.timeout_s", self.timeout_s, 0.01, 3600, "s")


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
        _check(self.mode in modes, f"{key}.mode", self.mode, f"must be one of {', '.join(modes)}")
        _check(bool(self.root), f"{key}.root", self.root, "must be a directory ('/' on a real system)")
        _check_in(f"{key}.rate_hz", self.rate_hz, 1, 100_000, "Hz (0: keep the device's)", off=True)
        _check_in(f"{key}.buffer_samples", self.buffer_samples, 2, 1_000_000)
        _check_in(f"{key}.timeout_s", self.timeout_s, 0.01, 3600, "s")


@dataclass(frozen=True)
class Adxl345Settings:
    """An ADXL345 on I2C (smbus2), FIFO in stream mode, full resolution (256 LSB/g); driver unit g."""

    bus: int = 1  # I2C bus number: /dev/i2c-N (1 on a Raspberry Pi's GPIO header)
    address: int = 0x53  # 0x53 (SDO/ALT low) or 0x1D (SDO/ALT high)
    range_g: int = 16  # measurement range: 2, 4, 8 or 16 g
    rate_hz: float = 3200.0  # output data rate 3200 / 2^k (BW_RATE); the chip's anti-alias bandwidth is rate/2

    def validate(self, key: str) -> None:
        _check(0 <= self.bus <= 255, f"{key}.bus", self.bus, "must be in 0..255 (/dev/i2c-N)")
        _check(self.address in (0x53, 0x1D), f"{key}.address", self.address, "must be 0x53 (83) or 0x1D (29)")
        _check(self.range_g in (2, 4, 8, 16), f"{key}.range_g", self.range_g, "must be 2, 4, 8 or 16")
        rates = [3200.0 / 2**k for k in range(16)]
        allowed = "must be 3200, 1600, 800, 400, 200, 100, ... (3200/2^k)"
        _check(self.rate_hz in rates, f"{key}.rate_hz", self.rate_hz, allowed)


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
        _check(0 <= self.bus <= 255, f"{key}.bus", self.bus, "must be in 0..255 (/dev/i2c-N)")
        _check(self.address in (0x68, 0x69), f"{key}.address", self.address, "must be 0x68 (104) or 0x69 (105)")
        _check(self.range_g in (2, 4, 8, 16), f"{key}.range_g", self.range_g, "must be 2, 4, 8 or 16")
        _check(
            1000.0 / 256 <= self.rate_hz <= 1000.0  # first: 1000 / 5e-324 is inf, and round(inf) raises
            and abs(1000.0 / self.rate_hz - round(1000.0 / self.rate_hz)) < 1e-9
            and 1 <= round(1000.0 / self.rate_hz) <= 256,
            f"{key}.rate_hz",
            self.rate_hz,
            "must be 1000 / n for n in 1..256 (1000, 500, 333.33.., 250, 200, ...)",
        )
        bandwidths = (260, 184, 94, 44, 21, 10, 5)
        _check(self.dlpf_hz in bandwidths, f"{key}.dlpf_hz", self.dlpf_hz, "must be one of 260, 184, 94, 44, 21, 10, 5")
        _check(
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
        _check(self.driver in DRIVERS, f"{key}.driver", self.driver, f"must be one of {', '.join(DRIVERS)}")
        _check_in(f"{key}.block_s", self.block_s, 0.001, 1, "s")
        _check_backoff(key, self.reconnect_min_s, self.reconnect_max_s)
        _check(0 <= self.gap_burst_s <= 3600, f"{key}.gap_burst_s", self.gap_burst_s, "must be in [0, 3600] s")
        _check_in(f"{key}.stuck_s", self.stuck_s, 0.01, 3600, "s", off=True)
        _check(0 <= self.rate_tolerance < 1, f"{key}.rate_tolerance", self.rate_tolerance, "must be in [0, 1) (0: off)")
        _check(
            self.rate_stop_factor == 0 or 1 + self.rate_tolerance < self.rate_stop_factor <= 100,
            f"{key}.rate_stop_factor",
            self.rate_stop_factor,
            "must be 0 (off) or in (1 + rate_tolerance, 100]",
        )
        _check(0.1 <= self.rate_window_s <= 600, f"{key}.rate_window_s", self.rate_window_s, "must be in [0.1, 600] s")
        self.sim.validate(f"{key}.sim")
        self.csv.validate(f"{key}.csv")
        self.serial.validate(f"{key}.serial")
        self.iio.validate(f"{key}.iio")
        self.adxl345.validate(f"{key}.adxl345")
        self.mpu6050.validate(f"{key}.mpu6050")


# ----------------------------------------------------------------------------- pipeline


@dataclass(frozen=True)
class CalibrationSettings:
    """docs/design.md §2: m_i = (U_i - a_i) / b_i. Defaults are the sim's true constants (volts)."""

    offset: tuple[float, float, float] = (1.502, 1.497, 1.510)  # a: zero-g output, driver unit
    gain: tuple[float, float, float] = (0.300, 0.297, 0.303)  # b: output for 1 g, driver unit
    delta_u: float = 0.03  # eq. 13 tolerance on |m|, fraction of 1 g
    # m = T @ ((U - a(T)) / (b s(T))): T is the dimensionless cross-axis matrix (identity: eq. 8);
    # a(T) = a + sum_k c_k (T - temp_ref_c)^k, s(T) = 1 + sum_k d_k (T - temp_ref_c)^k, k = 1..3.
    misalignment: Matrix3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))  # T, rows; identity: eq. 8
    temp_ref_c: float = 25.0  # temperature at which offset and gain hold, deg C
    offset_temp_coeffs: Matrix3 = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))  # rows x,y,z: c1..c3
    gain_temp_coeffs: Matrix3 = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))  # rows x,y,z: d1..d3

    def validate(self, key: str) -> None:
        _check_all_in(f"{key}.offset", self.offset, -1e9, 1e9, "driver units")
        rows = [list(r) for r in self.misalignment]
        near_identity = all(abs(v - (i == j)) <= 0.5 for i, r in enumerate(self.misalignment) for j, v in enumerate(r))
        _check(
            near_identity and _det3(self.misalignment) > 0.5,  # not a mirror (det < 0)
            f"{key}.misalignment",
            rows,
            "must be a 3x3 matrix close to the identity (each term within 0.5 of it, determinant > 0.5)",
        )
        _check(-60 <= self.temp_ref_c <= 150, f"{key}.temp_ref_c", self.temp_ref_c, "must be in [-60, 150] deg C")
        _check(
            all(1e-12 <= abs(b) <= 1e12 for b in self.gain),
            f"{key}.gain",
            list(self.gain),
            "every gain must be finite and non-zero, 1e-12 to 1e12 in size (it divides the reading, eq. 8)",
        )
        for name, limit in (("offset_temp_coeffs", 1e6), ("gain_temp_coeffs", 1.0)):
            rows_c = getattr(self, name)
            _check(
                all(abs(v) <= limit for r in rows_c for v in r),
                f"{key}.{name}",
                [list(r) for r in rows_c],
                f"every coefficient must be within +/-{limit:g}",
            )
        _check(0 < self.delta_u < 1, f"{key}.delta_u", self.delta_u, "must be in (0, 1)")
        lo_c, hi_c = CHIP_TEMP_RANGE_C
        for axis, row in zip("xyz", self.gain_temp_coeffs):
            lowest, at = _lowest_on(row, lo_c - self.temp_ref_c, hi_c - self.temp_ref_c)
            _check(
                lowest >= MIN_GAIN_SCALE,
                f"{key}.gain_temp_coeffs",
                [list(r) for r in self.gain_temp_coeffs],
                f"the relative gain s(T) divides the reading and must stay >= {MIN_GAIN_SCALE:g} from "
                f"{lo_c:g} to {hi_c:g} deg C; {axis}: {lowest:.3g} at {self.temp_ref_c + at:.1f} deg C",
            )


@dataclass(frozen=True)
class MountSettings:
    """docs/design.md §1: which vehicle direction the chip's x, y, z axes point to, plus a level trim."""

    axes: str = "FLU"  # three letters from F/B, L/R, U/D, right-handed
    trim_roll_deg: float = 0.0  # the roll the mounted chip reads when the vehicle is level (removed after the mount)
    trim_pitch_deg: float = 0.0  # the pitch the mounted chip reads when the vehicle is level

    def validate(self, key: str) -> None:
        mount_matrix(self.axes, key=f"{key}.axes")
        _check(abs(self.trim_roll_deg) <= 45, f"{key}.trim_roll_deg", self.trim_roll_deg, "must be in [-45, 45] deg")
        _check(abs(self.trim_pitch_deg) <= 45, f"{key}.trim_pitch_deg", self.trim_pitch_deg, "must be in [-45, 45] deg")


def mount_matrix(axes: str, key: str = "[mount] axes") -> tuple[tuple[int, int, int], ...]:
    """Rows of M^T: the tilt-frame direction of the chip's x, y, z. Raises ConfigError if invalid."""
    allowed = "must be three letters from F/B, L/R, U/D naming a right-handed frame, e.g. 'FLU' or 'FRD'"
    if not isinstance(axes, str) or len(axes) != 3 or any(c not in MOUNT_LETTERS for c in axes.upper()):
        raise ConfigError(f"{key} = {axes!r}: {allowed}")
    cols = [MOUNT_LETTERS[c] for c in axes.upper()]
    x, y, z = cols
    cross = (x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0])
    if any(abs(sum(a * b for a, b in zip(u, v))) for u, v in ((x, y), (y, z), (x, z))):
        raise ConfigError(f"{key} = {axes!r}: two axes point along the same line; {allowed}")
    if cross != z:
        raise ConfigError(f"{key} = {axes!r}: left-handed; {allowed}")
    return tuple(cols)


@dataclass(frozen=True)
class FilterSettings:
    """docs/design.md §6 low-pass, applied at the sensor rate on the normalised tilt-frame reading."""

    cutoff_hz: float = 5.0  # Butterworth cutoff (-3 dB); with adaptive_cutoff, the start value
    order: int = 2  # Butterworth order, 1..8
    # Tracked notches (issue 8): FFT peak tracking on the raw signal, a notch on each line found.
    notch: bool = False  # notches on the tracked vibration lines, before the low-pass
    notch_peaks: int = 4  # vibration lines tracked (the strongest in [track_min_hz, track_max_hz]), 1..8
    notch_harmonics: int = 1  # notches per line: 1 the line, 2 also its 2nd harmonic (aliased), ..., 1..4
    notch_bandwidth_ratio: float = 0.25  # notch width (-3 dB) over its centre frequency, (0, 1)
    notch_attenuation_db: float = 40.0  # notch depth at its centre, dB (ArduPilot INS_HNTCH_ATT)
    fft_length: int = 128  # FFT window, samples (power of 2, 32..1024); an analysis every half window
    track_min_hz: float = 20.0  # lines are looked for from this frequency (ArduPilot FFT_MINHZ)
    track_max_hz: float = 500.0  # ... up to this one or Nyquist (ArduPilot FFT_MAXHZ)
    track_snr_db: float = 15.0  # a line stands this far above the band's median power
    # Adaptive cutoff: VIBE level of the notched signal -> cutoff between a floor and a ceiling.
    adaptive_cutoff: bool = False  # choose the cutoff from the vibration level (calm: ceiling)
    cutoff_floor_hz: float = 5.0  # lowest cutoff (strong vibration)
    cutoff_ceiling_hz: float = 10.0  # highest cutoff (calm)
    calm_level_m_s2: float = 0.3  # vibration level (m/s^2) at and below which the cutoff is the ceiling
    # Lag compensation: the attitude predicted forward by the filter delay with the Kalman rate.
    lag_compensation: bool = True  # predict each tick forward by the filter's group delay (bench: it wins)
    lag_limit_deg: float = 5.0  # at most this much prediction (noise is not amplified beyond it)
    lag_deadband_deg_s: float = 1.0  # rates below this are noise: no prediction (soft threshold)
    lag_rate_smoothing_hz: float = 1.0  # the rate used is low-passed at this (0: the Kalman rate as is)
    lag_settle_s: float = 0.5  # predict only after this long of valid ticks (the rate settles after rejects)

    def validate(self, key: str) -> None:
        _check_in(f"{key}.cutoff_hz", self.cutoff_hz, 0.1, 50_000, "Hz")
        _check(1 <= self.order <= 8, f"{key}.order", self.order, "must be in 1..8")
        _check(1 <= self.notch_peaks <= 8, f"{key}.notch_peaks", self.notch_peaks, "must be in 1..8")
        _check(1 <= self.notch_harmonics <= 4, f"{key}.notch_harmonics", self.notch_harmonics, "must be in 1..4")
        ratio = self.notch_bandwidth_ratio
        _check_in(f"{key}.notch_bandwidth_ratio", ratio, 0.01, 0.99)
        _check_in(f"{key}.notch_attenuation_db", self.notch_attenuation_db, 0.1, 200, "dB")
        n = self.fft_length
        _check(32 <= n <= 1024 and n & (n - 1) == 0, f"{key}.fft_length", n, "must be a power of 2 in 32..1024")
        _check_in(f"{key}.track_max_hz", self.track_max_hz, 0.1, 50_000, "Hz")
        _check(
            0.1 <= self.track_min_hz < self.track_max_hz,
            f"{key}.track_min_hz",
            self.track_min_hz,
            "must be >= 0.1 Hz and below track_max_hz",
        )
        _check_in(f"{key}.track_snr_db", self.track_snr_db, 0, 200, "dB")
        _check_in(f"{key}.cutoff_ceiling_hz", self.cutoff_ceiling_hz, 0.1, 50_000, "Hz")
        _check(
            0.1 <= self.cutoff_floor_hz <= self.cutoff_ceiling_hz,
            f"{key}.cutoff_floor_hz",
            self.cutoff_floor_hz,
            "must be >= 0.1 Hz and <= cutoff_ceiling_hz",
        )
        _check_in(f"{key}.calm_level_m_s2", self.calm_level_m_s2, 0.001, 1000, "m/s^2")
        _check_in(f"{key}.lag_limit_deg", self.lag_limit_deg, 0.001, 45, "deg")
        _check_in(f"{key}.lag_deadband_deg_s", self.lag_deadband_deg_s, 0, 90, "deg/s")
        _check_in(f"{key}.lag_settle_s", self.lag_settle_s, 0, 60, "s")
        _check_in(f"{key}.lag_rate_smoothing_hz", self.lag_rate_smoothing_hz, 0.01, 1000, "Hz", off=True)

    @property
    def adaptive(self) -> bool:
        """True when any run-time adaptation is on (the tracked filter instead of the fixed low-pass)."""
        return self.notch or self.adaptive_cutoff


@dataclass(frozen=True)
class OutputSettings:
    rate_hz: float = 50.0  # output (tick) rate; must be <= the sensor rate

    def validate(self, key: str) -> None:
        _check_in(f"{key}.rate_hz", self.rate_hz, 0.1, 100_000, "Hz")


@dataclass(frozen=True)
class RatesSettings:
    """Kalman filter (constant velocity on m) for ATTITUDE rollspeed/pitchspeed."""

    process_noise: float = 2.0  # white-acceleration density of m, 1/s^2 per sqrt(Hz)
    measurement_noise: float = 0.002  # standard deviation of a filtered m component

    def validate(self, key: str) -> None:
        _check_in(f"{key}.process_noise", self.process_noise, 1e-6, 1e4, "1/s^2/sqrt(Hz)")
        _check_in(f"{key}.measurement_noise", self.measurement_noise, 1e-9, 10)


@dataclass(frozen=True)
class GyroSettings:
    """Gyro-aided tilt (docs/design.md §8): the specific force low-passed in the gyro-propagated frame."""

    use: str = "auto"  # "auto": fuse whenever the driver delivers gyro samples | "off": accel-only, the gyro ignored
    tau_s: float = 4.0  # time scale of the low-pass (mean age of the accelerometer information), s
    stages: int = 3  # first-order stages of the low-pass, each of time constant tau_s / stages, 1..8
    tau_rest_s: float = 1.0  # time scale of the low-pass while at rest, s
    rest_gyro_deg_s: float = 2.0  # rest: rate and rate spread below this, deg/s
    rest_accel_g: float = 0.05  # rest: specific-force spread below this, g
    rest_filter_tau_s: float = 0.5  # time constant of the rest test's low-passes, s
    rest_min_s: float = 1.5  # rest must last this long before the bias is learnt (and the estimate converged), s
    bias_tau_rest_s: float = 3.0  # time constant of the bias at rest (a running mean until then), s
    bias_tau_motion_s: float = 30.0  # time constant of the bias in motion, s (0: learnt at rest only)
    bias_motion_max_rate_rad_s: float = 1.0  # the bias is learnt in motion only below this rate, rad/s
    gyro_range_deg_s: float = 2000.0  # the gyro's full scale, deg/s (a sample there: gyro_saturated)
    accel_range_g: float = 16.0  # an accelerometer sample beyond this on any axis is not used, g
    settle_s: float = 12.0  # convergence: this long of accelerometer correction (no rest), or after saturation, s
    gyro_hold_s: float = 20.0  # longest stretch without a usable accelerometer sample still valid, s
    initial_bias_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)  # gyro bias at start, chip axes, rad/s
    delay_s: float = 0.0025  # the samples' age (the sensor's filter delay): the tilt is turned on this long, s

    def validate(self, key: str) -> None:
        _check(self.use in ("auto", "off"), f"{key}.use", self.use, "must be one of auto, off")
        _check(1 <= self.stages <= 8, f"{key}.stages", self.stages, "must be in 1..8")
        for name, lo, hi in (
            ("tau_s", 0.01, 1000),
            ("tau_rest_s", 0.01, 1000),
            ("rest_filter_tau_s", 0.01, 100),
            ("bias_tau_rest_s", 0.01, 1e4),
            ("gyro_hold_s", 0.01, 3600),
            ("rest_min_s", 0, 600),
            ("settle_s", 0, 3600),
            ("delay_s", 0, 0.1),
        ):
            _check_in(f"{key}.{name}", getattr(self, name), lo, hi, "s")
        _check_in(f"{key}.bias_tau_motion_s", self.bias_tau_motion_s, 0.1, 1e5, "s", off=True)
        _check_in(f"{key}.rest_gyro_deg_s", self.rest_gyro_deg_s, 0.01, 100, "deg/s")
        _check_in(f"{key}.gyro_range_deg_s", self.gyro_range_deg_s, 1, 10_000, "deg/s")
        _check_in(f"{key}.rest_accel_g", self.rest_accel_g, 0.001, 1, "g")
        _check_in(f"{key}.accel_range_g", self.accel_range_g, 1, 1000, "g")
        _check_in(f"{key}.bias_motion_max_rate_rad_s", self.bias_motion_max_rate_rad_s, 0, 100, "rad/s")
        _check(
            all(abs(b) < math.radians(self.gyro_range_deg_s) for b in self.initial_bias_rad_s),
            f"{key}.initial_bias_rad_s",
            list(self.initial_bias_rad_s),
            "must be below the gyro's full scale (gyro_range_deg_s) on every axis",
        )


@dataclass(frozen=True)
class ValiditySettings:
    """Checks beyond eq. 13 (docs/design.md §3): the motion gate (``moving``), the autopilot's word (``airborne``)."""

    motion_gate: bool = True  # a tick is valid only if the specific force's direction has been steady
    motion_window_s: float = 1.0  # ... over this long, s
    motion_max_deg: float = 4.0  # ... wandering less than this (RMS about its mean direction), degrees

    # "reject": accel-only ticks are rejected ("airborne") while the autopilot's HEARTBEAT says a flying
    # vehicle is armed or EXTENDED_SYS_STATE says in air (in flight the accelerometer reads thrust, not
    # gravity); "ignore": never. Fused (gyro) ticks are exempt.
    airborne: str = "reject"

    def validate(self, key: str) -> None:
        _check(self.airborne in ("reject", "ignore"), f"{key}.airborne", self.airborne, 'must be "reject" or "ignore"')
        _check(
            0.05 <= self.motion_window_s <= 10,
            f"{key}.motion_window_s",
            self.motion_window_s,
            "must be in [0.05, 10] s",
        )
        _check(
            0 < self.motion_max_deg <= 90, f"{key}.motion_max_deg", self.motion_max_deg, "must be in (0, 90] degrees"
        )


# ----------------------------------------------------------------------------- outputs


@dataclass(frozen=True)
class MavlinkSettings:
    connect: str = "udpout:127.0.0.1:14550"  # pymavlink connection string (udpout:, udpin:, tcp:, tcpin:, DEV,BAUD)
    system_id: int = 0  # 0: adopt the autopilot's system id from its HEARTBEAT (1 until heard)
    component_id: int = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
    heartbeat_hz: float = 1.0  # HEARTBEAT rate
    critical_after_s: float = 2.0  # system_status CRITICAL after this long without a valid sample
    reject_warn_percent: float = 20.0  # STATUSTEXT when the rejected share over the window exceeds this
    reject_window_s: float = 5.0  # window for the rejected share
    statustext_min_interval_s: float = 1.0  # at most one STATUSTEXT per this interval (rate limit)
    send_attitude: bool = True  # ATTITUDE
    send_quaternion: bool = True  # ATTITUDE_QUATERNION
    send_named_values: bool = True  # NAMED_VALUE_FLOAT TILT_PITCH / TILT_ROLL (paper's angles, deg)
    vibration_hz: float = 0.0  # VIBRATION (id 241) from tiltlink's component at this rate, Hz (0: off)
    serial_write_timeout_s: float = 0.05  # a serial link never blocks longer than this per write
    reconnect_min_s: float = 0.1  # a lost or missing serial port / tcp: peer is reopened after this, doubling
    reconnect_max_s: float = 2.0  # ... up to this wait between attempts
    persist_params: bool = False  # write accepted MAVLink parameter sets (TILT_*) back to the --config file
    accept_commands_from_any_system: bool = False  # false: PARAM_SET/COMMAND_LONG only from our system or a GCS
    # MAVLink 2 signing (tiltlink/mavlink/signing.py): 64 hex digits; never shown in repr, logs or errors.
    signing_key: str = field(default="", repr=False)  # "": no signing (unless signing_key_file)
    signing_key_file: str = ""  # file holding the 64 hex digits, mode 0600/0400 ("": none)

    def validate(self, key: str) -> None:
        from tiltlink.mavlink.signing import check_key_settings

        check_key_settings(key, self.signing_key, self.signing_key_file)
        check_connect(f"{key}.connect", self.connect)
        _check(0 <= self.system_id <= 255, f"{key}.system_id", self.system_id, "must be in 0..255 (0: adopt)")
        _check(1 <= self.component_id <= 255, f"{key}.component_id", self.component_id, "must be in 1..255")
        _check_in(f"{key}.heartbeat_hz", self.heartbeat_hz, 0.1, 10, "Hz")
        _check_in(f"{key}.vibration_hz", self.vibration_hz, 0.1, 50, "Hz", off=True)
        _check_in(f"{key}.critical_after_s", self.critical_after_s, 0.01, 3600, "s")
        _check(
            0 < self.reject_warn_percent <= 100,
            f"{key}.reject_warn_percent",
            self.reject_warn_percent,
            "must be in (0, 100]",
        )
        _check_in(f"{key}.reject_window_s", self.reject_window_s, 0.1, 3600, "s")
        _check_in(f"{key}.statustext_min_interval_s", self.statustext_min_interval_s, 0, 3600, "s")
        _check_in(f"{key}.serial_write_timeout_s", self.serial_write_timeout_s, 0.001, 10, "s")
        _check_backoff(key, self.reconnect_min_s, self.reconnect_max_s)


@dataclass(frozen=True)
class RerunSettings:
    sink: str = "file"  # "file" | "live" | "off"
    dir: str = "logs"  # folder for file recordings (tiltlink-<UTC timestamp>.rrd)
    path: str = ""  # an explicit .rrd path instead of the timestamped name
    bind: str = "127.0.0.1"  # live: the address the gRPC server binds to
    port: int = 9876  # live: gRPC port
    batch_s: float = 0.5  # samples are sent in columns covering about this long
    queue_blocks: int = 512  # bounded queue between the main loop and the logger thread
    orientation_hz: float = 10.0  # rate of the 3D orientation view
    required: bool = True  # true: no start without the log (exit 1); false: run on without it (one warning)
    rotate_mb: float = 100.0  # file: start a new tiltlink-*.rrd once the current one is this big, MB (0: never)
    rotate_min: float = 10.0  # file: ... or this old, minutes (0: never); bounds rerun's footer index in memory
    max_total_mb: float = 2000.0  # file: oldest tiltlink-*.rrd of the folder deleted beyond this total, MB (0: off)
    live_memory_mb: float = 64.0  # live: the server keeps at most this much for late viewers (oldest dropped), MB

    def validate(self, key: str) -> None:
        sinks = ("file", "live", "off")
        _check_host(f"{key}.bind", self.bind)
        _check_in(f"{key}.rotate_mb", self.rotate_mb, 0.1, 1e6, "MB", off=True)
        _check_in(f"{key}.rotate_min", self.rotate_min, 0.01, 1e5, "min", off=True)
        _check_in(f"{key}.max_total_mb", self.max_total_mb, 0.2, 1e9, "MB", off=True)
        _check(
            self.max_total_mb == 0 or self.rotate_mb == 0 or self.max_total_mb >= 2 * self.rotate_mb,
            f"{key}.max_total_mb",
            self.max_total_mb,
            f"must be 0 (keep all) or >= 2 x rotate_mb ({2 * self.rotate_mb:g} MB)",
        )
        _check(
            0.1 <= self.live_memory_mb <= 1e6, f"{key}.live_memory_mb", self.live_memory_mb, "must be in [0.1, 1e6] MB"
        )
        _check(self.sink in sinks, f"{key}.sink", self.sink, f"must be one of {', '.join(sinks)}")
        _check(1 <= self.port <= 65535, f"{key}.port", self.port, "must be in 1..65535")
        _check(0.05 <= self.batch_s <= 5, f"{key}.batch_s", self.batch_s, "must be in [0.05, 5] s")
        _check_in(f"{key}.queue_blocks", self.queue_blocks, 1, 1_000_000)
        _check(0 < self.orientation_hz <= 100, f"{key}.orientation_hz", self.orientation_hz, "must be in (0, 100] Hz")


@dataclass(frozen=True)
class CrosscheckSettings:
    """Issue 20: tiltlink's tilt against the autopilot's ATTITUDE (tiltlink/core/crosscheck.py)."""

    enabled: bool = True  # compare with the autopilot's ATTITUDE, send TILT_DIFF and warn on a disagreement
    warn_deg: float = 5.0  # STATUSTEXT WARNING once the difference has stayed above this for hold_s, deg
    hold_s: float = 2.0  # ... this long (and a recovery message once below 0.8 x warn_deg this long), s
    stale_s: float = 0.5  # ATTITUDE messages further apart than this: no comparison in between, s
    report_hz: float = 2.0  # NAMED_VALUE_FLOAT TILT_DIFF (deg) at this rate, Hz
    min_interval_s: float = 10.0  # at most one cross-check STATUSTEXT per this interval (a later one waits), s

    def validate(self, key: str) -> None:
        _check(0 < self.warn_deg <= 90, f"{key}.warn_deg", self.warn_deg, "must be in (0, 90] deg")
        _check(0 <= self.hold_s <= 600, f"{key}.hold_s", self.hold_s, "must be in [0, 600] s")
        _check(0 < self.stale_s <= 60, f"{key}.stale_s", self.stale_s, "must be in (0, 60] s")
        _check(1 <= self.report_hz <= 5, f"{key}.report_hz", self.report_hz, "must be in [1, 5] Hz")
        _check(0 <= self.min_interval_s <= 3600, f"{key}.min_interval_s", self.min_interval_s, "must be in [0, 3600] s")


@dataclass(frozen=True)
class Config:
    sensor: SensorSettings = field(default_factory=SensorSettings)
    calibration: CalibrationSettings = field(default_factory=CalibrationSettings)
    mount: MountSettings = field(default_factory=MountSettings)
    filter: FilterSettings = field(default_factory=FilterSettings)
    output: OutputSettings = field(default_factory=OutputSettings)
    rates: RatesSettings = field(default_factory=RatesSettings)
    gyro: GyroSettings = field(default_factory=GyroSettings)
    validity: ValiditySettings = field(default_factory=ValiditySettings)
    mavlink: MavlinkSettings = field(default_factory=MavlinkSettings)
    rerun: RerunSettings = field(default_factory=RerunSettings)
    crosscheck: CrosscheckSettings = field(default_factory=CrosscheckSettings)

    def validate(self) -> None:
        for f in dataclasses.fields(self):
            section = getattr(self, f.name)
            _check_strings(section, f"[{f.name}]")
            section.validate(f"[{f.name}]")

    def nominal_sample_rate_hz(self) -> float | None:
        """The sensor rate this config fixes before any sensor is opened, or None when it is measured at open.

        sim: its rate_hz; adxl345 / mpu6050: the output data rate set; serial / iio: a configured
        rate_hz (0 means measured or the device's own); csv: the file's, known only once read.
        """
        s = self.sensor
        rate = {
            "sim": s.sim.rate_hz,
            "adxl345": s.adxl345.rate_hz,
            "mpu6050": s.mpu6050.rate_hz,
            "serial": s.serial.rate_hz,
            "iio": s.iio.rate_hz,
        }.get(s.driver, 0.0)
        return rate if rate > 0 else None

    def check_sample_rate(self, sample_rate_hz: float) -> None:
        """Checks that need the sensor rate (known once the driver is open)."""
        nyquist = sample_rate_hz / 2
        _check(
            self.filter.cutoff_hz < nyquist,
            "[filter].cutoff_hz",
            self.filter.cutoff_hz,
            f"must be below the Nyquist frequency of the {sample_rate_hz:g} Hz sensor ({nyquist:g} Hz)",
        )
        f = self.filter
        for name, value, used in (
            ("cutoff_ceiling_hz", f.cutoff_ceiling_hz, f.adaptive_cutoff),
            ("track_min_hz", f.track_min_hz, f.notch),
        ):
            _check(
                not used or value < nyquist,
                f"[filter].{name}",
                value,
                f"must be below the Nyquist frequency of the {sample_rate_hz:g} Hz sensor ({nyquist:g} Hz)",
            )
        _check(
            self.output.rate_hz <= sample_rate_hz,
            "[output].rate_hz",
            self.output.rate_hz,
            f"must be <= the sensor rate ({sample_rate_hz:g} Hz)",
        )


def _check_strings(settings: Any, key: str) -> None:
    """_check_text on every string of a settings dataclass and its sub-tables."""
    for f in dataclasses.fields(settings):
        value = getattr(settings, f.name)
        if dataclasses.is_dataclass(value):
            _check_strings(value, f"{key}.{f.name}")
        elif isinstance(value, str):
            _check_text(f"{key}.{f.name}", value)


# ----------------------------------------------------------------------------- loading


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        return f"a list of {len(args)} numbers"
    return {int: "an integer", float: "a number", bool: "true or false", str: "a string"}.get(tp, str(tp))


def _coerce(tp: Any, value: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list) or len(value) != len(args):
            raise ConfigError(f"{key} = {_shown(value)}: must be {_type_name(tp)}")
        return tuple(_coerce(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} = {_shown(value)}: must be true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key} = {_shown(value)}: must be an integer")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key} = {_shown(value)}: must be a number")
        try:
            number = float(value)
        except OverflowError:  # an integer beyond the float range (TOML integers are unbounded here)
            raise ConfigError(f"{key} = {_shown(value)}: must be a finite number") from None
        if not math.isfinite(number):
            raise ConfigError(f"{key} = {_shown(value)}: must be finite")
        return number
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} = {_shown(value)}: must be a string")
        _check_text(key, value)
        return value
    raise TypeError(f"unsupported settings type {tp!r} for {key}")  # a programming error, not a user's


@functools.cache
def _type_hints(cls: type) -> dict[str, Any]:
    """typing.get_type_hints of a settings class, evaluated once (it was most of a load's 5 ms)."""
    return typing.get_type_hints(cls)


def _build(cls: type, table: dict[str, Any], where: str) -> Any:
    hints = _type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    kwargs: dict[str, Any] = {}
    for key, value in table.items():
        full = f"{where}.{key}" if where else key
        if key not in names:
            close = difflib.get_close_matches(key, names, n=1)
            hint = f"; did you mean '{close[0]}'?" if close else f"; known keys: {', '.join(names)}"
            raise ConfigError(f"unknown key {_shown(full)}{hint}")
        tp = hints[key]
        if dataclasses.is_dataclass(tp):
            if not isinstance(value, dict):
                raise ConfigError(f"{full} must be a table ([{full.strip('[]')}])")
            kwargs[key] = _build(tp, value, full)
        elif key == "signing_key" and not isinstance(value, str):  # a secret: its value is never echoed
            raise ConfigError(f"{full}: must be a string of 64 hexadecimal digits, in quotes")
        else:
            kwargs[key] = _coerce(tp, value, full)
    return cls(**kwargs)


def _depth(value: Any, limit: int) -> int:
    """Nesting depth of tables and lists (a scalar: 0), counted up to ``limit + 1`` and no further."""
    if limit < 0 or not isinstance(value, (dict, list)):
        return 0
    items = value.values() if isinstance(value, dict) else value
    return 1 + max((_depth(v, limit - 1) for v in items), default=0)


def config_from_dict(data: dict[str, Any]) -> Config:
    """Builds and validates a Config from parsed TOML. Raises ConfigError."""
    if _depth(data, MAX_NESTING) > MAX_NESTING:
        raise ConfigError(f"tables and lists nest deeper than {MAX_NESTING} levels (no setting needs more than 4)")
    hints = _type_hints(Config)
    kwargs: dict[str, Any] = {}
    for section, table in data.items():
        if section not in hints:
            section = section if section.isprintable() and len(section) <= 40 else _shown(section)
            close = difflib.get_close_matches(section, list(hints), n=1)
            hint = f"; did you mean [{close[0]}]?" if close else f"; known sections: {', '.join(hints)}"
            raise ConfigError(f"unknown section [{section}]{hint}")
        if not isinstance(table, dict):
            raise ConfigError(f"{section} must be a table ([{section}]), not a value")
        kwargs[section] = _build(hints[section], table, f"[{section}]")
    config = Config(**kwargs)
    config.validate()
    return config


def load_config(path: str | Path | None) -> Config:
    """Reads a TOML file (or returns the defaults for None). Errors name the file."""
    if path is None:
        config = Config()
        config.validate()
        return config
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    except RecursionError:  # tomllib parses nested arrays and inline tables recursively (~500 deep)
        raise ConfigError(
            f"{path}: tables and lists nest deeper than {MAX_NESTING} levels (no setting needs more than 4)"
        ) from None
    try:
        return config_from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def updated_toml(text: str, changes: Mapping[tuple[str, str], Any]) -> str:
    """TOML text with each (section, key) set to its value, comments and layout kept (tomlkit).

    Missing sections and keys are added. Raises ValueError when the text is not TOML.
    """
    import tomlkit  # only the commands that write a config file need it

    try:
        doc = tomlkit.parse(text)
    except tomlkit.exceptions.TOMLKitError as exc:
        raise ValueError(str(exc)) from exc
    for (section, key), value in changes.items():
        table = doc.get(section)
        if table is None:
            table = tomlkit.table()
            doc[section] = table
        table[key] = value
    return tomlkit.dumps(doc)


def write_text_atomically(path: Path, text: str) -> None:
    """Writes beside path, then renames over it: a crash never leaves half a file. Raises OSError."""
    partial = path.with_name(path.name + ".partial")
    try:
        partial.write_text(text, encoding="utf-8")
        os.replace(partial, path)
    finally:
        if partial.exists():
            partial.unlink()


def replace(config: Config, **sections: dict[str, Any]) -> Config:
    """A copy of config with some settings changed, e.g. replace(c, mavlink={"connect": "..."})."""
    changes: dict[str, Any] = {}
    for name, values in sections.items():
        current = getattr(config, name)
        changes[name] = dataclasses.replace(current, **values)
    new = dataclasses.replace(config, **changes)
    new.validate()
    return new


__all__ = [
    "DRIVERS",
    "Adxl345Settings",
    "CalibrationSettings",
    "Config",
    "CrosscheckSettings",
    "CsvSettings",
    "IioSettings",
    "Mpu6050Settings",
    "SerialSettings",
    "FilterSettings",
    "GyroSettings",
    "MavlinkSettings",
    "MountSettings",
    "OutputSettings",
    "RatesSettings",
    "RerunSettings",
    "SensorSettings",
    "SimSettings",
    "ValiditySettings",
    "config_from_dict",
    "load_config",
    "mount_matrix",
    "replace",
]
