"""The reports ``tiltlink calibrate`` prints: the fitted constants, their uncertainties, the verdict."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

import tiltlink.calibration as cal
from tiltlink.calibration import FitResult
from tiltlink.config import Config


def format_report(result: FitResult, config: Config) -> str:
    """A short human report: constants with uncertainties, residual per pose, delta_u, worst error, verdict."""
    lines = [f"calibration: {result.method}"]
    for key, value in result.values.items():
        u = result.uncertainties.get(key, float("nan"))
        lines.append(f"  {key:<15} = {value:+.6g}  (u = {u:.2g})")
    if result.residuals_g:
        lines.append("  residual per pose (1 - |m|, g):")
        for label, r in result.residuals_g.items():
            lines.append(f"    {label:<24} {r:+.5f}")
    if np.isfinite(result.delta_u):
        lines.append(
            f"  delta_u (eq. 13, 3 x std of |m|) = {result.delta_u:.4f} (configured {config.calibration.delta_u:g})"
        )
    if np.isfinite(result.worst_angle_error_deg):
        lines.append(f"  worst-case angle error over the sphere (3 u) = {result.worst_angle_error_deg:.3f} deg")
    for note in result.notes:
        lines.append(f"  note: {note}")
    return _with_verdict(lines, result.refusals)


def format_gyro_report(result: cal.GyroBiasResult) -> str:
    """The bias per axis (rad/s and deg/s) with its uncertainty, the spreads seen, and the verdict."""
    span = f" over {result.duration_s:.1f} s" if np.isfinite(result.duration_s) else ""
    lines = ["calibration: gyro (bias at rest, chip axes)", f"  {result.samples} samples{span}"]
    for i, axis in enumerate("xyz"):
        b, u = result.bias_rad_s[i], result.uncertainty_rad_s[i]
        lines.append(
            f"  bias_{axis} = {b:+.6f} rad/s ({np.degrees(b):+.4f} deg/s)"
            f"  (u = {u:.2g} rad/s, {np.degrees(u):.2g} deg/s)"
        )
    lines.append(
        "  rate spread (deg/s): "
        + ", ".join(f"{np.degrees(v):.3f}" for v in result.gyro_std_rad_s)
        + "; specific-force spread (g): "
        + ", ".join(f"{v:.4f}" for v in result.accel_std_g)
    )
    return _with_verdict(lines, result.refusals)


def _with_verdict(lines: list[str], refusals: Sequence[str]) -> str:
    """The report's lines, then the verdict: accepted, or REFUSED with each reason."""
    verdict = ["  verdict: REFUSED", *(f"    - {r}" for r in refusals)] if refusals else ["  verdict: accepted"]
    return "\n".join([*lines, *verdict]) + "\n"


__all__ = [
    "format_gyro_report",
    "format_report",
]
