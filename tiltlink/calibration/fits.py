"""The paper's fits and the pose fit: ``fit_sweep`` (eq. 5-7, linear least squares), ``fit_three`` (the paper's
quick method) and ``fit_poses`` (six-plus still poses, |m| = 1, with the cross-axis terms from nine)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from tiltlink.calibration.model import CalibrationError, CalibrationModel
from tiltlink.calibration.results import (
    FitLimits,
    FitResult,
    Pose,
    common_checks,
    fitted_delta_u,
    residual_checks,
    worst_angle_uncertainty_deg,
)

# ----------------------------------------------------------------------------- sweep (paper eq. 5-7)


def fit_sweep(
    u: ArrayLike,
    f_sensor: ArrayLike,
    *,
    cross_axis: bool = True,
    limits: FitLimits = FitLimits(),
) -> FitResult:
    """The paper's regression over tilt sweeps with known reference angles (docs/design.md §2).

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
    refusals += common_checks(model, values, limits)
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
        fitted_delta_u(model, u, None, limits.coverage),
        worst,
        refusals,
        notes,
    )


def sweep_reference_g(alpha_deg: ArrayLike, beta_deg: ArrayLike) -> np.ndarray:
    """Tilt-frame unit specific force for the paper's sweeps: pitch alpha (roll 0) or roll beta (pitch 0).

    docs/design.md §2: in the pitch sweep U_x = a_x + b_x sin(alpha), U_z = a_z + b_z cos(alpha); in the roll
    sweep U_y = a_y + b_y sin(beta), U_z = a_z + b_z cos(beta). A row with both angles non-zero is
    the general pose (sin a, sin b cos a, cos b cos a) of docs/design.md §5 (pitch alpha, roll beta).
    """
    a = np.radians(np.asarray(alpha_deg, dtype=np.float64))
    b = np.radians(np.asarray(beta_deg, dtype=np.float64))
    return np.stack([np.sin(a), np.sin(b) * np.cos(a), np.cos(b) * np.cos(a)], axis=-1)


# ----------------------------------------------------------------------------- three positions


THREE_POSES = ("level", "pitch90", "roll90")


def fit_three(poses: dict[str, Pose], *, limits: FitLimits = FitLimits()) -> FitResult:
    """The paper's quick method (docs/design.md §2): level, vertical in the pitch plane, vertical in the roll plane.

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
    refusals = common_checks(model, values, limits)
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
    refusals += residual_checks(residuals, limits)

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
    """docs/design.md §2 delta_u: coverage * std(|m|) over raw still samples, with the fitted model."""
    temp = None if temp_c is None else np.asarray(temp_c, dtype=np.float64)
    return fitted_delta_u(model, np.asarray(u, dtype=np.float64).reshape(-1, 3), temp, coverage)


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
    refusals += common_checks(model, values, limits)
    refusals += residual_checks(residuals, limits)
    worst = np.inf
    if not refusals:
        worst = limits.coverage * worst_angle_uncertainty_deg(params, cov, _poses_model, model)
    return FitResult("poses", model, values, unc, residuals, np.nan, worst, refusals, notes)


__all__ = [
    "THREE_POSES",
    "delta_u_from_samples",
    "distinct_poses",
    "fit_poses",
    "fit_sweep",
    "fit_three",
    "separation_deg",
    "sweep_reference_g",
]
