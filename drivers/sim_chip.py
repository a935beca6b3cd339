"""The sim's chips: what the accelerometer and the gyro do to the true motion (the sensor error model).

The accelerometer is analog, like the paper's ADXL330 read through an ADC: the specific force
(already through the part's output RC filter) saturates at +/- ``range_g``, turns into the
sensor frame (mount), through the cross-axis coupling and the temperature drift, into volts
U = a + b f + noise, and is quantised by the ADC.

With ``gyro``, each sample also carries the angular rate on the chip's axes, through an MPU-6050-like
model: scale error, bias, bias random walk, white noise, saturation at the full scale.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tiltlink.config import SimSettings

__all__ = ["ChipModel", "NoiseCheckpoint"]


@dataclass(frozen=True)
class NoiseCheckpoint:
    """Where the chips' random streams were: ``ChipModel.rewind`` goes back there."""

    noise_state: dict
    gyro_state: dict
    gyro_walk_rad_s: np.ndarray


class ChipModel:
    """The accelerometer's and the gyro's errors, with the state of their noise streams and of the bias walk."""

    def __init__(
        self,
        settings: SimSettings,
        sample_rate_hz: float,
        tilt_to_sensor: np.ndarray,
        noise_rng: np.random.Generator,
        gyro_rng: np.random.Generator,
    ) -> None:
        self.settings = settings
        self.sample_rate_hz = sample_rate_hz
        self._tilt_to_sensor = tilt_to_sensor  # m_sensor = M^T m_tilt, with M's columns the chip axes in the tilt frame
        self._noise_rng = noise_rng
        self._gyro_rng = gyro_rng
        self._noise_sigma_v = self._noise_sigma_g() * np.abs(np.asarray(settings.gain))
        self._offset = np.asarray(settings.offset, dtype=np.float64)
        self._gain = np.asarray(settings.gain, dtype=np.float64)
        rail_a = self._quantise(self._offset - self._gain * settings.range_g)
        rail_b = self._quantise(self._offset + self._gain * settings.range_g)
        self.rail_low, self.rail_high = np.minimum(rail_a, rail_b), np.maximum(rail_a, rail_b)
        # Calibration-relevant imperfections (all off by default, so the default output is unchanged).
        (xy, xz, yz) = settings.misalignment
        undo = np.array([[1.0, xy, xz], [xy, 1.0, yz], [xz, yz, 1.0]])
        self._coupling = np.linalg.inv(undo) if any(settings.misalignment) else None
        self.temperature_on = settings.report_temp or any(
            any(v) for v in (settings.offset_temp_g, settings.offset_temp2_g, settings.gain_temp)
        )
        # The gyro: white noise sampled at rate_hz, the bias walk's step per sample (rad/s).
        self._gyro_sigma_rad_s = np.radians(settings.gyro_noise_density_deg_s) * np.sqrt(sample_rate_hz / 2)
        self._gyro_walk_step_rad_s = np.radians(settings.gyro_bias_walk_deg_s) / np.sqrt(sample_rate_hz)
        self._gyro_walk = np.zeros(3)  # the bias walk at the last sample generated, rad/s

    def accel_volts(self, force_tilt: np.ndarray, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The ADC's reading (volts, chip axes) of a specific force (g, tilt frame), and the chip temperature
        (deg C, None when no temperature term is on). Draws the next samples' noise: call in order."""
        s = self.settings
        force_tilt = np.clip(force_tilt, -s.range_g, s.range_g)
        force_sensor = force_tilt @ self._tilt_to_sensor.T
        if self._coupling is not None:  # the chip's cross-axis coupling: f_chip = T^-1 f
            force_sensor = force_sensor @ self._coupling.T
        temp_c = None
        if self.temperature_on:
            temp_c = self.temperature_c(t_s)
            dt = (temp_c - s.temp_ref_c)[:, None]
            drift_g = np.asarray(s.offset_temp_g) * dt + np.asarray(s.offset_temp2_g) * dt**2
            force_sensor = force_sensor * (1.0 + np.asarray(s.gain_temp) * dt) + drift_g
        u = self._offset + self._gain * force_sensor
        if s.noise_density_ug > 0:
            u = u + self._noise_rng.standard_normal((len(t_s), 3)) * self._noise_sigma_v
        return np.clip(self._quantise(u), self.rail_low, self.rail_high), temp_c

    def gyro_rad_s(self, rate_tilt_rad_s: np.ndarray) -> np.ndarray:
        """The gyro's reading, rad/s, chip axes: clip((1 + scale_error) w + bias + walk + noise, +/- range)."""
        s = self.settings
        rate_sensor = rate_tilt_rad_s @ self._tilt_to_sensor.T
        noise, walk = self._gyro_draws(len(rate_tilt_rad_s))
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

    def checkpoint(self) -> NoiseCheckpoint:
        """Where the noise streams and the bias walk are now."""
        return NoiseCheckpoint(
            self._noise_rng.bit_generator.state, self._gyro_rng.bit_generator.state, self._gyro_walk.copy()
        )

    def rewind(self, checkpoint: NoiseCheckpoint, used: int) -> None:
        """Back to ``checkpoint``, then on by ``used`` samples: as if only those had been generated since."""
        if self.settings.noise_density_ug > 0:
            self._noise_rng.bit_generator.state = checkpoint.noise_state
            if used > 0:
                self._noise_rng.standard_normal((used, 3))
        if self.settings.gyro:
            self._gyro_rng.bit_generator.state = checkpoint.gyro_state
            self._gyro_walk = checkpoint.gyro_walk_rad_s.copy()
            if used > 0:
                self._gyro_draws(used)

    def temperature_c(self, t_s: np.ndarray) -> np.ndarray:
        """The chip temperature: a linear ramp from temp_start_c to temp_end_c over temp_ramp_s, then a hold."""
        s = self.settings
        frac = np.clip(np.asarray(t_s, dtype=np.float64) / s.temp_ramp_s, 0.0, 1.0)
        return s.temp_start_c + (s.temp_end_c - s.temp_start_c) * frac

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
