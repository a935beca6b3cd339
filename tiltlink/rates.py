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

import bisect
from typing import TYPE_CHECKING

import numpy as np

from tiltlink import kernels
from tiltlink.config import RatesSettings

if TYPE_CHECKING:
    from filterpy.kalman import KalmanFilter
from tiltlink.tilt import perpendicular_rate, tilt_to_frd

_DT_TOLERANCE_S = 1e-9  # a dt this close to the previous one reuses its F and Q
_STEADY_RTOL = 1e-13  # P is at its fixed point when one valid tick changes it less than this
_SCHEDULE_MAX = 10_000  # ticks of a cached gain schedule (P converges in tens)
_FIXED_POINT_TICKS = 200  # at most this many more ticks to where P repeats exactly
_TRAJECTORY_MAX = 2048  # cached covariances per start of a reject run
_ONE = np.array([1.0])
_SCHEDULE_CACHE = 512  # cached schedules and reject-run covariances (cleared when full)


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


def _settled(before: tuple[float, float, float], after: tuple[float, float, float]) -> bool:
    """P at its fixed point: one valid tick moved each element by less than _STEADY_RTOL of the largest."""
    tol = _STEADY_RTOL * max(abs(after[0]), abs(after[1]), abs(after[2]))
    return abs(after[0] - before[0]) <= tol and abs(after[1] - before[1]) <= tol and abs(after[2] - before[2]) <= tol


