"""The level trim from the autopilot (issue 20, ``tiltlink calibrate align``): the trim that makes tiltlink agree.

At rest, a mount that is not perfectly aligned shows as a constant difference between tiltlink's
gravity direction and the autopilot's (tiltlink/core/crosscheck.py). The level trim
(docs/design.md §1) that takes it out is the (roll, pitch) with
``mount_rotation(IDENTITY_AXES, roll, pitch) @ u_i ≈ a_i`` for every pair: u_i tiltlink's reading
without its current trim, a_i the autopilot's direction, both unit vectors in the tilt frame
(FLU). A yaw misalignment of the mount is not a trim: it is unobservable on a level vehicle and
left in the residual elsewhere.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from tiltlink.calibration.model import IDENTITY_AXES, CalibrationError, CalibrationModel
from tiltlink.calibration.results import FitLimits, FitResult, residual_checks
from tiltlink.core.tilt import mav_roll_pitch_rad, mount_rotation

MAX_SPREAD_DEG = 2.0  # the difference moving more than this (std) over the samples: not at rest
_ITERATIONS = 20
_STEP_DEG = 1e-4  # numerical Jacobian step


def _unit_rows(v: ArrayLike, what: str) -> np.ndarray:
    rows = np.asarray(v, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] != 3:
        raise CalibrationError(f"align: {what} must be an (N, 3) block, got shape {rows.shape}")
    length = np.linalg.norm(rows, axis=1, keepdims=True)
    if not np.all(np.isfinite(rows)) or np.any(length < 1e-9):
        raise CalibrationError(f"align: {what} has a non-finite or zero row")
    return rows / length


def _residuals(trim_deg: np.ndarray, u: np.ndarray, a: np.ndarray) -> np.ndarray:
    """(3N,) T(roll, pitch) u_i - a_i, stacked."""
    return (u @ mount_rotation(IDENTITY_AXES, *trim_deg).T - a).reshape(-1)


def align_trim_deg(
    accel_tilt_g: ArrayLike,
    autopilot_tilt: ArrayLike,
    current_trim_roll_deg: float = 0.0,
    current_trim_pitch_deg: float = 0.0,
) -> tuple[tuple[float, float], np.ndarray]:
    """Least squares: the trim (roll, pitch) in degrees, and the (N,) angles (deg) left between the pairs.

    ``accel_tilt_g`` (N, 3): tiltlink's filtered readings as the pipeline makes them (mount and the
    *current* trim applied); ``autopilot_tilt`` (N, 3): the autopilot's gravity direction at the same
    times (``CrossCheckOutput.autopilot_tilt``). The current trim is undone first, so the result
    replaces it. Gauss-Newton from the difference of the mean readings' roll and pitch.
    """
    m = _unit_rows(accel_tilt_g, "tiltlink's readings")
    a = _unit_rows(autopilot_tilt, "the autopilot's directions")
    if m.shape != a.shape:
        raise CalibrationError(f"align: {m.shape[0]} readings for {a.shape[0]} autopilot directions")
    current = mount_rotation(IDENTITY_AXES, current_trim_roll_deg, current_trim_pitch_deg)
    u = m @ current  # rows of current.T @ m: the readings without the current trim
    mean_u, mean_a = u.mean(axis=0), a.mean(axis=0)
    start = np.subtract(mav_roll_pitch_rad(mean_u), mav_roll_pitch_rad(mean_a))  # roll and pitch differences
    trim = np.degrees(start)
    for _ in range(_ITERATIONS):
        r0 = _residuals(trim, u, a)
        jac = np.column_stack(
            [
                (_residuals(trim + step, u, a) - _residuals(trim - step, u, a)) / (2 * _STEP_DEG)
                for step in np.eye(2) * _STEP_DEG
            ]
        )
        delta, *_ = np.linalg.lstsq(jac, -r0, rcond=None)
        trim = trim + delta
        if np.max(np.abs(delta)) < 1e-9:
            break
    aligned = u @ mount_rotation(IDENTITY_AXES, *trim).T
    left = np.degrees(np.arctan2(np.linalg.norm(np.cross(aligned, a), axis=1), np.sum(aligned * a, axis=1)))
    return (float(trim[0]), float(trim[1])), left


def fit_align(
    accel_tilt_g: ArrayLike,
    autopilot_tilt: ArrayLike,
    current_trim_roll_deg: float = 0.0,
    current_trim_pitch_deg: float = 0.0,
    *,
    limits: FitLimits = FitLimits(),
) -> FitResult:
    """``align_trim_deg`` as a FitResult, with the standard uncertainty of each trim angle.

    u(trim) = sqrt(diag(s² (JᵀJ)⁻¹)), s² the residual variance per component (2N - 2 degrees of
    freedom: two directions per pair), J the residuals' Jacobian in degrees. It treats the samples
    as independent (as ``fit_level`` does); filtered ticks are correlated over about the filter's
    settling time, so take them spread over the rest, or read it as a lower bound. Refused when
    the samples moved (spread of the difference above MAX_SPREAD_DEG), when |m| is off (the
    common residual check) or when the trim exceeds 45 deg.
    """
    m = np.asarray(accel_tilt_g, dtype=np.float64)
    if m.ndim != 2 or m.shape[0] < 2:
        raise CalibrationError(f"align: {m.shape[0] if m.ndim == 2 else 0} sample(s); need at least 2")
    (roll, pitch), left = align_trim_deg(m, autopilot_tilt, current_trim_roll_deg, current_trim_pitch_deg)
    n = m.shape[0]
    u = _unit_rows(m, "tiltlink's readings") @ mount_rotation(
        IDENTITY_AXES, current_trim_roll_deg, current_trim_pitch_deg
    )
    a = _unit_rows(autopilot_tilt, "the autopilot's directions")
    trim = np.array([roll, pitch])
    residual = _residuals(trim, u, a)
    jac = np.column_stack(
        [
            (_residuals(trim + step, u, a) - _residuals(trim - step, u, a)) / (2 * _STEP_DEG)
            for step in np.eye(2) * _STEP_DEG
        ]
    )
    s2 = float(residual @ residual) / max(2 * n - 2, 1)
    covariance = s2 * np.linalg.inv(jac.T @ jac)
    unc = {"trim_roll_deg": float(np.sqrt(covariance[0, 0])), "trim_pitch_deg": float(np.sqrt(covariance[1, 1]))}
    values = {"trim_roll_deg": roll, "trim_pitch_deg": pitch}
    norm_residual = float(1.0 - np.linalg.norm(m.mean(axis=0)))
    refusals = residual_checks({"align": norm_residual}, limits)
    spread_deg = float(np.std(left))
    if spread_deg > MAX_SPREAD_DEG:
        refusals.append(
            f"the vehicle was not still: the difference spreads by {spread_deg:.1f} deg (more than {MAX_SPREAD_DEG:g})"
        )
    if abs(roll) > 45 or abs(pitch) > 45:
        refusals.append(f"the trim (roll {roll:.1f}, pitch {pitch:.1f} deg) is beyond 45 deg: check [mount] axes")
    notes = [f"difference after the trim: median {np.median(left):.3f} deg, max {np.max(left):.3f} deg"]
    return FitResult(
        "align",
        CalibrationModel(np.zeros(3), np.ones(3)),
        values,
        unc,
        {"align": norm_residual},
        np.nan,
        limits.coverage * float(np.hypot(*unc.values())),
        refusals,
        notes,
        trim_deg=(roll, pitch),
    )


__all__ = ["MAX_SPREAD_DEG", "align_trim_deg", "fit_align"]
