"""The simulated sensor: the embedded default and the test reference.

A vehicle moving through a seeded profile of holds and slow rotations that covers the whole
sphere (upside-down included), carrying an analog accelerometer like the paper's ADXL330 read
through an ADC:

    specific force (gravity + external acceleration + motor vibration, body frame FLU)
      -> the part's output RC filter (first order, ``bandwidth_hz``), applied to each vibration line
      -> saturation at +/- ``range_g`` -> sensor frame (mount) -> U = a + b f + noise (volts)
      -> ADC quantisation

The parts, one module each: the motion plan drawn from the seed (``sim_profiles``), the
kinematics and the truth from it (``sim_motion``), the motor vibration (``sim_vibration``) and
the chips' errors, accelerometer and gyro (``sim_chip``). This module is the driver: sample
times, real-time pacing and the read-ahead.

Everything is a deterministic function of the seed and the sample index, so the same settings
give the same samples however the stream is split into reads. The truth is exposed
(``truth_gravity_tilt`` and friends) for tests and benchmarks to score against.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from scipy.spatial.transform import Rotation
from tiltlink.drivers.base import Driver
from tiltlink.drivers.sim_chip import ChipModel, NoiseCheckpoint
from tiltlink.drivers.sim_motion import Motion
from tiltlink.drivers.sim_vibration import Vibration

from tiltlink.config import SimSettings, mount_matrix
from tiltlink.core.tilt import mav_roll_pitch_rad, seed_angles_deg
from tiltlink.samples import SampleBlock

__all__ = ["SimSensor"]

_MAX_READ_S = 1.0  # a paced read never returns more than this (catch-up after a stall)
_READAHEAD_S = 1.0  # short reads are served from samples generated this far ahead in one call
_READAHEAD_MAX = 16384  # ... but at most this many samples (a generation call must fit in a read's wait)


class SimSensor(Driver):
    """See the module docstring."""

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
        tilt_to_sensor = np.asarray(mount_matrix(mount_axes), dtype=np.float64)
        root = np.random.default_rng(settings.seed)
        profile_rng, ext_rng, vib_rng, noise_rng = root.spawn(4)
        gyro_rng = root.spawn(1)[0]  # spawned after the others: their streams are as before
        self.motion = Motion(settings, profile_rng, ext_rng)
        self.vibration = Vibration(settings, self.sample_rate_hz, vib_rng)
        self.chip = ChipModel(settings, self.sample_rate_hz, tilt_to_sensor, noise_rng, gyro_rng)
        self._start_ns: int | None = None
        self._next_index = 0
        self._ahead: SampleBlock | None = None  # read-ahead: samples _ahead_first .. generated in one call
        self._ahead_first = 0
        self._ahead_checkpoint: NoiseCheckpoint | None = None  # the noise streams before the read-ahead was drawn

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
        self._ahead_checkpoint = self.chip.checkpoint()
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
        assert self._ahead_checkpoint is not None
        self.chip.rewind(self._ahead_checkpoint, self._next_index - self._ahead_first)
        self._ahead = None

    # ------------------------------------------------------------------ generation

    def samples(self, first_index: int, count: int) -> SampleBlock:
        """Samples first_index .. first_index+count-1. Call in order: the noise stream is sequential."""
        s = self.settings
        k = np.arange(first_index, first_index + count, dtype=np.int64)
        t_s = k / self.sample_rate_hz
        force_tilt = self.motion.specific_force_tilt(t_s) + self.vibration.force_tilt(t_s)
        u, temp_c = self.chip.accel_volts(force_tilt, t_s)
        t_ns = (self._start_ns or 0) + self._time_ns(k)
        return SampleBlock(
            t_mono_ns=t_ns,
            accel_raw=u,
            temp_c=temp_c if s.report_temp else None,
            range_low=self.chip.rail_low,
            range_high=self.chip.rail_high,
            gyro_rad_s=self.chip.gyro_rad_s(self.motion.rate_tilt(t_s)) if s.gyro else None,
        )

    def move_to(self, roll_deg: float, pitch_deg: float, yaw_deg: float = 0.0, *, rate_deg_s: float = 90.0) -> float:
        """Replaces the motion profile from the next sample on: turn to (roll, pitch, yaw) and hold there.

        What a person does when told to set up a calibration pose: the sim stands in for them
        (``tiltlink calibrate --live`` on the sim driver). Angles in the sense of docs/design.md §5 (roll
        about x, then pitch, nose up positive), turned at ``rate_deg_s`` about a fixed axis.
        Returns the sim time (s) at which the pose is reached.
        """
        self._drop_readahead()  # generated with the old profile
        return self.motion.move_to(self._next_index / self.sample_rate_hz, roll_deg, pitch_deg, yaw_deg, rate_deg_s)

    def _time_ns(self, k: np.ndarray | int) -> np.ndarray | int:
        return np.round(np.asarray(k, dtype=np.float64) * (1e9 / self.sample_rate_hz)).astype(np.int64)

    def _time_ns_of(self, k: int) -> int:
        """``_time_ns`` of one sample index in Python numbers (the same double product, rounded half to even)."""
        return round(float(k) * (1e9 / self.sample_rate_hz))

    # ------------------------------------------------------------------ truth

    def temperature_c(self, t_s: np.ndarray) -> np.ndarray:
        """The chip temperature: a linear ramp from temp_start_c to temp_end_c over temp_ramp_s, then a hold."""
        return self.chip.temperature_c(t_s)

    def truth_gravity_tilt(self, t_s: np.ndarray) -> np.ndarray:
        """The true gravity direction (unit specific force at rest) in the tilt frame, (N, 3)."""
        return self.motion.gravity_tilt(t_s)

    def truth_orientation(self, t_s: np.ndarray) -> Rotation:
        """The true orientation, body (tilt frame) to world (z up), at each time."""
        rot, _ = self.motion.body_to_world(np.atleast_1d(np.asarray(t_s, dtype=np.float64)))
        return rot

    def truth_mav_deg(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True aeronautical (roll, pitch) in degrees (docs/design.md §5)."""
        roll, pitch = mav_roll_pitch_rad(self.truth_gravity_tilt(t_s))
        return np.degrees(roll), np.degrees(pitch)

    def truth_seed_deg(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True paper's full-range (pitch alpha3, roll beta3) in degrees (eq. 9-12)."""
        return seed_angles_deg(self.truth_gravity_tilt(t_s))

    def truth_rate_tilt(self, t_s: np.ndarray) -> np.ndarray:
        """True body angular rate in the tilt frame (FLU), rad/s, (N, 3): what a perfect gyro on FLU axes reads."""
        return self.motion.rate_tilt(t_s)

    def truth_rate_frd(self, t_s: np.ndarray) -> np.ndarray:
        """True body angular rate, FRD, rad/s, (N, 3)."""
        return self.truth_rate_tilt(t_s) * np.array([1.0, -1.0, -1.0])

    def truth_position_world_m(self, t_s: np.ndarray) -> np.ndarray:
        """The sensor's position, world (z up), m, (N, 3): "handheld" (from the pivot), "translate", "flight"."""
        return self.motion.position_world_m(t_s)

    def in_hold(self, t_s: np.ndarray) -> np.ndarray:
        """True where the vehicle is still (a hold segment; translate: and no stroke; flight: hovering)."""
        return self.motion.in_hold(t_s)

    def time_in_segment_s(self, t_s: np.ndarray) -> np.ndarray:
        """Time since the current hold or rotation began (translate, flight: or the current pause or move), s."""
        return self.motion.time_in_segment_s(t_s)

    def external_accel_world(self, t_s: np.ndarray) -> np.ndarray:
        """The sensor's (non-gravity) acceleration in the world frame (z up), g, (N, 3)."""
        return self.motion.external_accel_world(t_s)

    def specific_force_tilt(self, t_s: np.ndarray) -> np.ndarray:
        """The true specific force R^T (a - g) in the tilt frame, g, (N, 3): what a perfect accelerometer reads."""
        return self.motion.specific_force_tilt(t_s)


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
