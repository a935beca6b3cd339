"""Calibration fits and the calibration model (SPEC §2, issue 3). PURE: no I/O, no state, no logging.

The model, per sample (U in the driver unit, sensor frame)::

    a(T) = a0 + sum_k c_k (T - T_ref)^k            offset, driver unit     (temperature: TCAL-like)
    s(T) = 1 + sum_k d_k (T - T_ref)^k             relative gain change
    m    = M @ (U - a(T)) / s(T)                   normalised specific force, g, sensor frame

with M = diag(1/b) for the paper's model (eq. 8, m_i = (U_i - a_i) / b_i), so that the paper's a,
b stay the special case; a misaligned chip has small off-diagonal terms in M.

The fits, each returning a ``FitResult`` (constants, standard uncertainties, residual per pose,
delta_u, worst-case angle error, refusals): ``fit_sweep`` (paper eq. 5-7, linear least squares),
``fit_three`` (the paper's quick method), ``fit_poses`` (six-plus still poses, |m| = 1, with the
cross-axis terms from nine), ``fit_temperature`` (TCAL-like offset/gain polynomials) and
``fit_level`` / ``level_trim_deg`` (the SPEC §1 mount trim).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from tiltlink.errors import InputError
from tiltlink.tilt import calibrate, calibration_struct, mount_rotation


class CalibrationError(InputError):
    """A fit was refused (too few or too similar poses, gain near zero, residuals too large ...)."""


_IDENTITY_AXES = ((1, 0, 0), (0, 1, 0), (0, 0, 1))


def level_trim_deg(
    accel_tilt_g: ArrayLike,
    current_trim_roll_deg: float = 0.0,
    current_trim_pitch_deg: float = 0.0,
) -> tuple[float, float]:
    """Level step (SPEC §1): the mount trim (roll, pitch) in degrees that makes a level vehicle read 0.

    ``accel_tilt_g`` is the normalised reading in the tilt frame (FLU), as the pipeline makes it
    (mount and the *current* trim applied): one sample (3,), or a block (N, 3) which is averaged.
    The current trim is undone first, so the result replaces it (it is not an increment). The
    trim is the SPEC §5 roll phi = atan2(my, mz) and pitch theta = atan2(mx, sqrt(my^2 + mz^2)) of
    the untrimmed reading, the convention of ``tiltlink.tilt.mount_rotation``: with
    ``mount_rotation(axes, *level_trim_deg(m))`` the same vehicle then reads (0, 0, |m|).
    Raises CalibrationError for a non-finite or zero reading, or a trim beyond 45 degrees
    (the vehicle is not level, or the mount axes are wrong).
    """
    m = np.asarray(accel_tilt_g, dtype=np.float64)
    if m.ndim == 2:
        m = m.mean(axis=0) if m.shape[0] else np.full(3, np.nan)
    if m.shape != (3,):
        raise CalibrationError(f"level trim: expected a (3,) sample or an (N, 3) block, got shape {m.shape}")
    if not np.all(np.isfinite(m)) or np.linalg.norm(m) < 1e-9:
        raise CalibrationError("level trim: the reading is not finite or is zero")
    current = mount_rotation(_IDENTITY_AXES, current_trim_roll_deg, current_trim_pitch_deg)
    mx, my, mz = current.T @ m  # the reading without the current trim
    roll_deg = float(np.degrees(np.arctan2(my, mz)))
    pitch_deg = float(np.degrees(np.arctan2(mx, np.hypot(my, mz))))
    if abs(roll_deg) > 45 or abs(pitch_deg) > 45:
        raise CalibrationError(
            f"level trim: the vehicle reads roll {roll_deg:.1f} deg, pitch {pitch_deg:.1f} deg; a trim must be "
            "within 45 deg (is the vehicle level and [mount] axes right?)"
        )
    return roll_deg, pitch_deg


# ----------------------------------------------------------------------------- the model


@dataclass(frozen=True)
class CalibrationModel:
    """m = T @ ((U - a(temp)) / (b * s(temp))), sensor frame, m in g (module docstring).

    offset a (3,) and gain b (3,) in the driver unit; misalignment T (3, 3) dimensionless;
    offset_temp_coeffs c (3, K): row per axis, column k the coefficient of (temp - temp_ref_c)^(k+1),
    driver unit; gain_temp_coeffs d (3, K) the same for the relative gain change s - 1.
    """

    offset: np.ndarray
    gain: np.ndarray
    misalignment: np.ndarray = field(default_factory=lambda: np.eye(3))
    temp_ref_c: float = 25.0
    offset_temp_coeffs: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    gain_temp_coeffs: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))

    def __post_init__(self) -> None:
        for name in ("offset", "gain"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float64).reshape(3))
        object.__setattr__(self, "misalignment", np.asarray(self.misalignment, dtype=np.float64).reshape(3, 3))
        for name in ("offset_temp_coeffs", "gain_temp_coeffs"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float64).reshape(3, -1))

    @classmethod
    def from_settings(cls, cal: Any) -> CalibrationModel:
        """From ``tiltlink.config.CalibrationSettings``."""
        return cls(
            offset=cal.offset,
            gain=cal.gain,
            misalignment=cal.misalignment,
            temp_ref_c=cal.temp_ref_c,
            offset_temp_coeffs=cal.offset_temp_coeffs,
            gain_temp_coeffs=cal.gain_temp_coeffs,
        )

    @property
    def is_paper_model(self) -> bool:
        """True when the model is eq. 8 exactly (T = I, no temperature terms)."""
        return bool(
            np.array_equal(self.misalignment, np.eye(3))
            and not np.any(self.offset_temp_coeffs)
            and not np.any(self.gain_temp_coeffs)
        )

    @property
    def has_temperature(self) -> bool:
        return bool(np.any(self.offset_temp_coeffs) or np.any(self.gain_temp_coeffs))

    @property
    def matrix(self) -> np.ndarray:
        """M = T @ diag(1/b): m = M @ (U - a) at the reference temperature."""
        return self.misalignment / self.gain[None, :]

    def offset_at(self, temp_c: ArrayLike) -> np.ndarray:
        """a(temp): (3,) for a scalar temperature, (N, 3) for (N,)."""
        return self.offset + _poly(temp_c, self.temp_ref_c, self.offset_temp_coeffs)

    def gain_scale_at(self, temp_c: ArrayLike) -> np.ndarray:
        """s(temp), the relative gain at temp: (3,) or (N, 3)."""
        return 1.0 + _poly(temp_c, self.temp_ref_c, self.gain_temp_coeffs)

    def normalise(self, u: ArrayLike, temp_c: ArrayLike | None = None) -> np.ndarray:
        """m (g, sensor frame) for a sample (3,) or block (N, 3); temp_c None: at the reference temperature.

        With T = I and no temperature terms this is ``tilt.normalise`` (eq. 8). The kernel's model
        (kernel.c calibrate_sample), as the pipeline runs it.
        """
        return calibrate(self.kernel_struct(), u, temp_c)

    def kernel_struct(self) -> object:
        """The model as the kernel's ``tl_calibration``."""
        return calibration_struct(
            self.offset,
            self.gain,
            self.misalignment,
            self.temp_ref_c,
            self.offset_temp_coeffs if self.has_temperature else None,
            self.gain_temp_coeffs if self.has_temperature else None,
        )

    def to_reference(self, u: ArrayLike, temp_c: ArrayLike) -> np.ndarray:
        """Raw readings taken at temp_c, corrected to what they would be at temp_ref_c (same driver unit)."""
        u = np.asarray(u, dtype=np.float64)
        return self.offset + (u - self.offset_at(temp_c)) / self.gain_scale_at(temp_c)

    def raw_from_g(self, m_sensor: ArrayLike, temp_c: ArrayLike | None = None) -> np.ndarray:
        """The inverse: U for a specific force m (g, sensor frame); what a sensor with this model reads."""
        m = np.asarray(m_sensor, dtype=np.float64)
        scaled = m @ np.linalg.inv(self.misalignment).T
        if temp_c is None:
            return self.offset + self.gain * scaled
        return self.offset_at(temp_c) + self.gain * self.gain_scale_at(temp_c) * scaled

    def settings_values(self) -> dict[str, Any]:
        """The ``[calibration]`` keys of this model as plain Python values (for the config file)."""

        def rows(a: np.ndarray) -> list[list[float]]:
            padded = np.zeros((3, 3))
            padded[:, : min(3, a.shape[1])] = a[:, :3]
            return [[float(v) for v in r] for r in padded]

        return {
            "offset": [float(v) for v in self.offset],
            "gain": [float(v) for v in self.gain],
            "misalignment": [[float(v) for v in r] for r in self.misalignment],
            "temp_ref_c": float(self.temp_ref_c),
            "offset_temp_coeffs": rows(self.offset_temp_coeffs),
            "gain_temp_coeffs": rows(self.gain_temp_coeffs),
        }


