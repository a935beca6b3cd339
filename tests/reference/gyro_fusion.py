"""Gyro-aided gravity direction: the numpy/plain-float reference for the kernel (docs/design.md §8).

Frame and units: everything is in the accelerometer's frame after mount and trim (the tilt frame T,
FLU). The state is the specific force low-passed in the gyro-propagated (almost inertial) frame,
kept as vectors expressed in the body frame; the gravity direction is the unit vector along the
last stage, the "up" that a resting accelerometer reads (level: (0, 0, 1)). No angles are kept, so
there is no singularity (upside-down and ±90° pitch are ordinary states).

Per sample k, with dt the time since the previous sample:

    ω      = ω_meas − b                                   bias-corrected rate, rad/s
    R      = rotation by −|ω|·dt about ω/|ω|              (Rodrigues, exact for a constant rate)
    s_j    = R · s_j                  for j = 1..n        the stages follow the body
    s_1   += c·(a − s_1),  s_j += c·(s_{j−1} − s_j)       c = dt / (τ/n): n first-order stages
    u      = s_n / |s_n|                                  gravity direction ("up"), output

The accelerometer enters every stage linearly, with the same weight at every sample: a motion
acceleration then contributes only its change of velocity divided by the filter's time scale, which
is what makes the low-pass in the almost inertial frame work (after VQF, Laidig & Seel, Information
Fusion 2023). Weighting samples by |a| breaks this and is not done; a sample is left out only when
it is not a measurement (non-finite, clipped) or the caller marks it untrusted.

Gyro bias b (rad/s):
  at rest  b += max(dt/τ_rest, 1/n)·(ω_meas − b), n the samples since rest was declared (a running
           mean, then a low-pass), while rest has lasted ≥ rest_min_s; the first rest before
           convergence sets every stage to lp(a') (the start's sample may be far off in vibration);
           the rest test lags the start of a motion by up to about rest_filter_tau_s, so when rest
           ends the bias goes back to its value one to two checks before (a check every
           rest_filter_tau_s / 2 of rest); τ becomes tau_rest_s; rest is
           |lp(ω') − b| < rest_gyro, |ω' − lp(ω')| < rest_gyro and |a' − lp(a')| < rest_accel, lp a
           first-order low-pass of time constant rest_filter_tau_s, and ω', a' the samples through
           two first-order stages of rest_filter_tau_s / 10 (motor vibration, tens of Hz and up,
           is not motion: at 1 g rms it would fail the rest test on every sample);
  moving   b += (u_prop × u)/τ_motion while |ω| < bias_motion_max_rate, once converged: the rotation the
           accelerometer applies to the gyro-propagated direction u_prop, on average the part of
           the bias error perpendicular to gravity (the only part gravity can see).

Output: u turned on by the bias-corrected rate over delay_s (the same rotation as above, by −|ω|·delay_s):
the samples describe the body as it was delay_s ago (a MEMS part's digital low-pass delays its
output by a few ms: MPU-6050 2-5 ms at DLPF 42-188 Hz). Only the output is turned, not the state.

Validity (first that applies): `non_finite` (a sample that is not a number), `gyro_saturated`
(until settle_s after a sample at the gyro's full scale), `not_converged` (until rest has been seen
for rest_min_s with the accelerometer usable, or after settle_s of accelerometer correction),
`accel_untrusted` (no usable accelerometer sample for longer than gyro_hold_s).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import ArrayLike

REASONS = ("", "non_finite", "gyro_saturated", "not_converged", "accel_untrusted")


@dataclasses.dataclass(frozen=True)
class Settings:
    """The fused estimator's settings, with units; the defaults are the tuned ones."""

    tau_s: float = 4.0  # mean age of the accelerometer information, s (time scale of the low-pass)
    stages: int = 3  # first-order stages of the low-pass, each of time constant tau_s / stages
    rest_gyro_rad_s: float = math.radians(2.0)  # rest: rate and rate spread below this, rad/s
    rest_accel_g: float = 0.05  # rest: specific-force spread below this, g
    rest_filter_tau_s: float = 0.5  # time constant of the rest test's low-passes, s
    rest_min_s: float = 1.5  # rest must last this long before the bias is learnt, s
    bias_tau_rest_s: float = 3.0  # time constant of the bias at rest (a running mean until then), s
    tau_rest_s: float = 1.0  # time scale of the low-pass while at rest, s
    bias_tau_motion_s: float = 30.0  # time constant of the bias in motion, s (0: off)
    bias_motion_max_rate_rad_s: float = 1.0  # bias learnt in motion only below this rate, rad/s
    gyro_range_rad_s: float = math.radians(2000.0)  # the gyro's full scale, rad/s
    accel_range_g: float = 16.0  # the accelerometer's full scale, g
    settle_s: float = 12.0  # convergence time after start or saturation, s (3 tau_s)
    gyro_hold_s: float = 20.0  # longest gyro-only stretch still valid, s
    initial_bias_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)  # e.g. from `calibrate gyro`
    delay_s: float = 0.0025  # the samples' age (the sensor's filter delay): the output is turned on by this long, s

    def __post_init__(self) -> None:
        positive = ("tau_s", "tau_rest_s", "rest_filter_tau_s", "bias_tau_rest_s", "gyro_range_rad_s", "accel_range_g")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"gyro fusion: {name} must be > 0, got {getattr(self, name)!r}")
        if self.stages < 1:
            raise ValueError(f"gyro fusion: stages must be >= 1, got {self.stages!r}")
        if not 0 <= self.delay_s <= 0.1:
            raise ValueError(f"gyro fusion: delay_s must be in 0..0.1, got {self.delay_s!r}")
        if self.bias_tau_motion_s < 0:
            raise ValueError(f"gyro fusion: bias_tau_motion_s must be >= 0, got {self.bias_tau_motion_s!r}")


