"""The pipeline's sections: [calibration], [mount], [filter], [output], [rates], [gyro], [validity]."""

from __future__ import annotations

import math
from dataclasses import dataclass

from tiltlink.config.checks import check, check_all_in, check_in
from tiltlink.errors import ConfigError

MOUNT_LETTERS = {"F": (1, 0, 0), "B": (-1, 0, 0), "L": (0, 1, 0), "R": (0, -1, 0), "U": (0, 0, 1), "D": (0, 0, -1)}


Matrix3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]


def _det3(m: Matrix3) -> float:
    (a, b, c), (d, e, f), (g, h, i) = m
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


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
        check_all_in(f"{key}.offset", self.offset, -1e9, 1e9, "driver units")
        rows = [list(r) for r in self.misalignment]
        near_identity = all(abs(v - (i == j)) <= 0.5 for i, r in enumerate(self.misalignment) for j, v in enumerate(r))
        check(
            near_identity and _det3(self.misalignment) > 0.5,  # not a mirror (det < 0)
            f"{key}.misalignment",
            rows,
            "must be a 3x3 matrix close to the identity (each term within 0.5 of it, determinant > 0.5)",
        )
        check(-60 <= self.temp_ref_c <= 150, f"{key}.temp_ref_c", self.temp_ref_c, "must be in [-60, 150] deg C")
        check(
            all(1e-12 <= abs(b) <= 1e12 for b in self.gain),
            f"{key}.gain",
            list(self.gain),
            "every gain must be finite and non-zero, 1e-12 to 1e12 in size (it divides the reading, eq. 8)",
        )
        for name, limit in (("offset_temp_coeffs", 1e6), ("gain_temp_coeffs", 1.0)):
            rows_c = getattr(self, name)
            check(
                all(abs(v) <= limit for r in rows_c for v in r),
                f"{key}.{name}",
                [list(r) for r in rows_c],
                f"every coefficient must be within +/-{limit:g}",
            )
        check(0 < self.delta_u < 1, f"{key}.delta_u", self.delta_u, "must be in (0, 1)")
        lo_c, hi_c = CHIP_TEMP_RANGE_C
        for axis, row in zip("xyz", self.gain_temp_coeffs):
            lowest, at = _lowest_on(row, lo_c - self.temp_ref_c, hi_c - self.temp_ref_c)
            check(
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
        check(abs(self.trim_roll_deg) <= 45, f"{key}.trim_roll_deg", self.trim_roll_deg, "must be in [-45, 45] deg")
        check(abs(self.trim_pitch_deg) <= 45, f"{key}.trim_pitch_deg", self.trim_pitch_deg, "must be in [-45, 45] deg")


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
        check_in(f"{key}.cutoff_hz", self.cutoff_hz, 0.1, 50_000, "Hz")
        check(1 <= self.order <= 8, f"{key}.order", self.order, "must be in 1..8")
        check(1 <= self.notch_peaks <= 8, f"{key}.notch_peaks", self.notch_peaks, "must be in 1..8")
        check(1 <= self.notch_harmonics <= 4, f"{key}.notch_harmonics", self.notch_harmonics, "must be in 1..4")
        ratio = self.notch_bandwidth_ratio
        check_in(f"{key}.notch_bandwidth_ratio", ratio, 0.01, 0.99)
        check_in(f"{key}.notch_attenuation_db", self.notch_attenuation_db, 0.1, 200, "dB")
        n = self.fft_length
        check(32 <= n <= 1024 and n & (n - 1) == 0, f"{key}.fft_length", n, "must be a power of 2 in 32..1024")
        check_in(f"{key}.track_max_hz", self.track_max_hz, 0.1, 50_000, "Hz")
        check(
            0.1 <= self.track_min_hz < self.track_max_hz,
            f"{key}.track_min_hz",
            self.track_min_hz,
            "must be >= 0.1 Hz and below track_max_hz",
        )
        check_in(f"{key}.track_snr_db", self.track_snr_db, 0, 200, "dB")
        check_in(f"{key}.cutoff_ceiling_hz", self.cutoff_ceiling_hz, 0.1, 50_000, "Hz")
        check(
            0.1 <= self.cutoff_floor_hz <= self.cutoff_ceiling_hz,
            f"{key}.cutoff_floor_hz",
            self.cutoff_floor_hz,
            "must be >= 0.1 Hz and <= cutoff_ceiling_hz",
        )
        check_in(f"{key}.calm_level_m_s2", self.calm_level_m_s2, 0.001, 1000, "m/s^2")
        check_in(f"{key}.lag_limit_deg", self.lag_limit_deg, 0.001, 45, "deg")
        check_in(f"{key}.lag_deadband_deg_s", self.lag_deadband_deg_s, 0, 90, "deg/s")
        check_in(f"{key}.lag_settle_s", self.lag_settle_s, 0, 60, "s")
        check_in(f"{key}.lag_rate_smoothing_hz", self.lag_rate_smoothing_hz, 0.01, 1000, "Hz", off=True)

    @property
    def adaptive(self) -> bool:
        """True when any run-time adaptation is on (the tracked filter instead of the fixed low-pass)."""
        return self.notch or self.adaptive_cutoff


@dataclass(frozen=True)
class OutputSettings:
    rate_hz: float = 50.0  # output (tick) rate; must be <= the sensor rate

    def validate(self, key: str) -> None:
        check_in(f"{key}.rate_hz", self.rate_hz, 0.1, 100_000, "Hz")


@dataclass(frozen=True)
class RatesSettings:
    """Kalman filter (constant velocity on m) for ATTITUDE rollspeed/pitchspeed."""

    process_noise: float = 2.0  # white-acceleration density of m, 1/s^2 per sqrt(Hz)
    measurement_noise: float = 0.002  # standard deviation of a filtered m component

    def validate(self, key: str) -> None:
        check_in(f"{key}.process_noise", self.process_noise, 1e-6, 1e4, "1/s^2/sqrt(Hz)")
        check_in(f"{key}.measurement_noise", self.measurement_noise, 1e-9, 10)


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
        check(self.use in ("auto", "off"), f"{key}.use", self.use, "must be one of auto, off")
        check(1 <= self.stages <= 8, f"{key}.stages", self.stages, "must be in 1..8")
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
            check_in(f"{key}.{name}", getattr(self, name), lo, hi, "s")
        check_in(f"{key}.bias_tau_motion_s", self.bias_tau_motion_s, 0.1, 1e5, "s", off=True)
        check_in(f"{key}.rest_gyro_deg_s", self.rest_gyro_deg_s, 0.01, 100, "deg/s")
        check_in(f"{key}.gyro_range_deg_s", self.gyro_range_deg_s, 1, 10_000, "deg/s")
        check_in(f"{key}.rest_accel_g", self.rest_accel_g, 0.001, 1, "g")
        check_in(f"{key}.accel_range_g", self.accel_range_g, 1, 1000, "g")
        check_in(f"{key}.bias_motion_max_rate_rad_s", self.bias_motion_max_rate_rad_s, 0, 100, "rad/s")
        check(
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
        check(self.airborne in ("reject", "ignore"), f"{key}.airborne", self.airborne, 'must be "reject" or "ignore"')
        check(
            0.05 <= self.motion_window_s <= 10,
            f"{key}.motion_window_s",
            self.motion_window_s,
            "must be in [0.05, 10] s",
        )
        check(0 < self.motion_max_deg <= 90, f"{key}.motion_max_deg", self.motion_max_deg, "must be in (0, 90] degrees")


__all__ = [
    "CHIP_TEMP_RANGE_C",
    "MIN_GAIN_SCALE",
    "MOUNT_LETTERS",
    "CalibrationSettings",
    "FilterSettings",
    "GyroSettings",
    "Matrix3",
    "MountSettings",
    "OutputSettings",
    "RatesSettings",
    "ValiditySettings",
    "mount_matrix",
]
