"""The reference rate estimator: filterpy's KalmanFilter, one predict/update per tick (the definition).

A constant-velocity model on m (state: m and dm/dt, 6 values), run at the output rate: predicted
every tick, updated only with valid ticks. The body rate perpendicular to gravity follows from m
and dm/dt (tilt.perpendicular_rate).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from tiltlink.config import RatesSettings

if TYPE_CHECKING:
    from filterpy.kalman import KalmanFilter
from reference.tilt import perpendicular_rate, tilt_to_frd

_DT_TOLERANCE_S = 1e-9  # a dt this close to the previous one reuses its F and Q


def _model(settings: RatesSettings, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The 6-state F and Q for a tick interval dt (state order mx, my, mz, vx, vy, vz)."""
    from filterpy.common import Q_discrete_white_noise  # filterpy imports scipy.stats: ~1 s, the definition only

    f1 = np.array([[1.0, dt], [0.0, 1.0]])
    q1 = Q_discrete_white_noise(dim=2, dt=dt, var=settings.process_noise**2)
    eye = np.eye(3)
    f = np.block([[f1[0, 0] * eye, f1[0, 1] * eye], [f1[1, 0] * eye, f1[1, 1] * eye]])
    q = np.block([[q1[0, 0] * eye, q1[0, 1] * eye], [q1[1, 0] * eye, q1[1, 1] * eye]])
    return f, q


def axis_q(settings: RatesSettings, dt: float) -> tuple[float, float, float]:
    """Per-axis (q11, q12, q22) of Q_discrete_white_noise(dim=2, dt, var=process_noise^2): its arithmetic, same bits.

    filterpy builds [[.25 dt^4, .5 dt^3], [.5 dt^3, dt^2]] and multiplies by var (tests/test_rates.py compares).
    """
    var = settings.process_noise**2
    return 0.25 * dt**4 * var, 0.5 * dt**3 * var, dt**2 * var


def _new_filter(settings: RatesSettings) -> KalmanFilter:
    from filterpy.kalman import KalmanFilter

    kf = KalmanFilter(dim_x=6, dim_z=3)
    kf.H = np.hstack([np.eye(3), np.zeros((3, 3))])
    kf.R = np.eye(3) * settings.measurement_noise**2
    return kf


def _rates(m: np.ndarray, dm: np.ndarray) -> np.ndarray:
    """FRD body rates perpendicular to gravity from m and dm/dt (one tick (3,) or (K, 3) rows)."""
    return tilt_to_frd(perpendicular_rate(m, dm))


def _rates_rows(m: np.ndarray, dm: np.ndarray, have: np.ndarray) -> np.ndarray:
    """_rates on (3, K) rows of m and dm/dt as (K, 3) FRD rates; 0 where ``have`` is False. The same bits."""
    cross = np.empty_like(m)
    np.subtract(dm[1] * m[2], dm[2] * m[1], out=cross[0])
    np.subtract(dm[2] * m[0], dm[0] * m[2], out=cross[1])
    np.subtract(dm[0] * m[1], dm[1] * m[0], out=cross[2])
    n2 = m[0] * m[0] + m[1] * m[1] + m[2] * m[2]
    cross /= np.where(n2 > 0, n2, 1.0)
    rates = np.empty((m.shape[1], 3))
    rates[:, 0] = cross[0]
    np.multiply(cross[1], -1.0, out=rates[:, 1])  # tilt_to_frd's product (not a negation: NaN signs)
    np.multiply(cross[2], -1.0, out=rates[:, 2])
    if not have.all():
        rates[~have] = 0.0
    return rates


class FilterpyRateEstimator:
    """The definition: filterpy's KalmanFilter, one predict/update per tick (slow: tens of µs a tick)."""

    def __init__(self, settings: RatesSettings) -> None:
        self.settings = settings
        self._kf = _new_filter(settings)
        self._dt: float | None = None
        self._started = False

    def reset(self) -> None:
        self._started = False

    def _set_dt(self, dt: float) -> None:
        if self._dt is not None and abs(dt - self._dt) < _DT_TOLERANCE_S:
            return
        self._dt = dt
        self._kf.F, self._kf.Q = _model(self.settings, dt)

    def transform_state(self, matrix: np.ndarray) -> None:
        """A linear map of the tilt frame (a new mount trim): as if the mapped m had been filtered."""
        a = np.asarray(matrix, dtype=np.float64)
        if self._started:
            self._kf.x = np.concatenate([a @ self._kf.x[:3].reshape(3), a @ self._kf.x[3:].reshape(3)])

    def update(self, dt_s: np.ndarray, m_tilt: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """Runs the filter over K ticks; returns (K, 3) body rates perpendicular to gravity, FRD, rad/s."""
        k = len(valid)
        rates = np.zeros((k, 3))
        kf = self._kf
        for i in range(k):
            if not self._started:
                if not valid[i]:
                    continue
                kf.x = np.concatenate([m_tilt[i], np.zeros(3)])
                kf.P = np.diag([self.settings.measurement_noise**2] * 3 + [1.0] * 3)
                self._started = True
                continue
            if dt_s[i] > 0:
                self._set_dt(float(dt_s[i]))
                kf.predict()
            if valid[i]:
                kf.update(m_tilt[i])
            m_est, dm_est = kf.x[:3], kf.x[3:]
            rates[i] = _rates(m_est, dm_est)
        return rates
