"""The level trim (docs/design.md §1): ``level_trim_deg`` from filtered samples at rest, and ``fit_level``."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from tiltlink.calibration.model import IDENTITY_AXES, CalibrationError, CalibrationModel
from tiltlink.calibration.results import FitLimits, FitResult, residual_checks
from tiltlink.core.tilt import mav_roll_pitch_rad, mount_rotation


def level_trim_deg(
    accel_tilt_g: ArrayLike,
    current_trim_roll_deg: float = 0.0,
    current_trim_pitch_deg: float = 0.0,
) -> tuple[float, float]:
    """Level step (docs/design.md §1): the mount trim (roll, pitch) in degrees that makes a level vehicle read 0.

    ``accel_tilt_g`` is the normalised reading in the tilt frame (FLU), as the pipeline makes it
    (mount and the *current* trim applied): one sample (3,), or a block (N, 3) which is averaged.
    The current trim is undone first, so the result replaces it (it is not an increment). The
    trim is the docs/design.md §5 roll phi = atan2(my, mz) and pitch theta = atan2(mx, sqrt(my^2 + mz^2)) of
    the untrimmed reading, the convention of ``tiltlink.core.tilt.mount_rotation``: with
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
    current = mount_rotation(IDENTITY_AXES, current_trim_roll_deg, current_trim_pitch_deg)
    roll_rad, pitch_rad = mav_roll_pitch_rad(current.T @ m)  # of the reading without the current trim
    roll_deg, pitch_deg = float(np.degrees(roll_rad)), float(np.degrees(pitch_rad))
    if abs(roll_deg) > 45 or abs(pitch_deg) > 45:
        raise CalibrationError(
            f"level trim: the vehicle reads roll {roll_deg:.1f} deg, pitch {pitch_deg:.1f} deg; a trim must be "
            "within 45 deg (is the vehicle level and [mount] axes right?)"
        )
    return roll_deg, pitch_deg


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
    current = mount_rotation(IDENTITY_AXES, current_trim_roll_deg, current_trim_pitch_deg)
    raw = m @ current  # untrimmed rows
    r_each, p_each = np.degrees(mav_roll_pitch_rad(raw))
    n = m.shape[0]
    values = {"trim_roll_deg": roll, "trim_pitch_deg": pitch}
    unc = {"trim_roll_deg": float(np.std(r_each) / np.sqrt(n)), "trim_pitch_deg": float(np.std(p_each) / np.sqrt(n))}
    residual = float(1.0 - np.linalg.norm(m.mean(axis=0)))
    refusals = residual_checks({"level": residual}, limits)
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


__all__ = ["fit_level", "level_trim_deg"]