def _poly(temp_c: ArrayLike, temp_ref_c: float, coeffs: np.ndarray) -> np.ndarray:
    """sum_k coeffs[:, k] (temp - ref)^(k+1): (3,) for a scalar temperature, (N, 3) for (N,)."""
    dt = np.asarray(temp_c, dtype=np.float64) - temp_ref_c
    powers = np.stack([dt ** (k + 1) for k in range(coeffs.shape[1])], axis=-1)  # (..., K)
    return powers @ coeffs.T


# ----------------------------------------------------------------------------- data and results


@dataclass(frozen=True)
class FitLimits:
    """When a fit is refused, and the coverage factors of what it reports."""

    max_residual_g: float = 0.01  # a pose's |1 - |m|| (or a sweep's RMS residual) above this: refused
    max_misalignment_deg: float = 3.0  # a cross-axis term beyond sin(this): refused
    min_gain_ratio: float = 0.2  # a gain below this share of the largest: "near zero"
    max_condition: float = 1e4  # condition number of the (column-scaled) fit Jacobian
    min_separation_deg: float = 15.0  # two poses closer than this are the same pose
    max_pose_error_deg: float = 5.0  # three: a pose this far from its nominal direction is refused
    position_tolerance_deg: float = 1.0  # three: how well a pose is set up (uniform, type-B uncertainty)
    coverage: float = 3.0  # delta_u = coverage * std(|m|); worst-case angle error = coverage * u
    min_temp_span_c: float = 10.0  # temperature fit: the data must span at least this


