"""docs/design.md §8: the kernel's gyro fusion stage (tl_fusion) over arrays, and its settings from [gyro].

The pipeline runs the same stage per sample inside the kernel; this binding serves the tests (the
kernel against tests/reference/gyro_fusion.py) and the research scripts.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from tiltlink.config import GyroSettings
from tiltlink.core._kernel import ffi, lib
from tiltlink.core.ticks import REASON_OF_CODE


def kernel_settings(gyro: GyroSettings, mount_rotation: ArrayLike | None = None) -> object:
    """A tl_fusion_settings from [gyro]; the initial bias (chip axes) turned into the tilt frame by the mount."""
    rotation = np.eye(3) if mount_rotation is None else np.asarray(mount_rotation, dtype=np.float64)
    settings = ffi.new("tl_fusion_settings *")
    settings.stages = gyro.stages
    settings.tau_s = gyro.tau_s
    settings.tau_rest_s = gyro.tau_rest_s
    settings.rest_gyro_rad_s = math.radians(gyro.rest_gyro_deg_s)
    settings.rest_accel_g = gyro.rest_accel_g
    settings.rest_filter_tau_s = gyro.rest_filter_tau_s
    settings.rest_min_s = gyro.rest_min_s
    settings.bias_tau_rest_s = gyro.bias_tau_rest_s
    settings.bias_tau_motion_s = gyro.bias_tau_motion_s
    settings.bias_motion_max_rate_rad_s = gyro.bias_motion_max_rate_rad_s
    settings.gyro_range_rad_s = math.radians(gyro.gyro_range_deg_s)
    settings.accel_range_g = gyro.accel_range_g
    settings.settle_s = gyro.settle_s
    settings.gyro_hold_s = gyro.gyro_hold_s
    settings.delay_s = gyro.delay_s
    settings.initial_bias_rad_s = (rotation @ np.asarray(gyro.initial_bias_rad_s, dtype=np.float64)).tolist()
    return settings


class GyroFusion:
    """The kernel's fused gravity direction, streaming: process(t_s, accel_g, gyro_rad_s) block by block, reset()."""

    def __init__(self, settings: GyroSettings | None = None) -> None:
        self.settings = settings if settings is not None else GyroSettings()
        self._state = ffi.new("tl_fusion *")
        self._state.settings = kernel_settings(self.settings)[0]
        self.reset()

    def reset(self) -> None:
        """Forget everything: the next usable sample initialises the state."""
        lib.tl_fusion_reset(self._state)

    @property
    def bias_rad_s(self) -> np.ndarray:
        """(3,) the gyro bias estimate, rad/s."""
        return np.array(list(self._state.bias_rad_s))

    @property
    def at_rest(self) -> bool:
        return bool(self._state.at_rest)

    def process(
        self, t_s: ArrayLike, accel_g: ArrayLike, gyro_rad_s: ArrayLike, accel_trusted: ArrayLike | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One block: t_s (N,) s, accel_g (N, 3) g, gyro_rad_s (N, 3) rad/s, tilt frame; accel_trusted (N,) bool.

        Returns the gravity direction (N, 3) (unit "up"), the bias-corrected rates (N, 3) rad/s,
        valid (N,) bool and reason (N,) str (empty when valid).
        """
        t = np.ascontiguousarray(np.atleast_1d(np.asarray(t_s, dtype=np.float64)))
        acc = np.ascontiguousarray(np.asarray(accel_g, dtype=np.float64).reshape(-1, 3))
        gyr = np.ascontiguousarray(np.asarray(gyro_rad_s, dtype=np.float64).reshape(-1, 3))
        n = len(t)
        if not (n == len(acc) == len(gyr)):
            raise ValueError(f"gyro fusion: t_s, accel_g and gyro_rad_s lengths differ: {n}, {len(acc)}, {len(gyr)}")
        trusted = None
        if accel_trusted is not None:
            trusted = np.ascontiguousarray(np.asarray(accel_trusted, dtype=bool).reshape(-1).astype(np.int8))
        up, rates, code = np.empty((n, 3)), np.empty((n, 3)), np.empty(n, np.int8)
        lib.tl_fusion_process(
            self._state,
            ffi.from_buffer("double[]", t),
            ffi.from_buffer("double[]", acc),
            ffi.from_buffer("double[]", gyr),
            ffi.NULL if trusted is None else ffi.from_buffer("int8_t[]", trusted),
            n,
            ffi.from_buffer("double[]", up),
            ffi.from_buffer("double[]", rates),
            ffi.from_buffer("int8_t[]", code),
        )
        return up, rates, code == lib.TL_VALID, REASON_OF_CODE[code]


__all__ = [
    "GyroFusion",
    "kernel_settings",
]
