"""``fit_temperature``: TCAL-like offset and gain polynomials in temperature, from still poses."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from tiltlink.calibration.model import CalibrationError, CalibrationModel, temperature_poly
from tiltlink.calibration.results import FitLimits, FitResult, fitted_delta_u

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
    drift_g = (
        np.abs(temperature_poly(temp, base.temp_ref_c, offset_c) / base.gain).max(axis=0) if temp.size else np.zeros(3)
    )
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
        fitted_delta_u(model, u, temp, limits.coverage),
        np.nan,
        refusals,
        notes,
    )


__all__ = ["fit_temperature"]
