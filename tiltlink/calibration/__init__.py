"""Calibration (docs/design.md §2): the model and its fits. PURE: no I/O, no state, no logging.

``model`` is the per-sample model; ``results`` what a fit takes and gives; ``fits`` the paper's sweep and
three-position fits and the pose fit; ``temperature`` the temperature fit; ``level`` the level trim;
``align`` the level trim from the autopilot's attitude; ``gyro`` the gyro's bias at rest.
"""

from tiltlink.calibration.align import align_trim_deg, fit_align
from tiltlink.calibration.fits import (
    THREE_POSES,
    delta_u_from_samples,
    distinct_poses,
    fit_poses,
    fit_sweep,
    fit_three,
    separation_deg,
    sweep_reference_g,
)
from tiltlink.calibration.gyro import GyroBiasLimits, GyroBiasResult, fit_gyro_bias
from tiltlink.calibration.level import fit_level, level_trim_deg
from tiltlink.calibration.model import IDENTITY_AXES, CalibrationError, CalibrationModel, temperature_poly
from tiltlink.calibration.results import (
    FitLimits,
    FitResult,
    Pose,
    common_checks,
    fitted_delta_u,
    residual_checks,
    worst_angle_uncertainty_deg,
)
from tiltlink.calibration.temperature import fit_temperature

__all__ = [
    "CalibrationError",
    "CalibrationModel",
    "FitLimits",
    "FitResult",
    "GyroBiasLimits",
    "GyroBiasResult",
    "IDENTITY_AXES",
    "Pose",
    "THREE_POSES",
    "align_trim_deg",
    "common_checks",
    "delta_u_from_samples",
    "distinct_poses",
    "fit_align",
    "fit_gyro_bias",
    "fit_level",
    "fit_poses",
    "fit_sweep",
    "fit_temperature",
    "fit_three",
    "fitted_delta_u",
    "level_trim_deg",
    "residual_checks",
    "separation_deg",
    "sweep_reference_g",
    "temperature_poly",
    "worst_angle_uncertainty_deg",
]
