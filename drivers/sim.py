"""The simulated sensor: the embedded default and the test reference.

A vehicle moving through a seeded profile of holds and slow rotations that covers the whole
sphere (upside-down included), carrying an analog accelerometer like the paper's ADXL330 read
through an ADC:

    specific force (gravity + external acceleration + motor vibration, body frame FLU)
      -> the part's output RC filter (first order, ``bandwidth_hz``), applied to each vibration line
      -> saturation at +/- ``range_g`` -> sensor frame (mount) -> U = a + b f + noise (volts)
      -> ADC quantisation

Motor vibration is ``motors`` lines drawn in [vibration_min_hz, vibration_max_hz], each with
2nd and 3rd harmonics and a slow +/-2 % wander, scaled to ``vibration_rms_g`` at the mount. The
lines are drawn so that no harmonic aliases below 20 Hz at the sample rate: a line aliased onto
DC is a bias no downstream filter can remove, a choice of sample rate, not of the estimator.

External-acceleration episodes (climbs, descents, bumps) are mainly vertical in the world, the
kind eq. 13 catches: an acceleration perpendicular to gravity changes |m| only to second order.

Other profiles (``profile``) make the motion that eq. 13 cannot catch, each from its kinematics;
the specific force is always f = R^T (a - g) for the sensor's orientation R (body to world, z up)
and its acceleration a:

    handheld   swings (minimum-jerk) about a pivot at lever_arm_m: a = alpha x r + omega x (omega x r)
    translate  the tour's rotations plus horizontal back-and-forth strokes (minimum-jerk)
    turn       a level vehicle at constant speed through turns: a = omega x v, steady in the body
    flight     a multirotor along a minimum-snap path: its thrust axis is along a - g + k v (rotor
               drag k in the rotor plane), so f is along body z plus the drag, whatever the tilt

With ``gyro``, each sample also carries the angular rate on the chip's axes, through an MPU-6050-like
model: scale error, bias, bias random walk, white noise, saturation at the full scale.

Everything is a deterministic function of the seed and the sample index, so the same settings
give the same samples however the stream is split into reads. The truth is exposed
(``truth_gravity_tilt`` and friends) for tests and benchmarks to score against.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation
from tiltlink.drivers.base import Driver

from tiltlink.config import SimSettings, mount_matrix
from tiltlink.core.tilt import mav_roll_pitch_rad, seed_angles_deg
from tiltlink.samples import SampleBlock

log = logging.getLogger(__name__)

_HARMONICS = ((1, 1.0), (2, 0.4), (3, 0.2))  # (multiple, relative amplitude) of each motor line
_WANDER = 0.02  # relative frequency wander of the motor lines
_SWEEP_SPREAD = 0.04  # swept lines: each motor's fixed relative offset from the common frequency, at most
_MIN_ALIAS_HZ = 20.0
_EXT_RAMP_S = 0.15  # raised-cosine onset/offset of an external-acceleration episode
_EXT_HORIZONTAL = 0.25  # horizontal part of an episode, relative to its vertical part
_MAX_READ_S = 1.0  # a paced read never returns more than this (catch-up after a stall)
_READAHEAD_S = 1.0  # short reads are served from samples generated this far ahead in one call
_READAHEAD_MAX = 16384  # ... but at most this many samples (a generation call must fit in a read's wait)
_HOLD_FOREVER_S = 1e12  # end of the hold that move_to() appends
_G0_M_S2 = 9.80665  # standard gravity: the sim's 1 g
_TURN_EASE_S = 1.0  # profile "turn": the yaw rate eases in and out over this long (raised cosine)
_FLIGHT_YAW_RAD = np.pi / 2  # profile "flight": a move turns the heading by up to this, either way
_RATE_STEP_S = 1e-4  # profile "flight": half-step of the central difference that gives the body rate

# Normalised motion shapes on tau in [0, 1], s(0) = 0 and s(1) = 1 (each with s' and s'').
_LINEAR, _MIN_JERK, _MIN_SNAP, _EASE_IN, _EASE_OUT = range(5)
_MIN_JERK_PEAK_RATE = 1.875  # max s' of 10 t^3 - 15 t^4 + 6 t^5
_MIN_JERK_PEAK_ACCEL = 10.0 / np.sqrt(3.0)  # max |s''|
_MIN_SNAP_PEAK_ACCEL = 84.0 / (5.0 * np.sqrt(5.0))  # max |s''| of 35 t^4 - 84 t^5 + 70 t^6 - 20 t^7

# Canonical orientations visited first (roll, pitch, yaw in degrees, intrinsic ZYX), so that a
# short run already covers level, both vertical attitudes and upside-down; then random ones.
_FIRST_TARGETS = [
    (0, 0, 0),
    (0, 30, 0),
    (25, 0, 0),
    (0, -60, 20),
    (-90, 0, 0),
    (180, 0, 0),
    (0, 90, 0),
    (120, 40, 60),
    (90, 0, 0),
    (0, -90, 0),
]


@dataclass(frozen=True)
class _Segment:
    t0: float
    t1: float
    start: Rotation  # body -> world at t0
    rotvec: np.ndarray  # world-frame rotation applied over [t0, t1]
    shape: int = _LINEAR  # how the angle goes from 0 to |rotvec| (a fixed world axis throughout)


@dataclass(frozen=True)
class _Move:
    """A translation over [t0, t1] (profiles "translate", "flight"), shaped; a zero delta is a pause."""

    t0: float
    t1: float
    start_m: np.ndarray  # world position at t0, m
    delta_m: np.ndarray  # world displacement over the move, m
    shape: int = _MIN_JERK
    yaw0_rad: float = 0.0  # "flight": heading at t0
    delta_yaw_rad: float = 0.0  # "flight": heading change over the move (the same shape)


def _shape(code: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """s(tau), s'(tau), s''(tau) of each sample's shape code; tau in [0, 1]."""
    s, ds, dds = tau.copy(), np.ones_like(tau), np.zeros_like(tau)
    for kind in np.unique(code):
        at = code == kind
        x = tau[at]
        if kind == _MIN_JERK:  # 10 x^3 - 15 x^4 + 6 x^5: rest to rest, acceleration continuous
            s[at] = x**3 * (10.0 - 15.0 * x + 6.0 * x * x)
            ds[at] = 30.0 * x * x * (1.0 - x) ** 2
            dds[at] = 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x)
        elif kind == _MIN_SNAP:  # 35 x^4 - 84 x^5 + 70 x^6 - 20 x^7: jerk continuous too
            s[at] = x**4 * (35.0 - 84.0 * x + 70.0 * x * x - 20.0 * x**3)
            ds[at] = 140.0 * x**3 * (1.0 - x) ** 3
            dds[at] = 420.0 * x * x * (1.0 - x) ** 2 * (1.0 - 2.0 * x)
        elif kind == _EASE_IN:  # rate (1 - cos pi x): from rest to twice the mean rate
            s[at] = x - np.sin(np.pi * x) / np.pi
            ds[at] = 1.0 - np.cos(np.pi * x)
            dds[at] = np.pi * np.sin(np.pi * x)
        elif kind == _EASE_OUT:  # rate (1 + cos pi x): from twice the mean rate to rest
            s[at] = x + np.sin(np.pi * x) / np.pi
            ds[at] = 1.0 + np.cos(np.pi * x)
            dds[at] = -np.pi * np.sin(np.pi * x)
    return s, ds, dds


class SimSensor(Driver):
    name = "sim"
    unit = "V"

    def __init__(
        self,
        settings: SimSettings,
        *,
        mount_axes: str = "FLU",
        realtime: bool = True,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.settings = settings
        self.sample_rate_hz = float(settings.rate_hz)
        self.realtime = realtime
        self._clock_ns = clock_ns
        self._sleep = sleep
        # m_sensor = M^T m_tilt, with M's columns the chip axes in the tilt frame.
        self._tilt_to_sensor = np.asarray(mount_matrix(mount_axes), dtype=np.float64)
        root = np.random.default_rng(settings.seed)
        self._profile_rng, self._ext_rng, vib_rng, self._noise_rng = root.spawn(4)
        self._gyro_rng = root.spawn(1)[0]  # spawned after the others: their streams are as before
        self._moves: list[_Move] = []  # profiles "translate" and "flight": the position track
        self._move_cache: tuple | None = None
        self._posed = False  # move_to() took over: the profile's own acceleration stops
        self._segments: list[_Segment] = []
        self._episodes: list[tuple[float, float, np.ndarray]] = []  # (t0, t1, peak world accel, g)
        self._targets_used = 0
        self._lines = self._draw_lines(vib_rng)
        self._line_terms: list[list[tuple[int, float, float]]] | None = None  # per line: (multiple, gain, phase)
        self._segment_cache: tuple | None = None  # (key, segment list, arrays) for _body_to_world
        self._noise_sigma_v = self._noise_sigma_g() * np.abs(np.asarray(settings.gain))
        self._offset = np.asarray(settings.offset, dtype=np.float64)
        self._gain = np.asarray(settings.gain, dtype=np.float64)
        rail_a = self._quantise(self._offset - self._gain * settings.range_g)
        rail_b = self._quantise(self._offset + self._gain * settings.range_g)
        self._rail_low, self._rail_high = np.minimum(rail_a, rail_b), np.maximum(rail_a, rail_b)
        self._start_ns: int | None = None
        self._next_index = 0
        self._ahead: SampleBlock | None = None  # read-ahead: samples _ahead_first .. generated in one call
        self._ahead_first = 0
        self._ahead_rng_state: dict | None = None  # the noise generator before the read-ahead was drawn
        # Calibration-relevant imperfections (all off by default, so the default output is unchanged).
        (xy, xz, yz) = settings.misalignment
        undo = np.array([[1.0, xy, xz], [xy, 1.0, yz], [xz, yz, 1.0]])
        self._coupling = np.linalg.inv(undo) if any(settings.misalignment) else None
        self._temperature_on = settings.report_temp or any(
            any(v) for v in (settings.offset_temp_g, settings.offset_temp2_g, settings.gain_temp)
        )
        # The gyro: white noise sampled at rate_hz, the bias walk's step per sample (rad/s).
        self._gyro_sigma_rad_s = np.radians(settings.gyro_noise_density_deg_s) * np.sqrt(self.sample_rate_hz / 2)
        self._gyro_walk_step_rad_s = np.radians(settings.gyro_bias_walk_deg_s) / np.sqrt(self.sample_rate_hz)
        self._gyro_walk = np.zeros(3)  # the bias walk at the last sample generated, rad/s
        self._ahead_gyro_state: tuple[dict, np.ndarray] | None = None

    # ------------------------------------------------------------------ Driver

    def open(self) -> None:
        self._drop_readahead()
        self._start_ns = self._clock_ns()
        self._next_index = 0

    def close(self) -> None:
        self._drop_readahead()
        self._start_ns = None

    def describe(self) -> str:
        return f"sim (seed {self.settings.seed}) {self.sample_rate_hz:g} Hz"

    def read(self, duration_s: float) -> SampleBlock:
        if self._start_ns is None:
            raise RuntimeError("SimSensor.read() before open()")
        rate = self.sample_rate_hz
        want = max(1, int(round(duration_s * rate)))
        if self.realtime:
            due_at_ns = self._start_ns + self._time_ns_of(self._next_index + want - 1)
            if due_at_ns > self._clock_ns():
                # The samples are not due yet: generate them now, in the time there is to wait anyway,
                # so that the read returns as soon as they are due.
                self._ensure_ahead(want)
                wait_s = (due_at_ns - self._clock_ns()) / 1e9
                if wait_s > 0:
                    self._sleep(wait_s)
            available = (self._clock_ns() - self._start_ns) * rate / 1e9
            count = int(available) + 1 - self._next_index
            count = max(1, min(count, int(_MAX_READ_S * rate)))
        else:
            count = want
        block = self._take(count)
        self._next_index += count
        return block

    def _ensure_ahead(self, count: int) -> None:
        """Samples next_index .. +count are in the read-ahead (generated _READAHEAD_S at a time, or count)."""
        ahead = self._ahead
        if ahead is not None and self._next_index + count <= self._ahead_first + len(ahead.t_mono_ns):
            return
        self._drop_readahead()
        self._ahead_rng_state = self._noise_rng.bit_generator.state
        self._ahead_gyro_state = (self._gyro_rng.bit_generator.state, self._gyro_walk.copy())
        chunk = max(count, min(int(_READAHEAD_S * self.sample_rate_hz), _READAHEAD_MAX))
        self._ahead = self.samples(self._next_index, chunk)
        self._ahead_first = self._next_index

    def _take(self, count: int) -> SampleBlock:
        """Samples next_index .. +count from the read-ahead, generated _READAHEAD_S at a time.

        Generating costs mostly per call (~400 us for 20 samples, ~1.5 us per sample beyond), so
        short reads share one generation call. The samples are the same as generating each read
        on its own (split invariance); the noise stream is rewound if the read-ahead is dropped.
        """
        ahead = self._ahead
        if ahead is None or self._next_index + count > self._ahead_first + len(ahead.t_mono_ns):
            if count >= min(int(_READAHEAD_S * self.sample_rate_hz), _READAHEAD_MAX):  # a large read: no read-ahead
                self._drop_readahead()
                return self.samples(self._next_index, count)
            self._ensure_ahead(count)
            ahead = self._ahead
            assert ahead is not None
        i = self._next_index - self._ahead_first
        return _rows(ahead, i, i + count)

    def _drop_readahead(self) -> None:
        """Forgets the samples generated ahead; the noise stream goes back to where the reads are."""
        if self._ahead is None:
            return
        used = self._next_index - self._ahead_first
        if self.settings.noise_density_ug > 0:
            self._noise_rng.bit_generator.state = self._ahead_rng_state
            if used > 0:
                self._noise_rng.standard_normal((used, 3))
        if self.settings.gyro and self._ahead_gyro_state is not None:
            self._gyro_rng.bit_generator.state, walk = self._ahead_gyro_state
            self._gyro_walk = walk.copy()
            if used > 0:
                self._gyro_draws(used)
        self._ahead = None

    # ------------------------------------------------------------------ generation

    def samples(self, first_index: int, count: int) -> SampleBlock:
        """Samples first_index .. first_index+count-1. Call in order: the noise stream is sequential."""
        s = self.settings
        k = np.arange(first_index, first_index + count, dtype=np.int64)
        t_s = k / self.sample_rate_hz
        force_tilt = self.specific_force_tilt(t_s) + self._vibration_tilt(t_s)
        force_tilt = np.clip(force_tilt, -s.range_g, s.range_g)
        force_sensor = force_tilt @ self._tilt_to_sensor.T
        if self._coupling is not None:  # the chip's cross-axis coupling: f_chip = T^-1 f
            force_sensor = force_sensor @ self._coupling.T
        temp_c = None
        if self._temperature_on:
            temp_c = self.temperature_c(t_s)
            dt = (temp_c - s.temp_ref_c)[:, None]
            drift_g = np.asarray(s.offset_temp_g) * dt + np.asarray(s.offset_temp2_g) * dt**2
            force_sensor = force_sensor * (1.0 + np.asarray(s.gain_temp) * dt) + drift_g
        u = self._offset + self._gain * force_sensor
        if s.noise_density_ug > 0:
            u = u + self._noise_rng.standard_normal((count, 3)) * self._noise_sigma_v
        u = np.clip(self._quantise(u), self._rail_low, self._rail_high)
        t_ns = (self._start_ns or 0) + self._time_ns(k)
        return SampleBlock(
            t_mono_ns=t_ns,
            accel_raw=u,
            temp_c=temp_c if s.report_temp else None,
            range_low=self._rail_low,
            range_high=self._rail_high,
            gyro_rad_s=self._gyro_output(t_s) if s.gyro else None,
        )

    def _gyro_output(self, t_s: np.ndarray) -> np.ndarray:
        """The gyro's reading, rad/s, chip axes: clip((1 + scale_error) w + bias + walk + noise, +/- range)."""
        s = self.settings
        rate_sensor = self.truth_rate_tilt(t_s) @ self._tilt_to_sensor.T
        noise, walk = self._gyro_draws(len(t_s))
        out = rate_sensor * (1.0 + np.asarray(s.gyro_scale_error)) + np.radians(s.gyro_bias_deg_s) + walk + noise
        full_scale = np.radians(s.gyro_range_deg_s)
        return np.clip(out, -full_scale, full_scale)

    def _gyro_draws(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        """The next count samples' white noise and bias walk (rad/s, (count, 3) each); advances the stream."""
        draws = self._gyro_rng.standard_normal((count, 6))
        steps = draws[:, 3:] * self._gyro_walk_step_rad_s
        walk = np.cumsum(np.vstack([self._gyro_walk, steps]), axis=0)[1:]  # sequential sums: any split, same bits
        if count:
            self._gyro_walk = walk[-1].copy()
        return draws[:, :3] * self._gyro_sigma_rad_s, walk

    def temperature_c(self, t_s: np.ndarray) -> np.ndarray:
        """The chip temperature: a linear ramp from temp_start_c to temp_end_c over temp_ramp_s, then a hold."""
        s = self.settings
        frac = np.clip(np.asarray(t_s, dtype=np.float64) / s.temp_ramp_s, 0.0, 1.0)
        return s.temp_start_c + (s.temp_end_c - s.temp_start_c) * frac

    def move_to(self, roll_deg: float, pitch_deg: float, yaw_deg: float = 0.0, *, rate_deg_s: float = 90.0) -> float:
        """Replaces the motion profile from the next sample on: turn to (roll, pitch, yaw) and hold there.

        What a person does when told to set up a calibration pose: the sim stands in for them
        (``tiltlink calibrate --live`` on the sim driver). Angles in the sense of docs/design.md §5 (roll
        about x, then pitch, nose up positive), turned at ``rate_deg_s`` about a fixed axis.
        Returns the sim time (s) at which the pose is reached.
        """
        self._drop_readahead()  # generated with the old profile
        t_now = self._next_index / self.sample_rate_hz
        rot_now, _ = self._body_to_world(np.array([t_now]))
        current = rot_now[0]
        kept = [seg for seg in self._segments if seg.t0 < t_now]
        if kept and kept[-1].shape == _LINEAR:  # a shaped segment is left whole: the next one starts at t_now
            last = kept[-1]
            frac = min(1.0, (t_now - last.t0) / max(last.t1 - last.t0, 1e-12))
            kept[-1] = _Segment(last.t0, t_now, last.start, last.rotvec * frac)
        target = Rotation.from_euler("ZYX", [yaw_deg, -pitch_deg, roll_deg], degrees=True)
        delta = (target * current.inv()).as_rotvec()
        angle = float(np.linalg.norm(delta))
        t_reached = t_now
        if angle > 1e-9:
            t_reached = t_now + angle / np.radians(rate_deg_s)
            kept.append(_Segment(t_now, t_reached, current, delta))
        kept.append(_Segment(t_reached, _HOLD_FOREVER_S, target, np.zeros(3)))
        self._segments = kept
        self._posed = True
        return t_reached

    def _time_ns(self, k: np.ndarray | int) -> np.ndarray | int:
        return np.round(np.asarray(k, dtype=np.float64) * (1e9 / self.sample_rate_hz)).astype(np.int64)

    def _time_ns_of(self, k: int) -> int:
        """``_time_ns`` of one sample index in Python numbers (the same double product, rounded half to even)."""
        return round(float(k) * (1e9 / self.sample_rate_hz))

    def _quantise(self, u: np.ndarray) -> np.ndarray:
        s = self.settings
        if s.adc_bits == 0:
            return np.asarray(u, dtype=np.float64)
        lsb = s.adc_ref_v / (1 << s.adc_bits)
        return np.clip(np.round(np.asarray(u) / lsb), 0, (1 << s.adc_bits) - 1) * lsb

    def _noise_sigma_g(self) -> float:
        s = self.settings
        # White noise limited by the output RC filter (noise bandwidth pi/2 * f_3dB) or by Nyquist.
        bandwidth = min(self.sample_rate_hz / 2, np.pi / 2 * s.bandwidth_hz)
        return s.noise_density_ug * 1e-6 * np.sqrt(bandwidth)

    # ------------------------------------------------------------------ motion truth

    def _ensure_profile(self, t_max: float) -> None:
        s = self.settings
        rng = self._profile_rng
        if s.profile == "rotate":
            self._ensure_rotation(t_max)
            return
        if s.profile == "turn":
            self._ensure_turns(t_max)
            return
        handheld = s.profile == "handheld"
        while not self._segments or self._segments[-1].t1 <= t_max:
            if self._segments:
                last = self._segments[-1]
                t0, current = last.t1, Rotation.from_rotvec(last.rotvec) * last.start
            else:
                t0, current = 0.0, Rotation.identity()
            hold = rng.uniform(*(s.handheld_hold_s if handheld else s.hold_s))
            self._segments.append(_Segment(t0, t0 + hold, current, np.zeros(3)))
            if self._targets_used < len(_FIRST_TARGETS):
                roll, pitch, yaw = _FIRST_TARGETS[self._targets_used]
                target = Rotation.from_euler("ZYX", [yaw, -pitch, roll], degrees=True)
            else:
                target = Rotation.from_quat(_random_unit_quaternion(rng))
            self._targets_used += 1
            delta = (target * current.inv()).as_rotvec()
            angle = float(np.linalg.norm(delta))
            rate = np.radians(rng.uniform(*(s.handheld_rate_deg_s if handheld else s.rotation_deg_s)))
            if s.profile == "static":  # a jump to the next pose: a zero-length segment, never sampled
                self._segments.append(_Segment(t0 + hold, t0 + hold, current, delta))
            elif handheld and angle > 1e-9:  # a swing: minimum-jerk, peaking at the drawn rate
                duration = _MIN_JERK_PEAK_RATE * angle / rate
                self._segments.append(_Segment(t0 + hold, t0 + hold + duration, current, delta, _MIN_JERK))
            elif angle > 1e-9:
                self._segments.append(_Segment(t0 + hold, t0 + hold + angle / rate, current, delta))

    def _ensure_rotation(self, t_max: float) -> None:
        """Profile "rotate": from level, full turns at rotation_deg_s[0] about the body axis rotation_axis."""
        s = self.settings
        axis = np.eye(3)["xyz".index(s.rotation_axis)]
        turn_s = 360.0 / s.rotation_deg_s[0]
        while not self._segments or self._segments[-1].t1 <= t_max:
            t0 = self._segments[-1].t1 if self._segments else 0.0
            self._segments.append(_Segment(t0, t0 + turn_s, Rotation.identity(), axis * 2 * np.pi))

    def _ensure_turns(self, t_max: float) -> None:
        """Profile "turn": level, a straight (hold_s), then a turn about world z: ease in, constant rate, ease out.

        The constant rate is a / speed for the drawn centripetal acceleration a; each ease takes
        _TURN_EASE_S (shorter if the turn is too small for both) and turns half of what the
        constant rate would in that time.
        """
        s = self.settings
        rng = self._profile_rng
        while not self._segments or self._segments[-1].t1 <= t_max:
            if self._segments:
                last = self._segments[-1]
                t0, current = last.t1, Rotation.from_rotvec(last.rotvec) * last.start
            else:
                t0, current = 0.0, Rotation.identity()
            hold = rng.uniform(*s.hold_s)
            self._segments.append(_Segment(t0, t0 + hold, current, np.zeros(3)))
            rate = rng.uniform(*s.turn_accel_g) * _G0_M_S2 / s.turn_speed_m_s  # rad/s
            angle = np.radians(rng.uniform(*s.turn_angle_deg))
            axis = np.array([0.0, 0.0, rng.choice([-1.0, 1.0])])
            ease_s = min(_TURN_EASE_S, angle / rate)
            steady_s = (angle - rate * ease_s) / rate
            t = t0 + hold
            for duration, turned, shape in (
                (ease_s, rate * ease_s / 2, _EASE_IN),
                (steady_s, rate * steady_s, _LINEAR),
                (ease_s, rate * ease_s / 2, _EASE_OUT),
            ):
                if duration > 1e-9:
                    self._segments.append(_Segment(t, t + duration, current, axis * turned, shape))
                    current = Rotation.from_rotvec(axis * turned) * current
                    t += duration

    def _ensure_moves(self, t_max: float) -> None:
        """The position track of "translate" (stroke episodes hold_s apart) and "flight" (hover, move)."""
        s = self.settings
        rng = self._ext_rng
        while not self._moves or self._moves[-1].t1 <= t_max:
            if self._moves:
                last = self._moves[-1]
                t0, position, yaw = last.t1, last.start_m + last.delta_m, last.yaw0_rad + last.delta_yaw_rad
            else:
                t0, position, yaw = 0.0, np.zeros(3), 0.0
            pause = rng.uniform(*s.hold_s)
            self._moves.append(_Move(t0, t0 + pause, position, np.zeros(3), _LINEAR, yaw))
            t0 += pause
            heading = rng.uniform(0, 2 * np.pi)
            direction = np.array([np.cos(heading), np.sin(heading), 0.0])
            if s.profile == "flight":
                length = rng.uniform(*s.flight_move_m)
                peak_m_s2 = _G0_M_S2 * np.tan(np.radians(rng.uniform(*s.flight_tilt_deg)))
                duration = np.sqrt(_MIN_SNAP_PEAK_ACCEL * length / peak_m_s2)
                turn = rng.uniform(-_FLIGHT_YAW_RAD, _FLIGHT_YAW_RAD)
                self._moves.append(_Move(t0, t0 + duration, position, direction * length, _MIN_SNAP, yaw, turn))
                continue
            for stroke in range(rng.integers(s.translate_strokes[0], s.translate_strokes[1] + 1)):
                length = rng.uniform(*s.translate_stroke_m)
                peak_m_s2 = _G0_M_S2 * rng.uniform(*s.translate_accel_g)
                duration = np.sqrt(_MIN_JERK_PEAK_ACCEL * length / peak_m_s2)
                delta = direction * length * (1.0 if stroke % 2 == 0 else -1.0)  # back and forth
                self._moves.append(_Move(t0, t0 + duration, position, delta, _MIN_JERK, yaw))
                t0, position = t0 + duration, position + delta

    def _move_state(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Position (m), velocity (m/s), acceleration (m/s^2), world, (N, 3); heading (rad) and move index, (N,)."""
        self._ensure_moves(float(np.max(t_s, initial=0.0)))
        key = (len(self._moves), id(self._moves))
        if self._move_cache is None or self._move_cache[0] != key:
            moves = self._moves
            arrays = tuple(
                np.array([getattr(move, name) for move in moves])
                for name in ("t0", "t1", "start_m", "delta_m", "shape", "yaw0_rad", "delta_yaw_rad")
            )
            self._move_cache = (key, arrays)
        starts, ends, start_m, delta_m, shapes, yaw0, delta_yaw = self._move_cache[1]
        index = np.clip(np.searchsorted(starts, t_s, side="right") - 1, 0, len(starts) - 1)
        duration = np.maximum(ends[index] - starts[index], 1e-12)
        tau = np.clip((t_s - starts[index]) / duration, 0.0, 1.0)
        frac, dfrac, ddfrac = _shape(shapes[index], tau)
        delta = delta_m[index]
        position = start_m[index] + delta * frac[:, None]
        velocity = delta * (dfrac / duration)[:, None]
        accel = delta * (ddfrac / duration**2)[:, None]
        return position, velocity, accel, yaw0[index] + delta_yaw[index] * frac, index

    def _flight_rotation(self, t_s: np.ndarray) -> Rotation:
        """Profile "flight": body z along the thrust, a - g + k v_rotor-plane (differential flatness), x at the heading.

        With rotor drag -k (v - (z.v) z) in the rotor plane, m a = T z - m g - m k (v - (z.v) z)
        gives a + g_up + k v = (T/m + k z.v) z: z is the direction of a + g_up + k v.
        """
        _, velocity, accel, yaw, _ = self._move_state(t_s)
        thrust = accel + velocity * self.settings.flight_drag_per_s + np.array([0.0, 0.0, _G0_M_S2])
        z_body = thrust / np.linalg.norm(thrust, axis=1, keepdims=True)
        heading = np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)])
        y_body = np.cross(z_body, heading)
        y_body /= np.linalg.norm(y_body, axis=1, keepdims=True)
        x_body = np.cross(y_body, z_body)
        return Rotation.from_matrix(np.stack([x_body, y_body, z_body], axis=2))

    def _track_orientation(self) -> bool:
        """The orientation follows the position track (profile "flight", until move_to())."""
        return self.settings.profile == "flight" and not self._posed

    def time_in_segment_s(self, t_s: np.ndarray) -> np.ndarray:
        """Time since the current hold or rotation began (translate, flight: or the current pause or move), s.

        Benchmarks skip the settling after a jump.
        """
        t_s = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        since_move = np.full(t_s.shape, np.inf)
        if self.settings.profile in ("translate", "flight") and not self._posed:
            *_, index = self._move_state(t_s)
            since_move = t_s - self._move_cache[1][0][index]
            if self._track_orientation():
                return since_move
        _, index = self._body_to_world(t_s)
        return np.minimum(t_s - np.array([seg.t0 for seg in self._segments])[index], since_move)

    def _body_to_world(self, t_s: np.ndarray) -> tuple[Rotation, np.ndarray]:
        """Orientation at each time and the index of its segment (flight: of its move)."""
        t_s = np.asarray(t_s, dtype=np.float64)
        if self._track_orientation():
            *_, index = self._move_state(t_s)
            return self._flight_rotation(t_s), index
        rot, index, _, _ = self._segment_motion(t_s)
        return rot, index

    def _segment_motion(self, t_s: np.ndarray) -> tuple[Rotation, np.ndarray, np.ndarray, np.ndarray]:
        """Orientation, segment index, angular velocity (rad/s) and acceleration (rad/s^2) in the world frame."""
        self._ensure_profile(float(np.max(t_s, initial=0.0)))
        starts, ends, rotvecs, start_rotations, shapes = self._segment_arrays()
        index = np.clip(np.searchsorted(starts, t_s, side="right") - 1, 0, len(self._segments) - 1)
        t0 = starts[index]
        t1 = ends[index]
        frac = np.clip((t_s - t0) / np.maximum(t1 - t0, 1e-12), 0.0, 1.0)
        duration = np.maximum(t1 - t0, 1e-12)
        dfrac, ddfrac = np.ones_like(frac), np.zeros_like(frac)
        shape = shapes[index]
        if np.any(shape != _LINEAR):
            frac, dfrac, ddfrac = _shape(shape, frac)
        rotvec = rotvecs[index]
        omega_world = rotvec / duration[:, None] * dfrac[:, None]
        alpha_world = rotvec / (duration * duration)[:, None] * ddfrac[:, None]
        rot = Rotation.from_rotvec(rotvec * frac[:, None]) * start_rotations[index]
        return rot, index, omega_world, alpha_world

    def _segment_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, Rotation, np.ndarray]:
        """The segments as arrays (t0, t1, rotvec, start, shape), rebuilt only when the segment list changes."""
        key = (id(self._segments), len(self._segments))
        cached = self._segment_cache
        if cached is None or cached[0] != key or cached[1] is not self._segments:
            segs = self._segments
            arrays = (
                np.array([seg.t0 for seg in segs]),
                np.array([seg.t1 for seg in segs]),
                np.stack([seg.rotvec for seg in segs]),
                Rotation.from_quat(np.stack([seg.start.as_quat() for seg in segs])),
                np.array([seg.shape for seg in segs]),
            )
            self._segment_cache = (key, segs, arrays)
            return arrays
        return cached[2]

    def truth_gravity_tilt(self, t_s: np.ndarray) -> np.ndarray:
        """The true gravity direction (unit specific force at rest) in the tilt frame, (N, 3)."""
        rot, _ = self._body_to_world(np.atleast_1d(t_s))
        return rot.inv().apply(np.array([0.0, 0.0, 1.0]))

    def truth_orientation(self, t_s: np.ndarray) -> Rotation:
        """The true orientation, body (tilt frame) to world (z up), at each time."""
        rot, _ = self._body_to_world(np.atleast_1d(np.asarray(t_s, dtype=np.float64)))
        return rot

    def truth_mav_deg(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True aeronautical (roll, pitch) in degrees (docs/design.md §5)."""
        roll, pitch = mav_roll_pitch_rad(self.truth_gravity_tilt(t_s))
        return np.degrees(roll), np.degrees(pitch)

    def truth_seed_deg(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True paper's full-range (pitch alpha3, roll beta3) in degrees (eq. 9-12)."""
        return seed_angles_deg(self.truth_gravity_tilt(t_s))

    def truth_rate_tilt(self, t_s: np.ndarray) -> np.ndarray:
        """True body angular rate in the tilt frame (FLU), rad/s, (N, 3): what a perfect gyro on FLU axes reads.

        Flight: from the orientation by a central difference over 2 _RATE_STEP_S (error ~1e-9 rad/s).
        """
        t_s = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        if self._track_orientation():
            before, after = self._flight_rotation(t_s - _RATE_STEP_S), self._flight_rotation(t_s + _RATE_STEP_S)
            return (before.inv() * after).as_rotvec() / (2 * _RATE_STEP_S)
        rot, _, omega_world, _ = self._segment_motion(t_s)
        return rot.inv().apply(omega_world)

    def truth_rate_frd(self, t_s: np.ndarray) -> np.ndarray:
        """True body angular rate, FRD, rad/s, (N, 3)."""
        return self.truth_rate_tilt(t_s) * np.array([1.0, -1.0, -1.0])

    def truth_position_world_m(self, t_s: np.ndarray) -> np.ndarray:
        """The sensor's position, world (z up), m, (N, 3): "handheld" (from the pivot), "translate", "flight".

        The track's, until move_to() (which stops the profile's own motion).
        """
        t_s = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        profile = self.settings.profile
        if profile == "handheld":
            rot, _ = self._body_to_world(t_s)
            return rot.apply(np.asarray(self.settings.lever_arm_m, dtype=np.float64))
        if profile in ("translate", "flight"):
            return self._move_state(t_s)[0]
        raise ValueError(f"sim profile {profile!r} has no position track")

    def in_hold(self, t_s: np.ndarray) -> np.ndarray:
        """True where the vehicle is still (a hold segment; translate: and no stroke; flight: hovering)."""
        t_s = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        if self._track_orientation() or (self.settings.profile == "translate" and not self._posed):
            *_, index = self._move_state(t_s)
            still = np.array([not np.any(self._moves[i].delta_m) for i in index], dtype=bool)
            if self._track_orientation():
                return still
        else:
            still = np.ones(t_s.shape, dtype=bool)
        _, index = self._body_to_world(t_s)
        return still & np.array([not np.any(self._segments[i].rotvec) for i in index], dtype=bool)

    # ------------------------------------------------------------------ acceleration

    def _ensure_episodes(self, t_max: float) -> None:
        s = self.settings
        rng = self._ext_rng
        while not self._episodes or self._episodes[-1][1] <= t_max:
            if self._episodes:
                t0 = self._episodes[-1][1] + rng.exponential(s.ext_accel_every_s) + 1.0
            else:  # the first comes early, so that a short run already shows one
                t0 = rng.uniform(3.0, 6.0)
            duration = rng.uniform(*s.ext_accel_s)
            vertical = rng.uniform(*s.ext_accel_g) * rng.choice([-1.0, 1.0])
            heading = rng.uniform(0, 2 * np.pi)
            horizontal = abs(vertical) * _EXT_HORIZONTAL * rng.uniform(0, 1)
            peak = np.array([horizontal * np.cos(heading), horizontal * np.sin(heading), vertical])
            if s.ext_accel_direction == "horizontal":  # a push: |peak| in the horizontal plane
                peak = abs(vertical) * np.array([np.cos(heading), np.sin(heading), 0.0])
            elif s.ext_accel_direction == "any":  # |peak| in a uniformly random direction
                direction = rng.normal(size=3)
                peak = abs(vertical) * direction / np.linalg.norm(direction)
            self._episodes.append((t0, t0 + duration, peak))

    def external_accel_world(self, t_s: np.ndarray) -> np.ndarray:
        """The sensor's (non-gravity) acceleration in the world frame (z up), g, (N, 3).

        tour, static, rotate: the ext_accel episodes. handheld: alpha x r + omega x (omega x r), r the
        lever arm in the world. translate, flight: the track's. turn: omega x v, v forward at speed.
        After move_to() the new profiles' own acceleration stops (the episodes go on).
        """
        t_s = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        s = self.settings
        out = np.zeros((t_s.shape[0], 3))
        if t_s.size == 0:
            return out
        if s.profile in ("handheld", "translate", "turn", "flight"):
            if self._posed:
                return out
            if s.profile in ("translate", "flight"):
                return self._move_state(t_s)[2] / _G0_M_S2
            rot, _, omega, alpha = self._segment_motion(t_s)
            if s.profile == "turn":
                velocity = rot.apply(np.array([s.turn_speed_m_s, 0.0, 0.0]))
                return np.cross(omega, velocity) / _G0_M_S2
            lever = rot.apply(np.asarray(s.lever_arm_m, dtype=np.float64))
            return (np.cross(alpha, lever) + np.cross(omega, np.cross(omega, lever))) / _G0_M_S2
        if not s.ext_accel:
            return out
        self._ensure_episodes(float(t_s.max()))
        for t0, t1, peak in self._episodes:
            if t0 > t_s[-1] or t1 < t_s[0]:
                continue
            inside = (t_s >= t0) & (t_s <= t1)
            if not inside.any():
                continue
            tt = t_s[inside]
            edge = np.minimum(tt - t0, t1 - tt)
            envelope = np.where(edge >= _EXT_RAMP_S, 1.0, 0.5 - 0.5 * np.cos(np.pi * edge / _EXT_RAMP_S))
            out[inside] += envelope[:, None] * peak
        return out

    def specific_force_tilt(self, t_s: np.ndarray) -> np.ndarray:
        """The true specific force R^T (a - g) in the tilt frame, g, (N, 3): what a perfect accelerometer reads."""
        t_s = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        rot, _ = self._body_to_world(t_s)
        force_world = self.external_accel_world(t_s) + np.array([0.0, 0.0, 1.0])
        return rot.inv().apply(force_world)

    # ------------------------------------------------------------------ vibration

    def _draw_lines(self, rng: np.random.Generator) -> list[tuple[float, float, float, float, np.ndarray]]:
        """Motor lines: (frequency Hz, amplitude g, wander period s, phase, direction in tilt frame)."""
        s = self.settings
        lines = []
        for _ in range(s.motors):
            for _attempt in range(200):
                f = rng.uniform(s.vibration_min_hz, s.vibration_max_hz)
                if self._aliases_clear(f):
                    break
            else:
                log.warning(
                    "sim: no motor frequency in [%g, %g] Hz avoids aliasing near DC at %g Hz",
                    s.vibration_min_hz,
                    s.vibration_max_hz,
                    self.sample_rate_hz,
                )
            direction = rng.normal(size=3) * np.array([0.4, 0.4, 1.0])  # mostly along the thrust axis
            direction /= np.linalg.norm(direction)
            lines.append((f, 1.0, rng.uniform(5, 20), rng.uniform(0, 2 * np.pi), direction))
        power = sum(0.5 * (amp * rel) ** 2 for _f, amp, *_ in lines for _m, rel in _HARMONICS)
        scale = s.vibration_rms_g / np.sqrt(power) if power > 0 else 0.0
        return [(f, amp * scale, period, phase, d) for f, amp, period, phase, d in lines]

    def _aliases_clear(self, f: float) -> bool:
        fs = self.sample_rate_hz
        for multiple, _rel in _HARMONICS:
            for g in (f * multiple * (1 - _WANDER), f * multiple, f * multiple * (1 + _WANDER)):
                alias = abs(g - fs * round(g / fs))
                if alias < _MIN_ALIAS_HZ:
                    return False
        return True

    def _vibration_tilt(self, t_s: np.ndarray) -> np.ndarray:
        s = self.settings
        out = np.zeros((t_s.shape[0], 3))
        if s.vibration_rms_g <= 0:
            return out
        if self._line_terms is None:  # the output RC filter's response at each harmonic, once
            self._line_terms = []
            for f, amp, _period, _phase0, _direction in self._lines:
                terms = []
                for multiple, rel in _HARMONICS:
                    response = 1.0 / (1.0 + 1j * (f * multiple) / s.bandwidth_hz)  # output RC filter
                    terms.append((multiple, amp * rel * np.abs(response), np.angle(response)))
                self._line_terms.append(terms)
        if s.vibration_sweep_s > 0:
            return self._swept_vibration_tilt(t_s)
        for (f, _amp, period, phase0, direction), terms in zip(self._lines, self._line_terms):
            # Phase of a line whose frequency wanders as f(1 + w sin(2 pi t / P)): 2 pi times its integral.
            cycles = f * t_s - f * _WANDER * period / (2 * np.pi) * np.cos(2 * np.pi * t_s / period)
            phase = 2 * np.pi * cycles + phase0
            for multiple, gain, response_phase in terms:
                wave = gain * np.sin(multiple * phase + response_phase)
                out += wave[:, None] * direction
        return out

    def _swept_vibration_tilt(self, t_s: np.ndarray) -> np.ndarray:
        """Moving motor lines (``vibration_sweep_s`` > 0): a throttle sweep that all motors follow.

        The common fundamental moves between vibration_min_hz and vibration_max_hz as
        f(t) = f_mid - f_half cos(2 pi t / P); motor i runs at (1 + d_i) f(t) with a fixed offset
        d_i in +/- _SWEEP_SPREAD (attitude control), the sweep range shrunk so that every motor
        stays inside [min, max]. Harmonics and the output RC filter as for fixed lines (the RC
        response taken at the instantaneous frequency). At a sample rate below 2 x 3 x max, some
        harmonics alias through DC during the sweep: bench scenarios with sweeps use 1 kHz.
        """
        s = self.settings
        out = np.zeros((t_s.shape[0], 3))
        offsets = np.random.default_rng([s.seed, 8]).uniform(-_SWEEP_SPREAD, _SWEEP_SPREAD, size=len(self._lines))
        low, high = s.vibration_min_hz * (1 + _SWEEP_SPREAD), s.vibration_max_hz / (1 + _SWEEP_SPREAD)
        mid, half, period = 0.5 * (low + high), 0.5 * max(high - low, 0.0), s.vibration_sweep_s
        w = 2 * np.pi / period
        f_common = mid - half * np.cos(w * t_s)
        cycles_common = mid * t_s - half / w * np.sin(w * t_s)  # integral of f_common
        for (_f, amp, _period, phase0, direction), d in zip(self._lines, offsets):
            phase = 2 * np.pi * (1 + d) * cycles_common + phase0
            f_line = (1 + d) * f_common
            for multiple, rel in _HARMONICS:
                response = 1.0 / (1.0 + 1j * (f_line * multiple) / s.bandwidth_hz)
                wave = amp * rel * np.abs(response) * np.sin(multiple * phase + np.angle(response))
                out += wave[:, None] * direction
        return out


def _rows(block: SampleBlock, start: int, stop: int) -> SampleBlock:
    """Rows start:stop of a block, without SampleBlock's checks and conversions: views of arrays it has
    checked already have the right dtypes and shapes (the checks cost ~10 us a block, more than the slicing)."""
    rows = object.__new__(SampleBlock)
    for name, value in (
        ("t_mono_ns", block.t_mono_ns[start:stop]),
        ("accel_raw", block.accel_raw[start:stop]),
        ("temp_c", None if block.temp_c is None else block.temp_c[start:stop]),
        ("range_low", block.range_low),
        ("range_high", block.range_high),
        ("gaps", ()),
        ("gyro_rad_s", None if block.gyro_rad_s is None else block.gyro_rad_s[start:stop]),
    ):
        object.__setattr__(rows, name, value)
    return rows


def _random_unit_quaternion(rng: np.random.Generator) -> np.ndarray:
    """A uniformly distributed orientation (a normalised 4-D Gaussian), scipy-version independent."""
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)