@dataclass(frozen=True)
class Pose:
    """One still pose: the mean raw reading, the covariance of that mean, and its samples."""

    label: str
    u_mean: np.ndarray  # (3,) driver unit
    u_cov_mean: np.ndarray  # (3, 3) covariance of the mean (sample covariance / N)
    count: int
    temp_c: float | None = None  # mean temperature, when the data has it

    @classmethod
    def from_samples(cls, label: str, u: ArrayLike, temp_c: ArrayLike | None = None) -> Pose:
        u = np.asarray(u, dtype=np.float64).reshape(-1, 3)
        if u.shape[0] < 2:
            raise CalibrationError(f"pose {label!r}: {u.shape[0]} sample(s); need at least 2")
        cov = np.cov(u, rowvar=False) / u.shape[0]
        temp = None if temp_c is None else float(np.mean(temp_c))
        return cls(label, u.mean(axis=0), cov, int(u.shape[0]), temp)


@dataclass(frozen=True)
class FitResult:
    """What a fit found, how well, and whether it is refused (``refusals`` non-empty)."""

    method: str
    model: CalibrationModel
    values: dict[str, float]  # named constants (a_x, b_x, t_xy, ...), driver unit or dimensionless
    uncertainties: dict[str, float]  # standard uncertainty of each, same keys
    residuals_g: dict[str, float]  # per pose (or sweep step): 1 - |m| in g
    delta_u: float  # eq. 13 tolerance estimated from the spread of |m|
    worst_angle_error_deg: float  # coverage * the largest standard angle uncertainty over the sphere
    refusals: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    trim_deg: tuple[float, float] | None = None  # level: (roll, pitch)

    @property
    def accepted(self) -> bool:
        return not self.refusals


def _delta_u(model: CalibrationModel, u: np.ndarray, temp_c: np.ndarray | None, coverage: float) -> float:
    """SPEC §2: delta_u = coverage * std(|m|) over the raw calibration samples."""
    n = np.linalg.norm(model.normalise(u, temp_c), axis=-1)
    return float(coverage * np.std(n)) if n.size > 1 else 0.0


def _sphere(n: int = 200) -> np.ndarray:
    """n nearly uniform unit vectors (Fibonacci sphere)."""
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = np.pi * (1 + 5**0.5) * k
    r = np.sqrt(1 - z**2)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def worst_angle_uncertainty_deg(
    params: np.ndarray, covariance: np.ndarray, build: Any, reference: CalibrationModel
) -> float:
    """Largest standard uncertainty of the gravity direction over the sphere, degrees.

    ``build(params) -> CalibrationModel``. The true readings are those ``reference`` gives for
    unit specific forces over the sphere; the direction error is the part of dm perpendicular to m,
    propagated from ``covariance`` by a numerical Jacobian.
    """
    f = _sphere()
    u = reference.raw_from_g(f)
    m0 = build(params).normalise(u)
    jac = np.empty((f.shape[0], 3, params.size))
    for j in range(params.size):
        step = np.zeros_like(params)
        step[j] = 1e-6 * max(1.0, abs(params[j]))
        jac[:, :, j] = (build(params + step).normalise(u) - m0) / step[j]
    unit = m0 / np.linalg.norm(m0, axis=-1, keepdims=True)
    cov_m = jac @ covariance @ jac.transpose(0, 2, 1)  # (n, 3, 3)
    perp = np.eye(3)[None] - unit[:, :, None] * unit[:, None, :]
    var_perp = np.einsum("nij,njk,nki->n", perp, cov_m, perp)
    return float(np.degrees(np.sqrt(np.max(np.maximum(var_perp, 0.0)))))


def _common_checks(model: CalibrationModel, values: dict[str, float], limits: FitLimits) -> list[str]:
    refusals = []
    gain = np.abs(model.gain)
    for axis, b in zip("xyz", gain):
        if not np.isfinite(b) or b < limits.min_gain_ratio * gain.max() or b < 1e-12:
            refusals.append(
                f"gain b_{axis} = {b:.4g} is near zero (below {limits.min_gain_ratio:g} of the largest): "
                f"is the {axis} axis connected and was it tilted?"
            )
    limit = np.sin(np.radians(limits.max_misalignment_deg))
    for key, v in values.items():
        if key.startswith(("t_", "e_")) and abs(v) > limit:
            refusals.append(
                f"cross-axis term {key} = {v:+.4f} ({np.degrees(np.arcsin(min(1.0, abs(v)))):.1f} deg) exceeds "
                f"{limits.max_misalignment_deg:g} deg: a chip is not that misaligned; check the poses"
            )
    if not all(np.isfinite(v) for v in values.values()):
        refusals.append("the fit did not converge (non-finite constants)")
    return refusals


def _residual_checks(residuals_g: dict[str, float], limits: FitLimits, what: str = "pose") -> list[str]:
    return [
        f"{what} {label!r} residual {r:+.4f} g exceeds {limits.max_residual_g:g} g: it moved, was not still, "
        "or the model does not fit"
        for label, r in residuals_g.items()
        if not abs(r) <= limits.max_residual_g
    ]


# ----------------------------------------------------------------------------- sweep (paper eq. 5-7)


