"""Vibration analysis at the sensor rate: a sliding-window FFT peak tracker and a VIBE-style level.

* ``PeakTracker``, ``Frames``, ``alias_hz`` and ``VibrationReport`` are the runtime's own
  (tiltlink.core.vibration), re-exported: the FFT peak tracker never moved into the kernel, so it
  has one implementation, tested on its own in test_vibration.py.
* ``VibeLevel`` is ArduPilot's VIBE (AP_InertialSensor::calc_vibration_and_clipping): per axis,
  the sample minus a 5 Hz first-order low-pass of it (the "floor"), squared, smoothed by a 2 Hz
  first-order low-pass, square root: a high-passed RMS, reported in m/s^2 like VIBE and MAVLink
  VIBRATION.

Both are streaming and split-invariant: a block gives what its samples one by one would, since
frames fall on a fixed grid of sample counts and the low-passes carry their state.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from reference import kernels
from tiltlink.core.vibration import Frames, PeakTracker, VibrationReport, alias_hz

__all__ = ["Frames", "PeakTracker", "VibeLevel", "VibrationReport", "alias_hz", "first_order_alpha"]

STANDARD_GRAVITY_M_S2 = 9.80665
VIBE_FLOOR_HZ = 5.0  # ArduPilot AP_INERTIAL_SENSOR_ACCEL_VIBE_FLOOR_FILT_HZ
VIBE_SMOOTH_HZ = 2.0  # ArduPilot AP_INERTIAL_SENSOR_ACCEL_VIBE_FILT_HZ


def first_order_alpha(cutoff_hz: float, sample_rate_hz: float) -> float:
    """ArduPilot's LowPassFilter gain: alpha = dt / (dt + 1 / (2 pi fc)); y += alpha (x - y)."""
    dt = 1.0 / sample_rate_hz
    return dt / (dt + 1.0 / (2 * np.pi * cutoff_hz))


class VibeLevel:
    """Per-axis high-passed RMS (ArduPilot VIBE), streaming over (N, 3) blocks in g; levels in m/s^2."""

    def __init__(self, sample_rate_hz: float, channels: int = 3) -> None:
        self.channels = channels
        a_floor = first_order_alpha(VIBE_FLOOR_HZ, sample_rate_hz)
        a_smooth = first_order_alpha(VIBE_SMOOTH_HZ, sample_rate_hz)
        self._floor = (np.array([a_floor]), np.array([1.0, a_floor - 1.0]))
        self._smooth = (np.array([a_smooth]), np.array([1.0, a_smooth - 1.0]))
        self._floor_floats = (a_floor, a_floor - 1.0)  # (b0, a1) as floats, for process_samples
        self._smooth_floats = (a_smooth, a_smooth - 1.0)
        # (1, channels) lfilter states: arrays, or nested lists of floats after process_samples (the same values)
        self._z_floor: np.ndarray | list[list[float]] | None = None
        self._z_smooth: np.ndarray | list[list[float]] = np.zeros((1, channels))
        self._level: np.ndarray | list[float] = np.zeros(channels)  # after the last sample

    @property
    def level_m_s2(self) -> np.ndarray:
        """(channels,) VIBE after the last sample, m/s^2 (a new array)."""
        return np.array(self._level, dtype=np.float64)

    def reset(self) -> None:
        self._z_floor = None
        self._z_smooth = np.zeros((1, self.channels))
        self._level = np.zeros(self.channels)

    def process(self, block_g: ArrayLike) -> np.ndarray:
        """(N, channels) samples in g -> (N, channels) VIBE level after each sample, m/s^2."""
        x = np.asarray(block_g, dtype=np.float64).reshape(-1, self.channels)
        if x.shape[0] == 0:
            return np.zeros((0, self.channels))
        if self._z_floor is None:  # the floor starts on the first sample (no start-up step)
            self._z_floor = (1.0 - self._floor[0][0]) * x[:1]
        z_floor = np.asarray(self._z_floor, dtype=np.float64)
        floor, self._z_floor = kernels.lfilter(*self._floor, x, 0, z_floor)
        diff2 = ((x - floor) * STANDARD_GRAVITY_M_S2) ** 2
        z_smooth = np.asarray(self._z_smooth, dtype=np.float64)
        mean2, self._z_smooth = kernels.lfilter(*self._smooth, diff2, 0, z_smooth)
        level = np.sqrt(np.maximum(mean2, 0.0))
        self._level = level[-1].copy()
        return level

    def process_samples(self, samples: list[tuple[float, ...]]) -> None:
        """``process`` on a few samples as plain floats (rows of ``channels`` values), keeping only the last level.

        The same bits: lfilter's first-order step per axis as in its C loop (y = z + b0 x;
        z = x b1 - y a1, b1 = 0), numpy's square (d * d), sqrt(max(mean2, 0)). For streaming-size
        blocks (tens of samples), where two lfilter calls and their conversions cost several times
        more, and more again after the loop has slept (tests/test_vibration.py compares).
        """
        if not samples:
            return
        bf, af = self._floor_floats
        bs, as_ = self._smooth_floats
        if self._z_floor is None:
            self._z_floor = [[(1.0 - bf) * v for v in samples[0]]]
        z_floor = self._z_floor[0] if isinstance(self._z_floor, list) else self._z_floor[0].tolist()  # updated in place
        z_smooth = self._z_smooth[0] if isinstance(self._z_smooth, list) else self._z_smooth[0].tolist()
        g = STANDARD_GRAVITY_M_S2
        level = []
        for c in range(self.channels):
            zf, zs = z_floor[c], z_smooth[c]
            mean2 = 0.0
            for sample in samples:
                x = sample[c]
                floor = zf + bf * x
                zf = x * 0.0 - floor * af
                d = (x - floor) * g
                d2 = d * d
                mean2 = zs + bs * d2
                zs = d2 * 0.0 - mean2 * as_
            z_floor[c], z_smooth[c] = zf, zs
            level.append(math.sqrt(max(mean2, 0.0)))
        self._z_floor, self._z_smooth = [z_floor], [z_smooth]
        self._level = level

    def transform_state(self, matrix: ArrayLike) -> None:
        """A new mount trim: the floor follows the rotated samples (the squared part is kept as it is)."""
        if self._z_floor is not None:
            self._z_floor = np.asarray(self._z_floor, dtype=np.float64) @ np.asarray(matrix, dtype=np.float64).T
