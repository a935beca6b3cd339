"""ATTITUDE rollspeed/pitchspeed from the filtered gravity direction (SPEC §6).

A Kalman filter with a constant-velocity model on m (state: m and dm/dt, 6 values), run at the
output rate: predicted every tick, updated only with valid ticks. The body rate perpendicular to
gravity follows from m and dm/dt (tilt.perpendicular_rate).

The model is a filterpy ``KalmanFilter`` (F from dt, Q from ``Q_discrete_white_noise``, H, R);
``FilterpyRateEstimator`` runs it one tick at a time through filterpy and is the definition.
``RateEstimator`` runs the same predict/update equations on whole blocks of ticks:

* F, Q, H, R and the initial P are the same 2 x 2 block on each axis, so the 6-state filter is
  three identical 2-state filters (m_i, dm_i/dt) sharing one covariance P;
* P and the gain K depend only on dt and on which ticks are valid, never on the data. After a
  few valid ticks at the same dt, P reaches its fixed point (the discrete Riccati solution) and
  K is constant; a run of such ticks is then the linear time-invariant recursion
  x_k = (I - K H) F x_(k-1) + K z_k, computed by ``scipy.signal.lfilter`` over the whole run;
* ticks off the fixed point (start, after invalid ticks, a new dt) take the same equations one
  tick at a time (Joseph-form update, as filterpy does).

A test checks that both give the same rates tick by tick (to ~1e-12) over random valid/invalid
patterns and block splits.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from tiltlink import kernels
from tiltlink.config import RatesSettings

if TYPE_CHECKING:
    from filterpy.kalman import KalmanFilter
from tiltlink.tilt import perpendicular_rate, tilt_to_frd

_DT_TOLERANCE_S = 1e-9  # a dt this close to the previous one reuses its F and Q
_STEADY_RTOL = 1e-13  # P is at its fixed point when one valid tick changes it less than this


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
    """tilt_to_frd(perpendicular_rate(m, dm)) for (K, 3) rows, without np.cross's per-call overhead.

    The same products and differences as np.cross, so the same bits (a test checks it).
    """
    if m.ndim == 1:
        return tilt_to_frd(perpendicular_rate(m, dm))
    cross = np.empty_like(m)
    cross[:, 0] = dm[:, 1] * m[:, 2] - dm[:, 2] * m[:, 1]
    cross[:, 1] = dm[:, 2] * m[:, 0] - dm[:, 0] * m[:, 2]
    cross[:, 2] = dm[:, 0] * m[:, 1] - dm[:, 1] * m[:, 0]
    n2 = np.sum(m * m, axis=-1, keepdims=True)
    return tilt_to_frd(cross / np.where(n2 > 0, n2, 1.0))


class RateEstimator:
    """The CV Kalman filter on m over blocks of ticks; equal to FilterpyRateEstimator tick by tick."""

    def __init__(self, settings: RatesSettings) -> None:
        self.settings = settings
        self._r2 = float(settings.measurement_noise**2)  # R = I r^2 (as _new_filter sets it)
        self._dt: float | None = None
        self._f12 = 0.0  # F = [[1, dt], [0, 1]] per axis
        self._q = (0.0, 0.0, 0.0)  # per-axis Q: (q11, q12, q22)
        self._started = False
        self._m = [0.0, 0.0, 0.0]  # per-axis state (m, dm/dt), plain floats
        self._v = [0.0, 0.0, 0.0]
        self._p = (0.0, 0.0, 0.0)  # per-axis P: (p11, p12, p22), the same on each axis
        self._steady: tuple[float, float] | None = None  # (k1, k2) once P is at its fixed point
        self._run_state: tuple[np.ndarray, np.ndarray] | None = None  # lfilter state inside a steady run
        self.steady_ticks = 0  # diagnostics: ticks computed on the fixed-point (lfilter) path

    def reset(self) -> None:
        self._started = False
        self._steady = None
        self._run_state = None

    def transform_state(self, matrix: np.ndarray) -> None:
        """A linear map of the tilt frame (a new mount trim, R_new @ R_old.T): as if the mapped m had been filtered.

        F, Q, H, R and P are the same 2 x 2 block on every axis, so mapping m and dm/dt (and a steady
        run's lfilter state, the same recursion on each column) is the filter of the mapped ticks:
        the rates do not see the trim as a step (issue 8: lag compensation predicts with them).
        """
        a = np.asarray(matrix, dtype=np.float64)
        self._m = (a @ np.asarray(self._m)).tolist()
        self._v = (a @ np.asarray(self._v)).tolist()
        if self._run_state is not None:
            w_prev, zi = self._run_state
            w = np.concatenate([a @ w_prev[:3], a @ w_prev[3:]])
            z = np.hstack([zi[:, :3] @ a.T, zi[:, 3:] @ a.T])
            self._run_state = (w, z)

    def _set_dt(self, dt: float) -> None:
        if self._dt is not None and abs(dt - self._dt) < _DT_TOLERANCE_S:
            return
        self._dt = dt
        self._f12 = dt
        self._q = axis_q(self.settings, dt)
        self._steady = None

    def update(self, dt_s: np.ndarray, m_tilt: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """Runs the filter over K ticks; returns (K, 3) body rates perpendicular to gravity, FRD, rad/s.

        The rotation about gravity is not observable from an accelerometer and is not included.
        """
        dt_s = np.asarray(dt_s, dtype=np.float64)
        m_tilt = np.asarray(m_tilt, dtype=np.float64)
        valid = np.asarray(valid, dtype=bool)
        k = len(valid)
        if k == 1 and self._run_state is not None and self._steady is not None and valid[0]:
            dt = float(dt_s[0])
            if dt > 0 and abs(dt - self._dt) < _DT_TOLERANCE_S:  # what _steady_run_end accepts
                return self._steady_tick(m_tilt[0].tolist())
        m_out = np.zeros((k, 3))
        v_out = np.zeros((k, 3))
        have = np.zeros(k, dtype=bool)
        dt_list, valid_list = dt_s.tolist(), valid.tolist()  # plain floats: cheap to index tick by tick
        stepped: list[int] = []
        stepped_m: list[list[float]] = []
        stepped_v: list[list[float]] = []
        i = 0
        while i < k:
            if not self._started:
                if valid_list[i]:
                    self._m = m_tilt[i].tolist()
                    self._v = [0.0, 0.0, 0.0]
                    self._p = (self._r2, 0.0, 1.0)
                    self._steady = None
                    self._run_state = None
                    self._started = True
                i += 1
                continue
            if not valid_list[i]:  # a run of invalid ticks: prediction only, x = F x
                end = self._invalid_run_end(valid, i)
                self._predict_run(dt_s[i:end], m_out[i:end], v_out[i:end])
                have[i:end] = True
                i = end
                continue
            if self._steady is not None:
                end = self._steady_run_end(dt_s, valid, i)
                if end > i:
                    self._steady_run(m_tilt[i:end], m_out[i:end], v_out[i:end])
                    have[i:end] = True
                    self.steady_ticks += end - i
                    if end < k:
                        self._run_state = None  # the run ends inside this block
                    i = end
                    continue
            self._step(dt_list[i], m_tilt[i].tolist(), valid_list[i])
            stepped.append(i)
            stepped_m.append(self._m)
            stepped_v.append(self._v)
            i += 1
        if stepped:
            m_out[stepped] = stepped_m
            v_out[stepped] = stepped_v
            have[stepped] = True
        rates = np.zeros((k, 3))
        if have.any():
            rates[have] = _rates(m_out[have], v_out[have])
        return rates

    # ------------------------------------------------------------------ the two paths

    def _steady_run_end(self, dt_s: np.ndarray, valid: np.ndarray, i: int) -> int:
        """End of the run of ticks from i that are valid with the current dt (P stays at its fixed point)."""
        ok = valid[i:] & (dt_s[i:] > 0) & (np.abs(dt_s[i:] - self._dt) < _DT_TOLERANCE_S)
        bad = np.flatnonzero(~ok)
        return i + int(bad[0]) if bad.size else len(valid)

    @staticmethod
    def _invalid_run_end(valid: np.ndarray, i: int) -> int:
        good = np.flatnonzero(valid[i:])
        return i + int(good[0]) if good.size else len(valid)

    def _predict_run(self, dt_s: np.ndarray, m_out: np.ndarray, v_out: np.ndarray) -> None:
        """``_step(dt, z, False)`` over a run of invalid ticks, the same bits: m_k = m_(k-1) + dt_k v, v fixed.

        m is an accumulate (np.cumsum adds strictly left to right, as the loop does); P takes the
        predict equations tick by tick on plain floats (data-independent, a few hundred ns a tick).
        """
        self._run_state = None
        self._steady = None
        v = self._v
        steps = np.where(dt_s > 0, dt_s, 0.0)
        acc = np.empty((len(dt_s) + 1, 3))
        acc[0] = self._m
        np.multiply(steps[:, None], np.asarray(v)[None, :], out=acc[1:])
        np.cumsum(acc, axis=0, out=acc)
        m_out[:] = acc[1:]
        v_out[:] = v
        p = self._p
        for dt in dt_s.tolist():
            if dt > 0:
                p = self._predict_p(dt, p)
        self._p = p
        self._m = acc[-1].tolist()

    def _predict_p(self, dt: float, p: tuple[float, float, float]) -> tuple[float, float, float]:
        """P = F P F' + Q for a tick interval dt > 0, per axis (p11, p12, p22), plain floats."""
        self._set_dt(dt)
        f12 = self._f12
        q11, q12, q22 = self._q
        p11, p12, p22 = p
        fp11, fp12 = p11 + f12 * p12, p12 + f12 * p22
        return fp11 + fp12 * f12 + q11, fp12 + q12, p22 + q22

    def _step(self, dt: float, z: list[float], valid: bool) -> None:
        """One tick of filterpy's predict() and update() on the per-axis 2-state filter (plain floats)."""
        self._run_state = None
        p11, p12, p22 = self._p
        before = self._p
        m, v = self._m, self._v
        predicted = dt > 0
        if predicted:
            p11, p12, p22 = self._predict_p(dt, (p11, p12, p22))  # P = F P F' + Q; x = F x
            f12 = self._f12
            m = [m[0] + f12 * v[0], m[1] + f12 * v[1], m[2] + f12 * v[2]]
        if valid:
            r2 = self._r2
            s = p11 + r2
            k1, k2 = p11 / s, p12 / s
            y = (z[0] - m[0], z[1] - m[1], z[2] - m[2])
            m = [m[0] + k1 * y[0], m[1] + k1 * y[1], m[2] + k1 * y[2]]
            v = [v[0] + k2 * y[0], v[1] + k2 * y[1], v[2] + k2 * y[2]]
            # Joseph form: P = (I - K H) P (I - K H)' + K R K'
            a11, a21 = 1.0 - k1, -k2
            t11, t12 = a11 * p11, a11 * p12
            t21, t22 = a21 * p11 + p12, a21 * p12 + p22
            p11, p12, p22 = t11 * a11 + k1 * r2 * k1, t11 * a21 + t12 + k1 * r2 * k2, t21 * a21 + t22 + k2 * r2 * k2
            self._p = (p11, p12, p22)
            if predicted and self._steady is None:
                b11, b12, b22 = before  # P at its fixed point: one tick moved it < _STEADY_RTOL
                tol = _STEADY_RTOL * max(abs(p11), abs(p12), abs(p22))
                if abs(p11 - b11) <= tol and abs(p12 - b12) <= tol and abs(p22 - b22) <= tol:
                    self._steady = (k1, k2)
        else:
            self._p = (p11, p12, p22)
            self._steady = None
        self._m, self._v = m, v

    def _steady_tick(self, z: list[float]) -> np.ndarray:
        """One valid tick inside a steady run (the streaming case: a tick per block), as plain floats.

        The arithmetic of ``_steady_run`` on one row, operation for operation: w = K z, the 2-tap
        FIR on w, then lfilter's transposed direct form II step (y = z0 + u; z0 = z1 + 0 u - d1 y;
        z1 = 0 u - d2 y), and ``_rates``. The same bits (a test compares both paths); ~5x cheaper.
        """
        k1, k2 = self._steady
        dt = self._f12
        a11, a12, a21, a22 = 1.0 - k1, (1.0 - k1) * dt, -k2, 1.0 - k2 * dt
        d1, d2 = -(a11 + a22), a11 * a22 - a12 * a21
        w_prev, zi = self._run_state
        p = w_prev.tolist()
        s0, s1 = zi.tolist()
        w = [k1 * z[0], k1 * z[1], k1 * z[2], k2 * z[0], k2 * z[1], k2 * z[2]]
        u = [w[j] - a22 * p[j] + a12 * p[j + 3] for j in range(3)]
        u += [w[j + 3] + a21 * p[j] - a11 * p[j + 3] for j in range(3)]
        y = [s0[j] + 1.0 * u[j] for j in range(6)]
        n0 = [s1[j] + u[j] * 0.0 - y[j] * d1 for j in range(6)]
        n1 = [u[j] * 0.0 - y[j] * d2 for j in range(6)]
        self._run_state = (np.array(w), np.array([n0, n1]))
        self.steady_ticks += 1
        m, dm = y[:3], y[3:]
        self._m, self._v = m, dm
        cross = (dm[1] * m[2] - dm[2] * m[1], dm[2] * m[0] - dm[0] * m[2], dm[0] * m[1] - dm[1] * m[0])
        n2 = m[0] * m[0] + m[1] * m[1] + m[2] * m[2]
        n2 = n2 if n2 > 0 else 1.0
        return np.array([[cross[0] / n2 * 1.0, cross[1] / n2 * -1.0, cross[2] / n2 * -1.0]])

    def _steady_run(self, z: np.ndarray, m_out: np.ndarray, v_out: np.ndarray) -> None:
        """x_k = A x_(k-1) + K z_k with A = (I - K H) F, over a run of valid ticks (one lfilter call).

        Per axis, X(z) = adj(I - A z^-1) W(z) / det(I - A z^-1) with w_k = K z_k (plus A x_prev on the
        run's first tick): a 2-tap FIR on w, then the 2-pole recursion 1/det. Both carry their state
        across blocks, so any split of a run gives bit-identical ticks.
        """
        k1, k2 = self._steady
        dt = self._f12
        a11, a12, a21, a22 = 1.0 - k1, (1.0 - k1) * dt, -k2, 1.0 - k2 * dt
        w = np.empty((z.shape[0], 6))
        w[:, :3] = k1 * z
        w[:, 3:] = k2 * z
        if self._run_state is None:  # the run starts: the state carried in enters as A x_prev
            m, v = np.asarray(self._m), np.asarray(self._v)
            w[0, :3] += a11 * m + a12 * v
            w[0, 3:] += a21 * m + a22 * v
            w_prev, zi = np.zeros(6), np.zeros((2, 6))
        else:
            w_prev, zi = self._run_state
        prev = np.vstack([w_prev, w[:-1]])
        u = np.empty((6, w.shape[0]))  # a row per state: lfilter runs along contiguous memory (same bits)
        u[:3] = (w[:, :3] - a22 * prev[:, :3] + a12 * prev[:, 3:]).T
        u[3:] = (w[:, 3:] + a21 * prev[:, :3] - a11 * prev[:, 3:]).T
        den = [1.0, -(a11 + a22), a11 * a22 - a12 * a21]
        yt, zf = kernels.lfilter(np.array([1.0]), np.array(den), u, -1, np.ascontiguousarray(zi.T))
        y = yt.T
        self._run_state = (w[-1].copy(), np.ascontiguousarray(zf.T))
        m_out[:] = y[:, :3]
        v_out[:] = y[:, 3:]
        self._m = y[-1, :3].tolist()
        self._v = y[-1, 3:].tolist()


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

    def update(self, dt_s: np.ndarray, m_tilt: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """Same contract as RateEstimator.update."""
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