def fit_sweep(
    u: ArrayLike,
    f_sensor: ArrayLike,
    *,
    cross_axis: bool = True,
    limits: FitLimits = FitLimits(),
) -> FitResult:
    """The paper's regression over tilt sweeps with known reference angles (SPEC §2).

    ``f_sensor`` (N, 3) is the known unit specific force in the sensor frame for each raw sample
    ``u`` (N, 3): for the pitch sweep (sin a, 0, cos a), for the roll sweep (0, sin b, cos b),
    turned into the sensor frame by the mount. Per axis i, linear least squares on
    U_i = a_i + b_i f_i (the paper's eq. 5-7), or with ``cross_axis`` U_i = a_i + sum_j G_ij f_j;
    standard uncertainties from the regression covariance s^2 (X^T X)^-1. The model is then
    m = G^-1 (U - a), written as b = diag(G), T = G^-1 diag(b). Cross-axis terms e_ij = G_ij / b_i.
    """
    u = np.asarray(u, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(f_sensor, dtype=np.float64).reshape(-1, 3)
    if u.shape[0] != f.shape[0] or u.shape[0] < 8:
        raise CalibrationError(f"sweep: need at least 8 samples with reference angles, got {u.shape[0]}")
    refusals: list[str] = []
    for axis, fi in zip("xyz", f.T):
        if np.ptp(fi) < 0.5:
            refusals.append(
                f"the sweep does not tilt the {axis} axis enough (its share of 1 g spans only {np.ptp(fi):.2f}; "
                "sweep pitch and roll over at least +/-30 deg)"
            )
    offset, g_matrix = np.zeros(3), np.zeros((3, 3))
    values: dict[str, float] = {}
    unc: dict[str, float] = {}
    cov_blocks = []
    rms_g = {}
    for i, axis in enumerate("xyz"):
        cols = [0, 1, 2] if cross_axis else [i]
        x = np.column_stack([np.ones(len(u)), f[:, cols]])
        coef, *_ = np.linalg.lstsq(x, u[:, i], rcond=None)
        resid = u[:, i] - x @ coef
        dof = max(1, len(u) - x.shape[1])
        s2 = float(resid @ resid) / dof
        try:
            cov = s2 * np.linalg.inv(x.T @ x)
        except np.linalg.LinAlgError:
            cov = np.full((x.shape[1], x.shape[1]), np.inf)
        offset[i] = coef[0]
        g_matrix[i, cols] = coef[1:]
        full = np.zeros((4, 4))
        idx = [0] + [c + 1 for c in cols]
        full[np.ix_(idx, idx)] = cov
        cov_blocks.append(full)
        values[f"a_{axis}"], unc[f"a_{axis}"] = coef[0], float(np.sqrt(cov[0, 0]))
        b = g_matrix[i, i]
        values[f"b_{axis}"] = b
        unc[f"b_{axis}"] = float(np.sqrt(cov[1 + cols.index(i), 1 + cols.index(i)]))
        rms_g[axis] = float(np.sqrt(s2)) / abs(b) if b else np.inf
        if cross_axis:
            for j, other in enumerate("xyz"):
                if j != i:
                    values[f"e_{axis}{other}"] = g_matrix[i, j] / b if b else np.inf
                    unc[f"e_{axis}{other}"] = float(np.sqrt(cov[1 + j, 1 + j])) / abs(b) if b else np.inf
    gain = np.diag(g_matrix).copy()
    try:
        misalignment = np.linalg.inv(g_matrix) @ np.diag(gain)
        model = CalibrationModel(offset, gain, misalignment)
    except np.linalg.LinAlgError:
        model = CalibrationModel(offset, np.where(gain == 0, 1.0, gain))
        refusals.append("the sweep's gain matrix is singular")
    refusals += _common_checks(model, values, limits)
    refusals += [
        f"the sweep's RMS residual on {axis} is {r:.4f} g, above {limits.max_residual_g:g} g: the reference "
        "angles do not match the data, or the sensor moved"
        for axis, r in rms_g.items()
        if not r <= limits.max_residual_g
    ]
    # The 12 parameters (a, G by rows) for the angle-uncertainty propagation.
    params = np.concatenate([offset, g_matrix.ravel()])
    cov = np.zeros((12, 12))
    for i in range(3):
        idx = [i] + [3 + 3 * i + j for j in range(3)]
        cov[np.ix_(idx, idx)] = cov_blocks[i]

    def build(p: np.ndarray) -> CalibrationModel:
        g = p[3:].reshape(3, 3)
        d = np.diag(g).copy()
        return CalibrationModel(p[:3], d, np.linalg.inv(g) @ np.diag(d))

    worst = np.inf
    if not refusals:
        worst = limits.coverage * worst_angle_uncertainty_deg(params, cov, build, model)
    m = model.normalise(u)
    step_resid = {}
    keys = np.round(f, 3)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    for k in np.argsort(first):
        rows = inverse.reshape(-1) == k
        fk = f[rows][0]
        label = f"f=({fk[0]:+.3f},{fk[1]:+.3f},{fk[2]:+.3f})"
        step_resid[label] = float(1.0 - np.linalg.norm(m[rows].mean(axis=0)))
    notes = [] if cross_axis else ["paper's model: no cross-axis terms (T = I)"]
    return FitResult(
        "sweep",
        model,
        {k: float(v) for k, v in values.items()},
        unc,
        step_resid,
        _delta_u(model, u, None, limits.coverage),
        worst,
        refusals,
        notes,
    )


def sweep_reference_g(alpha_deg: ArrayLike, beta_deg: ArrayLike) -> np.ndarray:
    """Tilt-frame unit specific force for the paper's sweeps: pitch alpha (roll 0) or roll beta (pitch 0).

    SPEC §2: in the pitch sweep U_x = a_x + b_x sin(alpha), U_z = a_z + b_z cos(alpha); in the roll
    sweep U_y = a_y + b_y sin(beta), U_z = a_z + b_z cos(beta). A row with both angles non-zero is
    the general pose (sin a, sin b cos a, cos b cos a) of SPEC §5 (pitch alpha, roll beta).
    """
    a = np.radians(np.asarray(alpha_deg, dtype=np.float64))
    b = np.radians(np.asarray(beta_deg, dtype=np.float64))
    return np.stack([np.sin(a), np.sin(b) * np.cos(a), np.cos(b) * np.cos(a)], axis=-1)


# ----------------------------------------------------------------------------- three positions


THREE_POSES = ("level", "pitch90", "roll90")


def fit_three(poses: dict[str, Pose], *, limits: FitLimits = FitLimits()) -> FitResult:
    """The paper's quick method (SPEC §2): level, vertical in the pitch plane, vertical in the roll plane.

    Level: Ux = ax, Uy = ay, Uz = az + bz. Pitch 90: Ux = ax + bx, Uz = az. Roll 90: Uy = ay + by,
    Uz = az. So a_x = Ux(L), a_y = Uy(L), a_z = (Uz(P) + Uz(R)) / 2, b_x = Ux(P) - a_x,
    b_y = Uy(R) - a_y, b_z = Uz(L) - a_z. Uncertainty: the noise of the pose means (type A) plus a
    uniform positioning error of +/- position_tolerance_deg in each pose (type B), which also
    covers a chip misalignment of that size (the method cannot see cross-axis terms).
    """
    missing = [p for p in THREE_POSES if p not in poses]
    if missing:
        raise CalibrationError(
            f"three: missing pose(s) {', '.join(missing)}; the pose column must name level, pitch90 and roll90"
        )
    lv, pv, rv = (poses[p].u_mean for p in THREE_POSES)
    # p = A @ [U_L; U_P; U_R]
    a_mat = np.zeros((6, 9))
    a_mat[0, 0] = 1  # a_x = Lx
    a_mat[1, 1] = 1  # a_y = Ly
    a_mat[2, 5] = a_mat[2, 8] = 0.5  # a_z = (Pz + Rz)/2
    a_mat[3, 3], a_mat[3, 0] = 1, -1  # b_x = Px - Lx
    a_mat[4, 7], a_mat[4, 1] = 1, -1  # b_y = Ry - Ly
    a_mat[5, 2], a_mat[5, 5], a_mat[5, 8] = 1, -0.5, -0.5  # b_z = Lz - a_z
    stacked = np.concatenate([lv, pv, rv])
    p = a_mat @ stacked
    offset, gain = p[:3], p[3:]
    sigma_pos = np.radians(limits.position_tolerance_deg) / np.sqrt(3)
    cov_in = np.zeros((9, 9))
    for k, name in enumerate(THREE_POSES):
        cov_in[3 * k : 3 * k + 3, 3 * k : 3 * k + 3] = poses[name].u_cov_mean
    # First-order positioning errors: the components that are nominally 0 in each pose.
    nominal_zero = {0: (0, 1), 1: (1, 2), 2: (0, 2)}  # level: x, y; pitch90: y, z; roll90: x, z
    for k, axes in nominal_zero.items():
        for i in axes:
            cov_in[3 * k + i, 3 * k + i] += (gain[i] * sigma_pos) ** 2
    cov = a_mat @ cov_in @ a_mat.T
    names = ["a_x", "a_y", "a_z", "b_x", "b_y", "b_z"]
    values = {n: float(v) for n, v in zip(names, p)}
    unc = {n: float(np.sqrt(cov[i, i])) for i, n in enumerate(names)}
    model = CalibrationModel(offset, np.where(gain == 0, 1e-12, gain))
    refusals = _common_checks(model, values, limits)
    residuals, nominal = {}, {"level": (0, 0, 1), "pitch90": (1, 0, 0), "roll90": (0, 1, 0)}
    for name in THREE_POSES:
        m = model.normalise(poses[name].u_mean)
        residuals[name] = float(1.0 - np.linalg.norm(m))
        cosang = float(np.dot(m, nominal[name]) / max(np.linalg.norm(m), 1e-12))
        off = float(np.degrees(np.arccos(np.clip(cosang, -1, 1))))
        if not off <= limits.max_pose_error_deg:
            refusals.append(
                f"pose {name!r} is {off:.1f} deg away from its nominal direction (more than "
                f"{limits.max_pose_error_deg:g} deg): set it up again"
            )
    refusals += _residual_checks(residuals, limits)

    def build(q: np.ndarray) -> CalibrationModel:
        return CalibrationModel(q[:3], q[3:])

    worst = np.inf if refusals else limits.coverage * worst_angle_uncertainty_deg(p, cov, build, model)
    return FitResult(
        "three",
        model,
        values,
        unc,
        residuals,
        np.nan,  # set by the caller from the samples (delta_u_from_samples)
        worst,
        refusals,
        ["no cross-axis terms: the three-position method cannot see them (T = I)"],
    )


def delta_u_from_samples(
    model: CalibrationModel, u: ArrayLike, temp_c: ArrayLike | None = None, coverage: float = 3.0
) -> float:
    """SPEC §2 delta_u: coverage * std(|m|) over raw still samples, with the fitted model."""
    temp = None if temp_c is None else np.asarray(temp_c, dtype=np.float64)
    return _delta_u(model, np.asarray(u, dtype=np.float64).reshape(-1, 3), temp, coverage)


# ----------------------------------------------------------------------------- six-plus poses


def _poses_model(p: np.ndarray) -> CalibrationModel:
    t = np.eye(3)
    if p.size == 9:
        xy, xz, yz = p[6:9]
        t = np.array([[1.0, xy, xz], [xy, 1.0, yz], [xz, yz, 1.0]])
    return CalibrationModel(p[:3], p[3:6], t)


def _initial_guess(means: np.ndarray, initial: CalibrationModel | None) -> list[np.ndarray]:
    lo, hi = means.min(axis=0), means.max(axis=0)
    guesses = [np.concatenate([(hi + lo) / 2, np.maximum((hi - lo) / 2, 1e-9)])]
    if initial is not None:
        guesses.append(np.concatenate([initial.offset, initial.gain]))
    return guesses


def separation_deg(m1: ArrayLike, m2: ArrayLike) -> float:
    """Angle between two readings' directions, degrees."""
    a, b = np.asarray(m1, dtype=np.float64), np.asarray(m2, dtype=np.float64)
    c = float(np.dot(a, b) / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-300))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def distinct_poses(directions: ArrayLike, min_separation_deg: float) -> list[list[int]]:
    """Groups of pose indices that are closer than min_separation_deg to the group's first."""
    groups: list[list[int]] = []
    d = np.asarray(directions, dtype=np.float64)
    for i, m in enumerate(d):
        for g in groups:
            if separation_deg(d[g[0]], m) < min_separation_deg:
                g.append(i)
                break
        else:
            groups.append([i])
    return groups


