"""What a calibration fit takes and gives: its limits, a still pose, its result, and the checks every fit applies."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from tiltlink.calibration.model import CalibrationError, CalibrationModel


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


def fitted_delta_u(model: CalibrationModel, u: np.ndarray, temp_c: np.ndarray | None, coverage: float) -> float:
    """docs/design.md §2: delta_u = coverage * std(|m|) over the raw calibration samples."""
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


def common_checks(model: CalibrationModel, values: dict[str, float], limits: FitLimits) -> list[str]:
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


def residual_checks(residuals_g: dict[str, float], limits: FitLimits, what: str = "pose") -> list[str]:
    return [
        f"{what} {label!r} residual {r:+.4f} g exceeds {limits.max_residual_g:g} g: it moved, was not still, "
        "or the model does not fit"
        for label, r in residuals_g.items()
        if not abs(r) <= limits.max_residual_g
    ]


__all__ = [
    "FitLimits",
    "FitResult",
    "Pose",
    "common_checks",
    "fitted_delta_u",
    "residual_checks",
    "worst_angle_uncertainty_deg",
]
