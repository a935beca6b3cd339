"""The accuracy part's two baselines: raw per-sample ahrs Tilt (a) and the obvious filtered script (b)."""

from __future__ import annotations

import numpy as np
from scipy import signal

from tiltlink.core import tilt

BASELINE_GATE = 0.05  # baseline (b): |a| within 1 +/- 5 %
BASELINE_CUTOFF_HZ = 5.0
BASELINE_ORDER = 2


def ahrs_gravity(m_tilt: np.ndarray) -> np.ndarray:
    """Baseline (a): ahrs.filters.Tilt per sample; its (roll, pitch) back to a gravity direction.

    ahrs's roll is docs/design.md §5's roll; its pitch is the negative of §5's (checked on known attitudes).
    """
    from ahrs.filters import Tilt

    angles = Tilt(acc=m_tilt, representation="angles").Q  # (N, 3) roll, pitch, yaw in radians
    return tilt.gravity_from_roll_pitch(angles[:, 0], -angles[:, 1])


def script_baseline(m_tilt: np.ndarray, fs: float, at: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Baseline (b): butter(2, 5 Hz) + lfilter, atan2 roll and pitch, |a| within ±5 % of 1 g."""
    b, a = signal.butter(BASELINE_ORDER, BASELINE_CUTOFF_HZ, fs=fs)
    f = signal.lfilter(b, a, m_tilt, axis=0)[at]
    roll = np.arctan2(f[:, 1], f[:, 2])
    pitch = np.arctan2(f[:, 0], np.hypot(f[:, 1], f[:, 2]))
    norm = np.linalg.norm(f, axis=1)
    return tilt.gravity_from_roll_pitch(roll, pitch), np.abs(norm - 1.0) < BASELINE_GATE


__all__ = ["BASELINE_CUTOFF_HZ", "BASELINE_GATE", "BASELINE_ORDER", "ahrs_gravity", "script_baseline"]
