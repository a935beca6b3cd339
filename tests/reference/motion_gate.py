"""Motion gate (beyond the paper, docs/design.md §3, reason ``moving``): the numpy reference for the kernel.

A tick is valid only if eq. 13 passes and the direction of the specific force has been steady over
the last ``window_s``: the RMS angle of the filtered, normalised tilt-frame samples about their
mean direction over the window is below ``max_deg``. With u_k = m_k / |m_k| (the low-passed samples,
sensor rate) and ū the mean of the last n = round(window_s · fs) of them (the current one included),

    motion_deg = degrees( arcsin( sqrt( 1 − |ū|² ) ) )

since for unit vectors the summed variance of the components is 1 − |ū|², which is the mean
squared angle about the mean direction for small spreads (a steady rotation at ω gives about
ω · window_s / √12). The statistic is NaN, and the gate closed, until n samples have been seen and
while any of the last n is non-finite. The window itself is the hold-off after motion: the gate
opens once the motion has left it.

Why the filtered samples: the low-pass removes vibration (motor lines at tens to hundreds of Hz),
which would otherwise dominate the spread and close the gate on any vehicle with motors; the
statistic then describes the samples the tick is made of. Accel-only physics still applies: a
sustained acceleration (a constant-speed turn, flight) tilts a steady vector and passes this gate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view


@dataclass(frozen=True)
class MotionGateSettings:
    """``[validity]`` motion_gate, motion_window_s, motion_max_deg."""

    enabled: bool = True
    window_s: float = 1.0  # the specific force's direction is judged over this much time, s
    max_deg: float = 4.0  # ... and must have wandered less than this (RMS about its mean), degrees

    def window_samples(self, sample_rate_hz: float) -> int:
        return max(1, round(self.window_s * sample_rate_hz))


class MotionGate:
    """Streaming: ``process(filtered (N, 3)) -> motion_deg (N,)``; ``steady(motion_deg)`` is the gate."""

    def __init__(self, settings: MotionGateSettings, sample_rate_hz: float) -> None:
        self.settings = settings
        self.sample_rate_hz = float(sample_rate_hz)
        self._n = settings.window_samples(sample_rate_hz)
        self._history = np.full((self._n - 1, 3), np.nan)  # the last n - 1 unit vectors, oldest first

    def reset(self) -> None:
        self._history[:] = np.nan

    def process(self, filtered_tilt_g: np.ndarray) -> np.ndarray:
        """The statistic (degrees) at each sample; NaN until the window is full and while it holds a non-finite."""
        m = np.asarray(filtered_tilt_g, dtype=np.float64).reshape(-1, 3)
        if len(m) == 0:
            return np.zeros(0)
        with np.errstate(invalid="ignore", divide="ignore"):
            u = m / np.linalg.norm(m, axis=1, keepdims=True)
        joined = np.concatenate([self._history, u])
        self._history = joined[len(joined) - (self._n - 1) :].copy()
        # every window sums its n rows in the same order, whatever the block split (the same bits)
        mean = sliding_window_view(joined, self._n, axis=0).sum(axis=2) / self._n  # (N, 3)
        with np.errstate(invalid="ignore"):
            spread_sq = np.clip(1.0 - np.sum(mean * mean, axis=1), 0.0, 1.0)
        return np.degrees(np.arcsin(np.sqrt(spread_sq)))

    def step(self, sample: np.ndarray) -> float:
        return float(self.process(np.asarray(sample, np.float64).reshape(1, 3))[0])

    def steady(self, motion_deg: np.ndarray) -> np.ndarray:
        """(N,) bool: the gate is open (NaN: closed). Always open when the gate is disabled."""
        motion_deg = np.asarray(motion_deg, np.float64)
        if not self.settings.enabled:
            return np.ones(motion_deg.shape, bool)
        with np.errstate(invalid="ignore"):
            return motion_deg < self.settings.max_deg