def fit_poses(
    poses: list[Pose],
    *,
    misalignment: bool | None = None,
    initial: CalibrationModel | None = None,
    limits: FitLimits = FitLimits(),
) -> FitResult:
    """Six-plus-pose fit (ArduPilot style): minimise sum_k ((1 - |m_k|) / sigma_k)^2 over still poses.

    m_k = T diag(1/b) (U_k - a) for the mean reading U_k of pose k. Parameters: a, b (6), plus the
    symmetric cross-axis terms t_xy, t_xz, t_yz of T (unit diagonal) when ``misalignment`` is
    True, or None and there are >= 9 distinct, well-spread poses. sigma_k is the noise of |m_k|
    from the pose's sample covariance; the constants' covariance is (J^T J)^-1, scaled by the
    reduced chi^2 when that is above 1. Orientations need not be known: only |m| = 1 is used.
    """
    from scipy.optimize import least_squares

    if len(poses) < 6:
        raise CalibrationError(f"poses: {len(poses)} pose(s) given; the fit needs at least 6 distinct still poses")
    means = np.stack([p.u_mean for p in poses])
    refusals: list[str] = []
    notes: list[str] = []
    span = np.ptp(means, axis=0) / 2  # about |b_i| when the poses turn each axis up and down
    for axis, half in zip("xyz", span):
        if not half >= limits.min_gain_ratio * span.max():
            refusals.append(
                f"gain b_{axis} = {half:.4g} (half the spread of the poses) is near zero: the {axis} axis barely "
                f"responds (below {limits.min_gain_ratio:g} of the largest); is it connected and was it tilted?"
            )
    best = None
    for guess in _initial_guess(means, initial):
        res = least_squares(
            lambda q: 1.0 - np.linalg.norm(_poses_model(q).normalise(means), axis=1), guess, method="lm"
        )
        if best is None or res.cost < best.cost:
            best = res
    assert best is not None
    # Directions for telling poses apart: the caller's current calibration if given (robust even when
    # the fit goes astray), else the first-stage fit.
    m_first = (initial if initial is not None else _poses_model(best.x)).normalise(means)
    groups = distinct_poses(m_first, limits.min_separation_deg)
    distinct = len(groups)
    for g in groups:
        for other in g[1:]:
            notes.append(
                f"pose {poses[other].label!r} repeats pose {poses[g[0]].label!r} "
                f"({separation_deg(m_first[g[0]], m_first[other]):.1f} deg apart)"
            )
    if distinct < 6:
        refusals.append(
            f"too few distinct poses: {distinct} (poses closer than {limits.min_separation_deg:g} deg count as one); "
            "the fit needs at least 6 (level, left side, right side, nose down, nose up, upside-down)"
        )
    want_misalignment = misalignment if misalignment is not None else distinct >= 9
    if misalignment and distinct < 9:
        refusals.append(f"too few distinct poses for the cross-axis terms: {distinct}; they need at least 9")

    def sigma_g(q: np.ndarray) -> np.ndarray:
        model = _poses_model(q)
        m = model.normalise(means)
        grad = (m / np.linalg.norm(m, axis=1, keepdims=True)) @ model.matrix  # d|m|/dU
        var = np.einsum("ki,kij,kj->k", grad, np.stack([p.u_cov_mean for p in poses]), grad)
        return np.sqrt(np.maximum(var, 1e-12**2)) + 1e-7

    start = np.concatenate([best.x, np.zeros(3)]) if want_misalignment else best.x
    sig = sigma_g(start)

    def weighted(q: np.ndarray) -> np.ndarray:
        return (1.0 - np.linalg.norm(_poses_model(q).normalise(means), axis=1)) / sig

    if len(poses) >= start.size:
        fit = least_squares(weighted, start, method="lm", x_scale="jac")
    else:
        fit = least_squares(weighted, start, method="trf", x_scale="jac")
    params = fit.x
    jac = fit.jac
    scale = np.linalg.norm(jac, axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    sv = np.linalg.svd(jac / scale, compute_uv=False)
    condition = float(sv[0] / sv[-1]) if sv[-1] > 0 else np.inf
    if not condition <= limits.max_condition:
        refusals.append(
            f"the poses are not spread enough: the fit is ill-conditioned (condition number {condition:.3g} > "
            f"{limits.max_condition:g}); add poses tilted between the axes"
            + (" (the cross-axis terms need poses with two or three axes loaded)" if want_misalignment else "")
        )
    notes.append(f"condition number of the fit {condition:.3g}")
    dof = len(poses) - params.size
    chi2 = float(fit.fun @ fit.fun)
    try:
        cov = np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        cov = np.full((params.size, params.size), np.inf)
    if dof > 0 and chi2 / dof > 1:
        cov = cov * (chi2 / dof)
    names = ["a_x", "a_y", "a_z", "b_x", "b_y", "b_z"] + (["t_xy", "t_xz", "t_yz"] if want_misalignment else [])
    values = {n: float(v) for n, v in zip(names, params)}
    unc = {n: float(np.sqrt(max(cov[i, i], 0.0))) for i, n in enumerate(names)}
    model = _poses_model(params)
    temps = [p.temp_c for p in poses if p.temp_c is not None]
    if temps:
        model = CalibrationModel(model.offset, model.gain, model.misalignment, temp_ref_c=float(np.mean(temps)))
        notes.append(f"constants hold at {float(np.mean(temps)):.1f} deg C (temp_ref_c)")
        values["temp_ref_c"] = float(np.mean(temps))
        unc["temp_ref_c"] = float(np.std(temps) / np.sqrt(len(temps)))
    if not want_misalignment:
        notes.append(f"6 constants (offsets, gains); cross-axis terms need >= 9 distinct poses (have {distinct})")
    residuals = {p.label: float(r) for p, r in zip(poses, 1.0 - np.linalg.norm(model.normalise(means), axis=1))}
    refusals += _common_checks(model, values, limits)
    refusals += _residual_checks(residuals, limits)
    worst = np.inf
    if not refusals:
        worst = limits.coverage * worst_angle_uncertainty_deg(params, cov, _poses_model, model)
    return FitResult("poses", model, values, unc, residuals, np.nan, worst, refusals, notes)


# ----------------------------------------------------------------------------- temperature


def fit_temperature(
    u: ArrayLike,
    temp_c: ArrayLike,
    groups: ArrayLike,
    base: CalibrationModel,
    *,
    order: int = 2,
    gain: bool = False,
    limits: FitLimits = FitLimits(),
) -> FitResult:
    """Offset (and optionally gain) drift as polynomials of (temp - temp_ref_c), ArduPilot TCAL-like.

    The data is still poses (``groups`` labels each sample's pose; one pose is enough for the
    offsets) while the temperature changes. Per axis i, linear least squares on
    U_i = c_gi + sum_k p_ik dT^k [+ sum_k q_ik w_gi dT^k], with a free intercept c_gi per pose,
    dT = temp - temp_ref_c and w_gi = (U_gi - a_i) / b_i the pose's scaled reading under ``base``.
    Offset coefficients p_ik (driver unit / degC^k), gain coefficients d_ik = q_ik / b_i
    (relative / degC^k). ``base``'s a, b, T are kept: they must hold at its temp_ref_c.
    With one pose, a gain change on an axis loaded by gravity is folded into its offset.
    """
    u = np.asarray(u, dtype=np.float64).reshape(-1, 3)
    temp = np.asarray(temp_c, dtype=np.float64).reshape(-1)
    labels = np.asarray(groups).reshape(-1)
    if not 1 <= order <= 3:
        raise CalibrationError(f"temperature: order {order} must be 1, 2 or 3")
    if temp.shape[0] != u.shape[0] or not np.all(np.isfinite(temp)):
        raise CalibrationError("temperature: every sample needs a finite temp_c")
    span = float(np.ptp(temp)) if temp.size else 0.0
    refusals: list[str] = []
    if span < limits.min_temp_span_c:
        refusals.append(
            f"the temperature spans only {span:.1f} deg C; the temperature fit needs at least "
            f"{limits.min_temp_span_c:g} deg C"
        )
    names_g, inverse = np.unique(labels, return_inverse=True)
    inverse = inverse.reshape(-1)
    dt = temp - base.temp_ref_c
    powers = np.stack([dt ** (k + 1) for k in range(order)], axis=-1)  # (N, K)
    onehot = np.eye(len(names_g))[inverse]
    offset_c = np.zeros((3, order))
    gain_c = np.zeros((3, order))
    values: dict[str, float] = {}
    unc: dict[str, float] = {}
    rms = {}
    for i, axis in enumerate("xyz"):
        cols = [onehot, powers]
        if gain:
            w = np.array([(u[inverse == g, i].mean() - base.offset[i]) / base.gain[i] for g in range(len(names_g))])
            cols.append(powers * w[inverse][:, None])
        x = np.column_stack(cols)
        if np.linalg.matrix_rank(x) < x.shape[1]:
            refusals.append(
                f"the {axis} axis: offset and gain drift cannot be told apart (the poses must load each axis "
                "differently; fit offsets only, without --temp-gain)"
                if gain
                else f"the {axis} axis: the temperature data cannot be fitted (too few distinct temperatures)"
            )
            continue
        coef, *_ = np.linalg.lstsq(x, u[:, i], rcond=None)
        resid = u[:, i] - x @ coef
        s2 = float(resid @ resid) / max(1, len(u) - x.shape[1])
        cov = s2 * np.linalg.inv(x.T @ x)
        rms[axis] = float(np.sqrt(s2)) / abs(base.gain[i])
        n0 = len(names_g)
        offset_c[i] = coef[n0 : n0 + order]
        for k in range(order):
            values[f"c{k + 1}_{axis}"] = float(coef[n0 + k])
            unc[f"c{k + 1}_{axis}"] = float(np.sqrt(cov[n0 + k, n0 + k]))
        if gain:
            gain_c[i] = coef[n0 + order :] / base.gain[i]
            for k in range(order):
                j = n0 + order + k
                values[f"d{k + 1}_{axis}"] = float(coef[j] / base.gain[i])
                unc[f"d{k + 1}_{axis}"] = float(np.sqrt(cov[j, j]) / abs(base.gain[i]))
    refusals += [
        f"the temperature fit's RMS residual on {axis} is {r:.4f} g, above {limits.max_residual_g:g} g: "
        "the sensor moved during the recording"
        for axis, r in rms.items()
        if not r <= limits.max_residual_g
    ]
    model = CalibrationModel(base.offset, base.gain, base.misalignment, base.temp_ref_c, offset_c, gain_c)
    drift_g = np.abs(_poly(temp, base.temp_ref_c, offset_c) / base.gain).max(axis=0) if temp.size else np.zeros(3)
    notes = [
        f"data spans {temp.min():.1f}..{temp.max():.1f} deg C around temp_ref_c {base.temp_ref_c:g}; "
        f"largest offset change {1e3 * float(drift_g.max()):.1f} mg"
        if temp.size
        else "no data"
    ]
    residuals = {}
    m = model.normalise(u, temp)
    for g, name in enumerate(names_g):
        residuals[str(name)] = float(1.0 - np.linalg.norm(m[inverse == g].mean(axis=0)))
    return FitResult(
        "temperature",
        model,
        values,
        unc,
        residuals,
        _delta_u(model, u, temp, limits.coverage),
        np.nan,
        refusals,
        notes,
    )


# ----------------------------------------------------------------------------- level


def fit_level(
    accel_tilt_g: ArrayLike,
    current_trim_roll_deg: float = 0.0,
    current_trim_pitch_deg: float = 0.0,
    *,
    limits: FitLimits = FitLimits(),
) -> FitResult:
    """Level step as a FitResult: the trim of ``level_trim_deg`` with its standard uncertainty.

    ``accel_tilt_g`` (N, 3): normalised tilt-frame samples (mount and current trim applied)
    while the vehicle stands level and still. u(trim) = std / sqrt(N) of each sample's angle.
    """
    m = np.asarray(accel_tilt_g, dtype=np.float64).reshape(-1, 3)
    if m.shape[0] < 2:
        raise CalibrationError(f"level: {m.shape[0]} sample(s); need at least 2")
    roll, pitch = level_trim_deg(m, current_trim_roll_deg, current_trim_pitch_deg)
    current = mount_rotation(_IDENTITY_AXES, current_trim_roll_deg, current_trim_pitch_deg)
    raw = m @ current  # untrimmed rows
    r_each = np.degrees(np.arctan2(raw[:, 1], raw[:, 2]))
    p_each = np.degrees(np.arctan2(raw[:, 0], np.hypot(raw[:, 1], raw[:, 2])))
    n = m.shape[0]
    values = {"trim_roll_deg": roll, "trim_pitch_deg": pitch}
    unc = {"trim_roll_deg": float(np.std(r_each) / np.sqrt(n)), "trim_pitch_deg": float(np.std(p_each) / np.sqrt(n))}
    residual = float(1.0 - np.linalg.norm(m.mean(axis=0)))
    refusals = _residual_checks({"level": residual}, limits)
    spread_deg = float(max(np.std(r_each), np.std(p_each)))
    if spread_deg > 2.0:
        refusals.append(f"the vehicle was not still: the angle spread is {spread_deg:.1f} deg (more than 2 deg)")
    worst = limits.coverage * float(np.hypot(*unc.values()))
    model = CalibrationModel(np.zeros(3), np.ones(3))
    return FitResult(
        "level",
        model,
        values,
        unc,
        {"level": residual},
        np.nan,
        worst,
        refusals,
        [],
        trim_deg=(roll, pitch),
    )
