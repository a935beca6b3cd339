"""scipy.signal's filter loops and designs (the public functions), for the reference pipeline."""

from __future__ import annotations

import numpy as np
from scipy import signal


def sosfilt_inplace(sos: np.ndarray, rows: np.ndarray, zi: np.ndarray) -> None:
    """Filters (channels, N) ``rows`` in place along the samples; ``zi`` (channels, sections, 2) is updated."""
    y, zf = signal.sosfilt(sos, rows, axis=-1, zi=zi.transpose(1, 0, 2))
    rows[:] = y
    zi[:] = zf.transpose(1, 0, 2)


def lfilter(b: np.ndarray, a: np.ndarray, x: np.ndarray, axis: int, zi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return signal.lfilter(b, a, x, axis=axis, zi=zi)


def butter_lowpass_sos(order: int, cutoff_hz: float, sample_rate_hz: float) -> np.ndarray:
    return signal.butter(order, cutoff_hz, btype="low", output="sos", fs=sample_rate_hz)


def sosfilt_zi(sos: np.ndarray) -> np.ndarray:
    return signal.sosfilt_zi(sos)