class GyroFusion:
    """Streaming fused gravity direction: process(t, acc_g, gyr_rad_s) block by block, reset()."""

    def __init__(self, settings: Settings | None = None) -> None:
        self.settings = settings if settings is not None else Settings()
        self.reset()

    def reset(self) -> None:
        """Forget everything: the next sample initialises the state."""
        self._stages: list[list[float]] | None = None
        self._t_last = math.nan
        self.bias_rad_s = [float(v) for v in self.settings.initial_bias_rad_s]
        self._gyro_lp = [0.0, 0.0, 0.0]
        self._accel_lp = [0.0, 0.0, 0.0]
        self._rest_pre: list[list[float]] = [[0.0] * 3 for _ in range(4)]  # gyro stage 1, 2; accel stage 1, 2
        self._rest_s = 0.0
        self._rest_n = 0
        self._bias_back = [list(self.bias_rad_s), list(self.bias_rad_s)]  # the bias 1-2 and 0-1 checks ago
        self._check_s = 0.0  # time at rest since the last check, s
        self._t_start = math.nan
        self._accel_s = 0.0  # time corrected by the accelerometer since the start, s
        self._converged = False
        self._t_saturated = -math.inf
        self._t_accel = math.nan
        self.at_rest = False

    def process(
        self, t: ArrayLike, acc_g: ArrayLike, gyr_rad_s: ArrayLike, accel_trusted: ArrayLike | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One block: t (N,) s, acc_g (N, 3) g, gyr_rad_s (N, 3) rad/s, frame T; accel_trusted (N,) bool.

        Returns gravity_dir (N, 3) unit "up" in frame T, rates (N, 3) bias-corrected rad/s,
        valid (N,) bool and reason (N,) str (empty when valid).
        """
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        acc = np.asarray(acc_g, dtype=np.float64).reshape(-1, 3)
        gyr = np.asarray(gyr_rad_s, dtype=np.float64).reshape(-1, 3)
        if not (len(t) == len(acc) == len(gyr)):
            raise ValueError(f"gyro fusion: t, acc_g and gyr_rad_s lengths differ: {len(t)}, {len(acc)}, {len(gyr)}")
        trusted = np.ones(len(t), bool) if accel_trusted is None else np.asarray(accel_trusted, bool).reshape(-1)
        up = np.empty((len(t), 3))
        rates = np.empty((len(t), 3))
        code = np.zeros(len(t), np.int8)
        for i, (ti, a, w, ok) in enumerate(zip(t.tolist(), acc.tolist(), gyr.tolist(), trusted.tolist())):
            up[i], rates[i], code[i] = self._step(ti, a, w, ok)
        return up, rates, code == 0, np.asarray(REASONS, dtype=object)[code]

    def _step(self, t: float, a: list[float], w: list[float], trusted: bool) -> tuple[list[float], list[float], int]:
        s = self.settings
        b = self.bias_rad_s
        finite = math.isfinite(t) and all(map(math.isfinite, a)) and all(map(math.isfinite, w))
        if not finite:
            return self._output(), [math.nan] * 3, 1
        accel_ok = trusted and max(abs(a[0]), abs(a[1]), abs(a[2])) < s.accel_range_g
        if self._stages is None:  # the first sample initialises every stage to the accelerometer
            if not accel_ok:
                return [math.nan] * 3, [w[0] - b[0], w[1] - b[1], w[2] - b[2]], 3
            self._stages = [list(a) for _ in range(s.stages)]
            self._gyro_lp, self._accel_lp = list(w), list(a)
            self._rest_pre = [list(w), list(w), list(a), list(a)]
            self._t_last = self._t_start = self._t_accel = t
            self.at_rest = False
            omega = [w[0] - b[0], w[1] - b[1], w[2] - b[2]]
            return self._predicted(omega), omega, self._reason(t, w)
        dt = t - self._t_last
        self._t_last = t
        if not dt > 0:  # repeated or backwards time: nothing to integrate
            omega = [w[0] - b[0], w[1] - b[1], w[2] - b[2]]
            return self._predicted(omega), omega, self._reason(t, w)

        # rest test and bias at rest
        kr = min(1.0, dt / s.rest_filter_tau_s)
        kp = min(1.0, dt / (0.1 * s.rest_filter_tau_s))
        g1, g2, a1, a2 = self._rest_pre
        gl, al = self._gyro_lp, self._accel_lp
        for j in range(3):
            g1[j] += kp * (w[j] - g1[j])
            g2[j] += kp * (g1[j] - g2[j])
            a1[j] += kp * (a[j] - a1[j])
            a2[j] += kp * (a1[j] - a2[j])
            gl[j] += kr * (g2[j] - gl[j])
            al[j] += kr * (a2[j] - al[j])
        still = (
            (gl[0] - b[0]) ** 2 + (gl[1] - b[1]) ** 2 + (gl[2] - b[2]) ** 2 < s.rest_gyro_rad_s**2
            and (g2[0] - gl[0]) ** 2 + (g2[1] - gl[1]) ** 2 + (g2[2] - gl[2]) ** 2 < s.rest_gyro_rad_s**2
            and (a2[0] - al[0]) ** 2 + (a2[1] - al[1]) ** 2 + (a2[2] - al[2]) ** 2 < s.rest_accel_g**2
        )
        self._rest_s = self._rest_s + dt if still else 0.0
        was_at_rest, self.at_rest = self.at_rest, self._rest_s >= s.rest_min_s
        self._rest_n = self._rest_n + 1 if self.at_rest else 0
        if was_at_rest and not self.at_rest:  # the rest test passes for a while into motion: take that back
            b[:] = self._bias_back[0]
        if self.at_rest:
            if not was_at_rest:
                self._bias_back, self._check_s = [list(b), list(b)], 0.0
            kb = max(min(1.0, dt / s.bias_tau_rest_s), 1.0 / self._rest_n)
            for j in range(3):
                b[j] += kb * (w[j] - b[j])
            self._check_s += dt
            if self._check_s >= 0.5 * s.rest_filter_tau_s:
                self._bias_back, self._check_s = [self._bias_back[1], list(b)], 0.0
            if not self._converged and accel_ok:  # the first rest: every stage from the rest test's low-pass
                self._stages = [list(al) for _ in range(s.stages)]
                self._converged = True

        # propagate every stage with the bias-corrected rate: rotation by -|omega| dt (Rodrigues)
        ox, oy, oz = w[0] - b[0], w[1] - b[1], w[2] - b[2]
        rate = math.sqrt(ox * ox + oy * oy + oz * oz)
        angle = rate * dt
        if angle > 0.0:
            kx, ky, kz = ox / rate, oy / rate, oz / rate
            c, sn = math.cos(angle), math.sin(angle)
            for v in self._stages:
                cx, cy, cz = ky * v[2] - kz * v[1], kz * v[0] - kx * v[2], kx * v[1] - ky * v[0]
                kd = (1.0 - c) * (kx * v[0] + ky * v[1] + kz * v[2])
                v[0], v[1], v[2] = (
                    v[0] * c - sn * cx + kd * kx,
                    v[1] * c - sn * cy + kd * ky,
                    v[2] * c - sn * cz + kd * kz,
                )

        # the accelerometer through the cascade, the same weight for every sample
        if accel_ok:
            self._t_accel = t
            self._accel_s += dt
            before = self._output()
            k = min(1.0, dt * s.stages / (s.tau_rest_s if self.at_rest else s.tau_s))
            x = a
            for v in self._stages:
                v[0] += k * (x[0] - v[0])
                v[1] += k * (x[1] - v[1])
                v[2] += k * (x[2] - v[2])
                x = v
            if s.bias_tau_motion_s > 0 and self._converged and not self.at_rest and rate < s.bias_motion_max_rate_rad_s:
                after = self._output()
                kb = 1.0 / s.bias_tau_motion_s  # the correction angle over this step, into the bias
                b[0] += kb * (before[1] * after[2] - before[2] * after[1])
                b[1] += kb * (before[2] * after[0] - before[0] * after[2])
                b[2] += kb * (before[0] * after[1] - before[1] * after[0])
        return self._predicted([ox, oy, oz]), [ox, oy, oz], self._reason(t, w)

    def _predicted(self, omega: list[float]) -> list[float]:
        """The output: the gravity direction turned on by the bias-corrected rate omega over delay_s (Rodrigues)."""
        u = self._output()
        ox, oy, oz = omega
        rate = math.sqrt(ox * ox + oy * oy + oz * oz)
        angle = rate * self.settings.delay_s
        if not angle > 0.0:
            return u
        kx, ky, kz = ox / rate, oy / rate, oz / rate
        c, sn = math.cos(angle), math.sin(angle)
        cx, cy, cz = ky * u[2] - kz * u[1], kz * u[0] - kx * u[2], kx * u[1] - ky * u[0]
        kd = (1.0 - c) * (kx * u[0] + ky * u[1] + kz * u[2])
        return [u[0] * c - sn * cx + kd * kx, u[1] * c - sn * cy + kd * ky, u[2] * c - sn * cz + kd * kz]

    def _output(self) -> list[float]:
        if self._stages is None:
            return [math.nan] * 3
        v = self._stages[-1]
        n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        return [v[0] / n, v[1] / n, v[2] / n] if n > 0 else [math.nan] * 3

    def _reason(self, t: float, w: list[float]) -> int:
        s = self.settings
        if max(abs(w[0]), abs(w[1]), abs(w[2])) >= s.gyro_range_rad_s:
            self._t_saturated = t
        if t - self._t_saturated < s.settle_s:
            return 2
        if not self._converged and self._accel_s >= s.settle_s:
            self._converged = True
        if not self._converged:
            return 3
        if t - self._t_accel > s.gyro_hold_s:
            return 4
        return 0
