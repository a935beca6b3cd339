"""The gyro's zero-rate bias at rest (issue 19 item 3): the mean rate over a still window. PURE.

A gyro at rest reads its bias plus noise (and the Earth's rate, 15 deg/h, below the bias of any
MEMS gyro). The bias is the mean of each axis over the window; its standard uncertainty comes
from batch means (the window cut into ``batches`` equal parts: u = std(batch means) / sqrt(K)),
which holds for noise that is not white (the chip's DLPF, a slow bias drift), where the plain
std / sqrt(N) would claim too much. The window is refused when the sensor moved: the spread of
the normalised specific force or of the rate beyond a limit. A steady turn about gravity moves
neither the accelerometer nor the rate's spread; it is refused only when the mean is beyond
``max_bias_deg_s`` (the MPU-6050's zero-rate output tolerance is +-20 deg/s).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike


@dataclass(frozen=True)
class GyroBiasLimits:
    max_accel_std_g: float = 0.01  # per-axis std of the normalised specific force over the window, g
    max_gyro_std_deg_s: float = 1.0  # per-axis std of the rate over the window, deg/s
    max_bias_deg_s: float = 20.0  # a mean rate beyond this on any axis is a turn, not a bias, deg/s
    min_samples: int = 100
    batches: int = 10  # for the uncertainty (batch means)


@dataclass(frozen=True)
class GyroBiasResult:
    """The bias (rad/s, chip axes) with its standard uncertainty, what the window showed, and the verdict."""

    bias_rad_s: np.ndarray  # (3,)
    uncertainty_rad_s: np.ndarray  # (3,) standard uncertainty of the bias
    gyro_std_rad_s: np.ndarray  # (3,) spread of the rate over the window (the noise at rest)
    accel_std_g: np.ndarray  # (3,) spread of the normalised specific force
    samples: int
    duration_s: float
    refusals: tuple[str, ...] = ()


def fit_gyro_bias(
    gyro_rad_s: ArrayLike, m_g: ArrayLike, t_s: ArrayLike, limits: GyroBiasLimits = GyroBiasLimits()
) -> GyroBiasResult:
    """Bias = mean gyro rate over the window; gyro (N, 3) rad/s chip axes, m (N, 3) normalised specific force, g."""
    w = np.asarray(gyro_rad_s, dtype=np.float64).reshape(-1, 3)
    m = np.asarray(m_g, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    if not (w.shape[0] == m.shape[0] == t.shape[0]):
        raise ValueError(f"fit_gyro_bias: {w.shape[0]} rates, {m.shape[0]} accelerations, {t.shape[0]} times")
    n = w.shape[0]
    refusals = []
    finite = np.isfinite(w).all(axis=1) & np.isfinite(m).all(axis=1)
    if not finite.all():
        refusals.append(f"{int(np.sum(~finite))} of {n} samples are not finite (a gyro or accelerometer fault)")
        w, m, t = w[finite], m[finite], t[finite]
        n = w.shape[0]
    if n < max(limits.min_samples, 2 * limits.batches):
        nan3 = np.full(3, np.nan)
        return GyroBiasResult(
            nan3, nan3, nan3, nan3, n, 0.0, (*refusals, f"{n} samples: at least {limits.min_samples} needed")
        )
    bias = w.mean(axis=0)
    k = limits.batches
    usable = n - n % k
    batch_means = w[:usable].reshape(k, -1, 3).mean(axis=1)
    uncertainty = np.maximum(batch_means.std(axis=0, ddof=1) / np.sqrt(k), w.std(axis=0, ddof=1) / np.sqrt(n))
    gyro_std = w.std(axis=0)
    accel_std = m.std(axis=0)
    duration_s = float(t[-1] - t[0]) if n > 1 else 0.0
    axes = "xyz"
    for i in range(3):
        if accel_std[i] > limits.max_accel_std_g:
            refusals.append(
                f"the sensor moved: the specific force on {axes[i]} spreads {accel_std[i]:.4f} g "
                f"(> {limits.max_accel_std_g:g} g); keep it still"
            )
        spread = np.degrees(gyro_std[i])
        if spread > limits.max_gyro_std_deg_s:
            refusals.append(
                f"the sensor moved: the rate about {axes[i]} spreads {spread:.3f} deg/s "
                f"(> {limits.max_gyro_std_deg_s:g} deg/s); keep it still"
            )
    for i in range(3):  # after the spreads: a window that moved is told as such first
        mean = np.degrees(bias[i])
        if abs(mean) > limits.max_bias_deg_s:
            refusals.append(
                f"the mean rate about {axes[i]} is {mean:+.2f} deg/s (beyond {limits.max_bias_deg_s:g} deg/s): "
                "a turn, not a bias; keep it still"
            )
    return GyroBiasResult(bias, uncertainty, gyro_std, accel_std, n, duration_s, tuple(refusals))


__all__ = [
    "GyroBiasLimits",
    "GyroBiasResult",
    "fit_gyro_bias",
]
