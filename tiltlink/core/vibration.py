"""Vibration analysis at the sensor rate: a sliding-window FFT peak tracker and a VIBE-style level.

* ``PeakTracker`` finds the dominant vibration lines the way ArduPilot's in-flight FFT does
  (AP_GyroFFT): a Hann-windowed FFT over the last ``fft_length`` samples, every half window
  (50 % overlap, ArduPilot's FFT_WINDOW_OLAP default), the strongest local maxima of the power
  summed over the three axes inside [min_hz, max_hz] that stand ``snr_db`` above the band's
  median (the noise floor), each refined between bins by log-parabolic (Gaussian) interpolation,
  which is exact for a Gaussian peak and within a few % of a bin for a Hann-windowed line. The
  tracker works on the sampled signal, so a line above Nyquist is found where it aliases to.
* VIBE, ArduPilot's level (AP_InertialSensor::calc_vibration_and_clipping), runs in the kernel
  (tiltlink/core/filters.c, ``tl_vibe_step``): per axis, the sample minus a 5 Hz first-order
  low-pass of it (the "floor"), squared, smoothed by a 2 Hz first-order low-pass, square root: a
  high-passed RMS in m/s^2 like VIBE and MAVLink VIBRATION.

The tracker is streaming and split-invariant: frames fall on a fixed grid of sample counts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

STANDARD_GRAVITY_M_S2 = 9.80665
VIBE_FLOOR_HZ = 5.0  # ArduPilot AP_INERTIAL_SENSOR_ACCEL_VIBE_FLOOR_FILT_HZ
VIBE_SMOOTH_HZ = 2.0  # ArduPilot AP_INERTIAL_SENSOR_ACCEL_VIBE_FILT_HZ


@dataclass(frozen=True)
class Frames:
    """The tracker's analyses that completed inside one block.

    position (F,) int: index in the block of the first sample after the frame (its end);
    freq_hz (F, K): the K strongest lines, strongest first, NaN where fewer were found;
    amplitude_g (F, K): their amplitude (the sum over axes of a line's sine amplitude, in quadrature);
    floor_g (F,): the band's median bin amplitude (noise floor), g.
    """

    position: np.ndarray
    freq_hz: np.ndarray
    amplitude_g: np.ndarray
    floor_g: np.ndarray

    def __len__(self) -> int:
        return int(self.position.shape[0])


class PeakTracker:
    """Sliding-window FFT peak finder over (N, 3) blocks (see the module docstring)."""

    def __init__(
        self,
        sample_rate_hz: float,
        *,
        fft_length: int,
        peaks: int,
        min_hz: float,
        max_hz: float,
        snr_db: float,
        channels: int = 3,
    ) -> None:
        self.sample_rate_hz = float(sample_rate_hz)
        self.fft_length = int(fft_length)
        self.hop = self.fft_length // 2
        self.peaks = int(peaks)
        self.channels = channels
        self._window = periodic_hann(self.fft_length)
        self._amp_scale = 2.0 / self._window.sum()  # |X| of A sin at a bin centre is A sum(w) / 2
        freqs = np.fft.rfftfreq(self.fft_length, 1.0 / self.sample_rate_hz)
        band = (freqs >= min_hz) & (freqs <= min(max_hz, self.sample_rate_hz / 2))
        band[0] = band[-1] = False  # interpolation needs both neighbours
        self._band = np.flatnonzero(band)
        if self._band.size < 3:
            raise ValueError(f"tracker band [{min_hz}, {max_hz}] Hz holds fewer than 3 FFT bins")
        self._bin_hz = self.sample_rate_hz / self.fft_length
        self._threshold = 10.0 ** (snr_db / 10.0)
        self._buffer = np.zeros((0, channels))  # the last fft_length - 1 samples
        self._count = 0  # samples seen

    def reset(self) -> None:
        self._buffer = np.zeros((0, self.channels))
        self._count = 0

    def continue_from(self, other: PeakTracker) -> None:
        """Takes over another tracker's window and sample count (new settings, same stream)."""
        self._buffer, self._count = other._buffer.copy(), other._count

    def transform_buffer(self, matrix: ArrayLike) -> None:
        """A linear map of the channels of the window (a new mount trim: the samples as they would have been)."""
        if len(self._buffer):
            self._buffer = self._buffer @ np.asarray(matrix, dtype=np.float64).T

    def frame_positions(self, start_count: int, n: int) -> np.ndarray:
        """In-block positions of the frame ends for a block of n samples starting at sample count start_count."""
        first = max(self.fft_length, (start_count // self.hop + 1) * self.hop)
        first += (-first) % self.hop
        ends = np.arange(first, start_count + n + 1, self.hop, dtype=np.int64)
        return ends - start_count

    def process(self, block: ArrayLike) -> Frames:
        x = np.asarray(block, dtype=np.float64).reshape(-1, self.channels)
        n, start = x.shape[0], self._count
        positions = self.frame_positions(start, n)
        data = np.vstack([self._buffer, x]) if len(self._buffer) else x
        offset = len(self._buffer)  # data index of the block's first sample
        self._buffer = data[-(self.fft_length - 1) :].copy()
        self._count += n
        k = self.peaks
        if positions.size == 0:
            empty = np.zeros((0, k))
            return Frames(positions, empty, empty, np.zeros(0))
        windows = np.lib.stride_tricks.sliding_window_view(data, self.fft_length, axis=0)  # (L, channels, N)
        frames = windows[positions + offset - self.fft_length]
        frames = frames - frames.mean(axis=2, keepdims=True)
        spectrum = np.fft.rfft(frames * self._window, axis=2)
        power = np.sum(spectrum.real**2 + spectrum.imag**2, axis=1)  # (F, bins), summed over axes
        return self._peaks(positions, power)

    def _peaks(self, positions: np.ndarray, power: np.ndarray) -> Frames:
        band = self._band
        p = power[:, band]
        left, right = power[:, band - 1], power[:, band + 1]
        floor = np.median(p, axis=1)
        is_peak = (p > left) & (p >= right) & (p > self._threshold * floor[:, None])
        score = np.where(is_peak, p, 0.0)
        k = min(self.peaks, band.size)
        order = np.argsort(-score, axis=1)[:, :k]
        rows = np.arange(len(positions))[:, None]
        found = score[rows, order] > 0
        tiny = 1e-300
        lp, lc, lr = (np.log(np.maximum(a[rows, order], tiny)) for a in (left, p, right))
        curvature = lp - 2 * lc + lr
        with np.errstate(invalid="ignore", divide="ignore"):
            delta = np.where(curvature < 0, 0.5 * (lp - lr) / curvature, 0.0)
        delta = np.clip(delta, -0.5, 0.5)
        freq = (band[order] + delta) * self._bin_hz
        amp = np.sqrt(p[rows, order]) * self._amp_scale
        freq_out = np.full((len(positions), self.peaks), np.nan)
        amp_out = np.zeros((len(positions), self.peaks))
        freq_out[:, :k] = np.where(found, freq, np.nan)
        amp_out[:, :k] = np.where(found, amp, 0.0)
        return Frames(positions, freq_out, amp_out, np.sqrt(floor) * self._amp_scale)


def periodic_hann(length: int) -> np.ndarray:
    """scipy.signal.get_window("hann", length): the symmetric Hann window of length + 1 without its last point."""
    fac = np.linspace(-np.pi, np.pi, length + 1)
    w = np.zeros(length + 1)
    for k, a in enumerate((0.5, 0.5)):  # scipy's general_cosine
        w += a * np.cos(k * fac)
    return w[:-1]


def alias_hz(freq_hz: ArrayLike, sample_rate_hz: float) -> np.ndarray:
    """Where a frequency lands after sampling at sample_rate_hz, in [0, fs/2]."""
    f = np.asarray(freq_hz, dtype=np.float64)
    return np.abs(f - sample_rate_hz * np.round(f / sample_rate_hz))


@dataclass
class VibrationReport:
    """What the vibration analysis says after the last sample: for logs, `watch` and MAVLink VIBRATION."""

    level_m_s2: np.ndarray  # (3,) VIBE per tilt-frame axis (x, y, z), m/s^2, before any filter
    freq_hz: np.ndarray  # (K,) tracked lines, strongest first, NaN where none
    amplitude_g: np.ndarray  # (K,)
    clip_count: np.ndarray  # (3,) int: samples at or beyond the rails on each sensor axis, since start
    clip_total: int  # samples with any axis clipped, since start (MAVLink VIBRATION clipping_0)
    cutoff_hz: float  # the low-pass cutoff in use
    delay_s: float  # the filter chain's group delay at DC in use


__all__ = [
    "STANDARD_GRAVITY_M_S2",
    "VIBE_FLOOR_HZ",
    "VIBE_SMOOTH_HZ",
    "Frames",
    "PeakTracker",
    "VibrationReport",
    "alias_hz",
    "periodic_hann",
]