def _rate_one(m: list[float], dm: list[float]) -> list[float]:
    """_rates_rows for one tick on plain floats, as [x, y, z]: the same operations, the same bits."""
    cross = (dm[1] * m[2] - dm[2] * m[1], dm[2] * m[0] - dm[0] * m[2], dm[0] * m[1] - dm[1] * m[0])
    n2 = m[0] * m[0] + m[1] * m[1] + m[2] * m[2]
    n2 = n2 if n2 > 0 else 1.0
    return [cross[0] / n2, cross[1] / n2 * -1.0, cross[2] / n2 * -1.0]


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
        # P depends only on P before and the tick intervals: cached covariance and gain trajectories
        self._schedules: dict[tuple, tuple] = {}  # (P, dt) -> _gain_schedule's result
        self._fixed: dict[float, tuple] = {}  # dt -> _fixed_point's result
        self._predictions: dict[tuple, list] = {}  # (P, dt) -> P after 0, 1, 2, ... predictions (reject runs)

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
            w_prev, zi = (np.asarray(x, dtype=np.float64) for x in self._run_state)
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
                return np.array([self._steady_tick(m_tilt[0].tolist())])
        z_rows = np.ascontiguousarray(m_tilt.T)  # (3, K): numpy's loops along the ticks, not along 3 columns
        m_out = np.zeros((3, k))
        v_out = np.zeros((3, k))
        have = np.ones(k, dtype=bool)
        run_ends: dict[float, tuple[int, list[int]]] = {}  # _steady_run_end's ticks off each dt, per block
        stepped: list[int] = []
        stepped_m: list[list[float]] = []
        stepped_v: list[list[float]] = []
        edges = np.flatnonzero(valid[1:] != valid[:-1]) + 1
        bounds = [0, *edges.tolist(), k]
        for start, stop in zip(bounds[:-1], bounds[1:]):  # runs of all-valid or all-invalid ticks
            is_valid = bool(valid[start])
            i = start
            dts: list[float] | None = None  # this run's dt as plain floats, when ticks are stepped one by one
            if not self._started:
                if not is_valid:
                    have[start:stop] = False
                    continue
                self._m = z_rows[:, i].tolist()
                self._v = [0.0, 0.0, 0.0]
                self._p = (self._r2, 0.0, 1.0)
                self._steady = None
                self._run_state = None
                self._started = True
                have[i] = False
                i += 1
            if not is_valid:  # prediction only, x = F x
                self._predict_run(dt_s[start:stop], m_out[:, start:stop], v_out[:, start:stop])
                continue
            while i < stop:
                if self._steady is not None:
                    end = self._steady_run_end(dt_s, i, stop, run_ends)
                    if end > i:
                        self._steady_run(z_rows[:, i:end], m_out[:, i:end], v_out[:, i:end])
                        self.steady_ticks += end - i
                        if end < k:
                            self._run_state = None  # the run ends inside this block
                        i = end
                        continue
                if dts is None:
                    dts = dt_s[start:stop].tolist()
                dt = dts[i - start]
                if dt > 0:
                    self._set_dt(dt)
                    # valid ticks at this dt: one gain schedule (host-stamped ticks change dt at every tick)
                    following = (
                        i + 1 < stop and dts[i + 1 - start] > 0 and abs(dts[i + 1 - start] - self._dt) < _DT_TOLERANCE_S
                    )
                    end = self._steady_run_end(dt_s, i, stop, run_ends) if following else i + 1
                    done = self._recover(z_rows, i, end, stepped_m, stepped_v)
                    stepped.extend(range(i, i + done))
                    i += done
                    continue
                self._step(dt, z_rows[:, i].tolist(), True)
                stepped.append(i)
                stepped_m.append(self._m)
                stepped_v.append(self._v)
                i += 1
        if stepped:
            m_out[:, stepped] = np.array(stepped_m).T
            v_out[:, stepped] = np.array(stepped_v).T
        return _rates_rows(m_out, v_out, have)

    # ------------------------------------------------------------------ the two paths

    def _steady_run_end(self, dt_s: np.ndarray, i: int, stop: int, cache: dict[float, tuple[int, list[int]]]) -> int:
        """End of the run of (valid) ticks i..stop-1 at the current dt (P stays at its fixed point).

        ``cache``: for each dt, from which tick on and at which ticks the block's dt is off it (one
        pass over the block per dt, then a bisection per run instead of a pass per run).
        """
        found = cache.get(self._dt)
        if found is None or found[0] > i:
            tail = dt_s[i:]
            off = np.flatnonzero(~((tail > 0) & (np.abs(tail - self._dt) < _DT_TOLERANCE_S)))
            found = cache[self._dt] = (i, (off + i).tolist())
        off = found[1]
        j = bisect.bisect_left(off, i)
        return min(stop, off[j]) if j < len(off) else stop

    def _predict_run(self, dt_s: np.ndarray, m_out: np.ndarray, v_out: np.ndarray) -> None:
        """``_step(dt, z, False)`` over a run of invalid ticks, the same bits: m_k = m_(k-1) + dt_k v, v fixed.

        m is an accumulate (np.cumsum adds strictly left to right, as the loop does); P takes the
        predict equations tick by tick on plain floats (data-independent, a few hundred ns a tick).
        """
        self._run_state = None
        self._steady = None
        v = self._v
        if len(dt_s) == 1:  # one rejected tick (scattered rejects): the same operations on plain floats
            dt = float(dt_s[0])
            step = dt if dt > 0 else 0.0
            m = self._m
            self._m = [m[0] + step * v[0], m[1] + step * v[1], m[2] + step * v[2]]
            m_out[:, 0] = self._m
            v_out[:, 0] = v
            if dt > 0:
                self._p = self._predict_p(dt, self._p)
            return
        steps = np.where(dt_s > 0, dt_s, 0.0)
        acc = np.empty((3, len(dt_s) + 1))  # rows: m_out and v_out are (3, n)
        acc[:, 0] = self._m
        np.multiply(steps[None, :], np.asarray(v)[:, None], out=acc[:, 1:])
        np.cumsum(acc, axis=1, out=acc)
        m_out[:] = acc[:, 1:]
        v_out[:] = np.asarray(v)[:, None]
        p = self._p
        dts = dt_s.tolist()
        if len(dts) > 1 and dts[0] > 0 and dt_s.min() == dt_s.max():  # the usual run: one dt, P from a cache
            self._set_dt(dts[0])
            trajectory = self._predictions.get((p, self._dt))
            if trajectory is None:
                if len(self._predictions) >= _SCHEDULE_CACHE:
                    self._predictions.clear()
                trajectory = self._predictions[(p, self._dt)] = [p]
            while len(trajectory) <= min(len(dts), _TRAJECTORY_MAX):  # P after 0, 1, 2, ... predictions
                trajectory.append(self._predict_p(dts[0], trajectory[-1]))
            p = trajectory[min(len(dts), _TRAJECTORY_MAX)]
            for dt in dts[_TRAJECTORY_MAX:]:  # a longer run goes on from the last cached P
                p = self._predict_p(dt, p)
        else:
            for dt in dts:
                if dt > 0:
                    p = self._predict_p(dt, p)
        self._p = p
        self._m = acc[:, -1].tolist()

    def _predict_p(self, dt: float, p: tuple[float, float, float]) -> tuple[float, float, float]:
        """P = F P F' + Q for a tick interval dt > 0, per axis (p11, p12, p22), plain floats."""
        self._set_dt(dt)
        f12 = self._f12
        q11, q12, q22 = self._q
        p11, p12, p22 = p
        fp11, fp12 = p11 + f12 * p12, p12 + f12 * p22
        return fp11 + fp12 * f12 + q11, fp12 + q12, p22 + q22

    def _recover(self, z_rows: np.ndarray, start: int, stop: int, out_m: list, out_v: list) -> int:
        """``_step(dt, z, True)`` over valid ticks start..stop-1 at the current dt until P is at its fixed point.

        P and the gains depend only on P before the run and dt, so they come from a cached schedule
        (``_gain_schedule``); only m and dm/dt are computed here, on plain floats, with _step's
        operations. Returns how many of the ticks it took (it stops where the filter becomes steady).
        """
        self._run_state = None
        gains, covariances, steady_at = self._gain_schedule(self._p, self._dt, stop - start)
        count = min(stop - start, len(gains))
        z = z_rows[:, start : start + count].T.tolist()
        f = self._f12
        m0, m1, m2 = self._m
        v0, v1, v2 = self._v
        for (k1, k2), (z0, z1, z2) in zip(gains, z):
            m0, m1, m2 = m0 + f * v0, m1 + f * v1, m2 + f * v2
            y0, y1, y2 = z0 - m0, z1 - m1, z2 - m2
            m0, m1, m2 = m0 + k1 * y0, m1 + k1 * y1, m2 + k1 * y2
            v0, v1, v2 = v0 + k2 * y0, v1 + k2 * y1, v2 + k2 * y2
            out_m.append([m0, m1, m2])
            out_v.append([v0, v1, v2])
        self._m, self._v = [m0, m1, m2], [v0, v1, v2]
        self._p = covariances[count - 1]
        if steady_at is not None and count == steady_at + 1:
            self._steady, self._p = self._fixed_point(self._p)
        return count

    def _update_p(self, p: tuple[float, float, float]) -> tuple[tuple[float, float], tuple[float, float, float]]:
        """The update of a predicted P with a valid tick: gains (k1, k2) and P in Joseph form (plain floats).

        P = (I - K H) P (I - K H)' + K R K', as filterpy's update(); per axis (p11, p12, p22).
        """
        r2 = self._r2
        p11, p12, p22 = p
        s = p11 + r2
        k1, k2 = p11 / s, p12 / s
        a11, a21 = 1.0 - k1, -k2
        t11, t12 = a11 * p11, a11 * p12
        t21, t22 = a21 * p11 + p12, a21 * p12 + p22
        return (k1, k2), (t11 * a11 + k1 * r2 * k1, t11 * a21 + t12 + k1 * r2 * k2, t21 * a21 + t22 + k2 * r2 * k2)

    def _fixed_point(self, p: tuple[float, float, float]) -> tuple[tuple[float, float], tuple[float, float, float]]:
        """The steady gains and P at the current dt: valid ticks from a settled P until P repeats (cached per dt).

        One P and one gain per dt, whatever tick the settling was found at: a steady run, and the
        covariance after a later run of rejects, are then the same bits each time (the caches above
        hit), and P is where filterpy's, which keeps iterating, converges to (to ~1e-15).
        """
        cached = self._fixed.get(self._dt)
        if cached is not None:
            return cached
        k, after = self._update_p(self._predict_p(self._dt, p))
        for _ in range(_FIXED_POINT_TICKS):
            if after == p:
                break
            p = after
            k, after = self._update_p(self._predict_p(self._dt, p))
        if len(self._fixed) >= _SCHEDULE_CACHE:
            self._fixed.clear()
        self._fixed[self._dt] = (k, after)
        return k, after

    def _gain_schedule(
        self, p: tuple[float, float, float], dt: float, ticks: int
    ) -> tuple[list[tuple[float, float]], list[tuple[float, float, float]], int | None]:
        """The gains and covariances of successive valid ticks at dt from P = p, cached and extended on demand.

        _step's predict and Joseph-form update on P alone, for at least ``ticks`` ticks or up to the
        tick at which P is at its fixed point, whichever comes first. Returns (gains, P after each
        tick, index of the steady tick or None). Extended only as far as asked, so ticks whose dt
        keeps changing (host-stamped samples) cost one step each, as _step does.
        """
        key = (p, dt)
        entry = self._schedules.get(key)
        if entry is None:
            if len(self._schedules) >= _SCHEDULE_CACHE:
                self._schedules.clear()
            entry = self._schedules[key] = [[], [], None]
        gains, covariances, steady_at = entry
        last = covariances[-1] if covariances else p
        while steady_at is None and len(gains) < min(ticks, _SCHEDULE_MAX):
            k, after = self._update_p(self._predict_p(dt, last))
            gains.append(k)
            covariances.append(after)
            if _settled(last, after):
                steady_at = entry[2] = len(gains) - 1
            last = after
        return gains, covariances, steady_at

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
            s = p11 + self._r2
            k1, k2 = p11 / s, p12 / s
            y = (z[0] - m[0], z[1] - m[1], z[2] - m[2])
            m = [m[0] + k1 * y[0], m[1] + k1 * y[1], m[2] + k1 * y[2]]
            v = [v[0] + k2 * y[0], v[1] + k2 * y[1], v[2] + k2 * y[2]]
            _, self._p = self._update_p((p11, p12, p22))
            if predicted and self._steady is None and _settled(before, self._p):
                self._steady, self._p = self._fixed_point(self._p)
        else:
            self._p = (p11, p12, p22)
            self._steady = None
        self._m, self._v = m, v

    def _steady_tick(self, z: list[float]) -> list[float]:
        """One valid tick inside a steady run (the streaming case: a tick per block), as plain floats.

        The arithmetic of ``_steady_run`` on one row, operation for operation: w = K z, the 2-tap
        FIR on w, then lfilter's transposed direct form II step (y = z0 + u; z0 = z1 + 0 u - d1 y;
        z1 = 0 u - d2 y), and ``_rates``. The same bits (a test compares both paths). The run's state
        stays plain lists between such ticks.
        """
        k1, k2 = self._steady
        dt = self._f12
        a11, a12, a21, a22 = 1.0 - k1, (1.0 - k1) * dt, -k2, 1.0 - k2 * dt
        d1, d2 = -(a11 + a22), a11 * a22 - a12 * a21
        w_prev, zi = self._run_state
        p = w_prev.tolist() if isinstance(w_prev, np.ndarray) else w_prev
        s0, s1 = zi.tolist() if isinstance(zi, np.ndarray) else zi
        w = [k1 * z[0], k1 * z[1], k1 * z[2], k2 * z[0], k2 * z[1], k2 * z[2]]
        u = [w[j] - a22 * p[j] + a12 * p[j + 3] for j in range(3)]
        u += [w[j + 3] + a21 * p[j] - a11 * p[j + 3] for j in range(3)]
        y = [s0[j] + 1.0 * u[j] for j in range(6)]
        n0 = [s1[j] + u[j] * 0.0 - y[j] * d1 for j in range(6)]
        n1 = [u[j] * 0.0 - y[j] * d2 for j in range(6)]
        self._run_state = (w, [n0, n1])
        self.steady_ticks += 1
        self._m, self._v = y[:3], y[3:]
        return _rate_one(y[:3], y[3:])

    def update_one(self, dt: float, z: list[float], valid: bool) -> list[float]:
        """``update`` for one tick (dt in s, z the filtered m, plain floats): the rates [x, y, z], the same bits.

        The streaming cases on plain floats: inside a steady run, a rejected tick (prediction only),
        a valid tick while P settles (a cached gain schedule). The rest goes through ``update``.
        """
        if self._started and dt > 0:
            if valid and self._steady is not None and self._run_state is not None:
                if abs(dt - self._dt) < _DT_TOLERANCE_S:
                    return self._steady_tick(z)
            elif not valid:  # _predict_run on one tick
                self._run_state = None
                self._steady = None
                m, v = self._m, self._v
                self._m = [m[0] + dt * v[0], m[1] + dt * v[1], m[2] + dt * v[2]]
                self._p = self._predict_p(dt, self._p)
                return _rate_one(self._m, v)
            elif self._steady is None:  # _recover on one tick
                self._set_dt(dt)
                self._run_state = None
                gains, covariances, steady_at = self._gain_schedule(self._p, self._dt, 1)
                (k1, k2), f = gains[0], self._f12
                m, v = self._m, self._v
                m0, m1, m2 = m[0] + f * v[0], m[1] + f * v[1], m[2] + f * v[2]
                y0, y1, y2 = z[0] - m0, z[1] - m1, z[2] - m2
                self._m = [m0 + k1 * y0, m1 + k1 * y1, m2 + k1 * y2]
                self._v = [v[0] + k2 * y0, v[1] + k2 * y1, v[2] + k2 * y2]
                self._p = covariances[0]
                if steady_at == 0:
                    self._steady, self._p = self._fixed_point(self._p)
                return _rate_one(self._m, self._v)
        return self.update(np.array([dt]), np.array([z], dtype=np.float64), np.array([valid]))[0].tolist()

    def _steady_run(self, z: np.ndarray, m_out: np.ndarray, v_out: np.ndarray) -> None:
        """x_k = A x_(k-1) + K z_k with A = (I - K H) F, over a run of valid ticks (one lfilter call).

        Per axis, X(z) = adj(I - A z^-1) W(z) / det(I - A z^-1) with w_k = K z_k (plus A x_prev on the
        run's first tick): a 2-tap FIR on w, then the 2-pole recursion 1/det. Both carry their state
        across blocks, so any split of a run gives bit-identical ticks. ``z``, ``m_out``, ``v_out``
        are (3, n) rows, so every operation runs along the ticks.
        """
        k1, k2 = self._steady
        dt = self._f12
        a11, a12, a21, a22 = 1.0 - k1, (1.0 - k1) * dt, -k2, 1.0 - k2 * dt
        n = z.shape[1]
        w = np.empty((6, n))
        np.multiply(k1, z, out=w[:3])
        np.multiply(k2, z, out=w[3:])
        if self._run_state is None:  # the run starts: the state carried in enters as A x_prev
            m, v = np.asarray(self._m), np.asarray(self._v)
            w[:3, 0] += a11 * m + a12 * v
            w[3:, 0] += a21 * m + a22 * v
            w_prev, zi = np.zeros(6), np.zeros((2, 6))
        else:
            w_prev, zi = (np.asarray(x, dtype=np.float64) for x in self._run_state)
        prev = np.empty((6, n))
        prev[:, 0] = w_prev
        prev[:, 1:] = w[:, :-1]
        u = np.empty((6, n))  # a row per state: lfilter runs along contiguous memory
        u[:3] = w[:3] - a22 * prev[:3] + a12 * prev[3:]
        u[3:] = w[3:] + a21 * prev[:3] - a11 * prev[3:]
        den = np.array([1.0, -(a11 + a22), a11 * a22 - a12 * a21])
        y, zf = kernels.lfilter(_ONE, den, u, -1, np.ascontiguousarray(zi.T))
        self._run_state = (w[:, -1].copy(), np.ascontiguousarray(zf.T))
        m_out[:] = y[:3]
        v_out[:] = y[3:]
        self._m = y[:3, -1].tolist()
        self._v = y[3:, -1].tolist()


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
