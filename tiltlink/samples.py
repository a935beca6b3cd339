"""The values that flow between stages: a block of raw samples in, a batch of output ticks out.

These are plain containers with no behaviour beyond shape checks, so that drivers, the pipeline
and the outputs can depend on them without depending on each other.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Validity reasons (docs/design.md §3). The empty string means valid.
REASON_VALID = ""
REASON_NONFINITE = "nonfinite"
REASON_CLIPPED = "clipped"
REASON_NORM_LOW = "norm_low"
REASON_NORM_HIGH = "norm_high"
REASON_STARTING = "starting"  # no filtered sample yet (start-up), or the motion gate's window not yet full
REASON_MOVING = "moving"  # the motion gate (beyond the paper): the specific force's direction was not steady
# The fused estimator's own (docs/design.md §8), used instead of the above when the block has gyro samples
REASON_GYRO_SATURATED = "gyro_saturated"  # the gyro reached its full scale (settle_s since)
REASON_NOT_CONVERGED = "not_converged"  # no rest seen yet and not settle_s since start
REASON_ACCEL_UNTRUSTED = "accel_untrusted"  # no usable accelerometer sample for longer than gyro_hold_s
# An accel-only tick while the autopilot says the vehicle flies ([validity] airborne; fused ticks exempt)
REASON_AIRBORNE = "airborne"
# kernel.h's codes 1.. in order (not the precedence, which is docs/design.md §3's)
REASONS = (
    REASON_NONFINITE,
    REASON_CLIPPED,
    REASON_NORM_LOW,
    REASON_NORM_HIGH,
    REASON_STARTING,
    REASON_MOVING,
    REASON_GYRO_SATURATED,
    REASON_NOT_CONVERGED,
    REASON_ACCEL_UNTRUSTED,
    REASON_AIRBORNE,
)

# Gap kinds a driver reports (samples the sensor made that never reached tiltlink).
GAP_LOST_FRAMES = "lost_frames"  # serial: sequence counter skipped (noise, bad CRC, dropped bytes)
GAP_FIFO_OVERRUN = "fifo_overrun"  # the chip's FIFO or the kernel buffer overflowed before it was read
GAP_DEVICE_RESTART = "device_restart"  # the sequence counter or device clock jumped back: count unknown
GAP_CLOCK_JUMP = "clock_jump"  # the device's timestamps jumped (back or ahead): times resynced to the host


@dataclass(frozen=True)
class Gap:
    """Samples lost before ``t_mono_ns`` (the time of the first sample after the gap).

    ``lost`` is exact where the device counts (a sequence counter) and an estimate from the
    clock otherwise (FIFO overruns); 0 when it cannot be known (GAP_DEVICE_RESTART).
    """

    t_mono_ns: int
    lost: int
    kind: str


@dataclass(frozen=True)
class SampleBlock:
    """N raw samples from a driver, in the driver's unit (docs/design.md §2), sensor frame.

    t_mono_ns   (N,) int64   host monotonic clock of each sample, nanoseconds
    accel_raw   (N, 3) float64  U in the driver unit (volts, counts, g, m/s^2), sensor frame
    temp_c      (N,) float64 or None  temperature, when the driver reports it
    range_low, range_high  (3,) float64  the raw value at which each axis saturates (clipping)
    gaps        tuple of Gap  samples lost since the previous block (events; empty for most blocks)
    gyro_rad_s  (N, 3) float64 or None  angular rate, rad/s, on the chip's axes, when the driver reads a gyro
    """

    t_mono_ns: np.ndarray
    accel_raw: np.ndarray
    temp_c: np.ndarray | None = None
    range_low: np.ndarray = field(default_factory=lambda: _NO_LIMIT_LOW)
    range_high: np.ndarray = field(default_factory=lambda: _NO_LIMIT_HIGH)
    gaps: tuple[Gap, ...] = ()
    gyro_rad_s: np.ndarray | None = None

    def __post_init__(self) -> None:
        # A driver's arrays are already int64 (N,) and float64 (N, 3): taken as they are (one block per tick).
        t, u = self.t_mono_ns, self.accel_raw
        if not (type(t) is np.ndarray and t.dtype is _INT64 and t.ndim == 1):
            t = np.asarray(t, dtype=np.int64).reshape(-1)
            object.__setattr__(self, "t_mono_ns", t)
        if not (type(u) is np.ndarray and u.dtype is _FLOAT64 and u.ndim == 2 and u.shape[1] == 3):
            u = np.asarray(u, dtype=np.float64).reshape(-1, 3)
            object.__setattr__(self, "accel_raw", u)
        if t.shape[0] != u.shape[0]:
            raise ValueError(f"SampleBlock: {t.shape[0]} timestamps for {u.shape[0]} samples")
        if self.temp_c is not None:
            temp = np.asarray(self.temp_c, dtype=np.float64).reshape(-1)
            if temp.shape[0] != t.shape[0]:
                raise ValueError("SampleBlock: temp_c length differs from the sample count")
            object.__setattr__(self, "temp_c", temp)
        if self.gyro_rad_s is not None:
            gyro = np.asarray(self.gyro_rad_s, dtype=np.float64).reshape(-1, 3)
            if gyro.shape[0] != t.shape[0]:
                raise ValueError(f"SampleBlock: {gyro.shape[0]} gyro samples for {t.shape[0]} timestamps")
            object.__setattr__(self, "gyro_rad_s", gyro)
        object.__setattr__(self, "range_low", _axis_limits(self.range_low))
        object.__setattr__(self, "range_high", _axis_limits(self.range_high))

    def __len__(self) -> int:
        return int(self.t_mono_ns.shape[0])

    def clipped(self) -> np.ndarray:
        """(N,) bool: any finite axis at or beyond its full-scale limit (non-finite is its own reason)."""
        u = self.accel_raw
        with np.errstate(invalid="ignore"):
            return np.any(np.isfinite(u) & ((u <= self.range_low) | (u >= self.range_high)), axis=1)


def _axis_limits(value: object) -> np.ndarray:
    """(3,) float64 read-only: a limit per axis (a scalar applies to all three); a (3,) array is not copied."""
    if type(value) is np.ndarray and value.dtype is _FLOAT64 and value.shape == (3,):
        limits = value
    else:
        limits = np.asarray(value, np.float64)
        if limits.shape != (3,):
            return np.broadcast_to(limits, (3,))
    if limits.flags.writeable:
        limits = limits.view()
        limits.flags.writeable = False
    return limits


_INT64, _FLOAT64 = np.dtype(np.int64), np.dtype(np.float64)
_NO_LIMIT_LOW = _axis_limits(np.full(3, -np.inf))  # the defaults, shared (read-only)
_NO_LIMIT_HIGH = _axis_limits(np.full(3, np.inf))


@dataclass(frozen=True)
class TickBatch:
    """K output ticks (at the output rate) computed from one or more sample blocks.

    Estimate (meaningful only where ``valid``):
      t_mono_ns (K,) int64        time of the sample the tick was taken at
      m_tilt (K, 3)               filtered, normalised specific force in the tilt frame (FLU);
                                  with a gyro, the fused gravity direction (unit), tilt frame
      pitch_deg, roll_deg (K,)    paper's full-range alpha3, beta3 (eq. 9-12)
      mav_roll_rad, mav_pitch_rad (K,)  aeronautical roll and pitch (docs/design.md §5)
      quaternion (K, 4)           zero-yaw (w, x, y, z), FRD body to NED-like level frame
      rate_frd_rad_s (K, 3)       body rate perpendicular to gravity (Kalman filter), FRD, rad/s;
                                  with a gyro, the bias-corrected gyro rate, FRD, rad/s
    Health:
      norm (K,)                   |m| of the filtered specific force (eq. 13), also with a gyro
      valid (K,) bool
      reason (K,) str             "" when valid, otherwise one of REASONS
      motion_deg (K,)             the motion gate's statistic (NaN: its window not full); NaN when not given
    """

    t_mono_ns: np.ndarray
    m_tilt: np.ndarray
    pitch_deg: np.ndarray
    roll_deg: np.ndarray
    mav_roll_rad: np.ndarray
    mav_pitch_rad: np.ndarray
    quaternion: np.ndarray
    rate_frd_rad_s: np.ndarray
    norm: np.ndarray
    valid: np.ndarray
    reason: np.ndarray
    motion_deg: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.motion_deg is None:
            object.__setattr__(self, "motion_deg", np.full(self.t_mono_ns.shape[0], np.nan))

    def __len__(self) -> int:
        return int(self.t_mono_ns.shape[0])


@dataclass(frozen=True)
class BlockResult:
    """What the pipeline made of one SampleBlock: the filtered samples (for logging) and the ticks."""

    block: SampleBlock
    accel_tilt_g: np.ndarray  # (N, 3) normalised, mounted, before the low-pass
    filtered_tilt_g: np.ndarray  # (N, 3) after the low-pass
    ticks: TickBatch


__all__ = [
    "GAP_CLOCK_JUMP",
    "GAP_DEVICE_RESTART",
    "GAP_FIFO_OVERRUN",
    "GAP_LOST_FRAMES",
    "REASONS",
    "REASON_ACCEL_UNTRUSTED",
    "REASON_AIRBORNE",
    "REASON_CLIPPED",
    "REASON_GYRO_SATURATED",
    "REASON_MOVING",
    "REASON_NONFINITE",
    "REASON_NORM_HIGH",
    "REASON_NORM_LOW",
    "REASON_NOT_CONVERGED",
    "REASON_STARTING",
    "REASON_VALID",
    "BlockResult",
    "Gap",
    "SampleBlock",
    "TickBatch",
]
