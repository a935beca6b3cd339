"""The calibration model (docs/design.md §2, issue 3). PURE: no I/O, no state, no logging.

The model, per sample (U in the driver unit, sensor frame)::

    a(T) = a0 + sum_k c_k (T - T_ref)^k            offset, driver unit     (temperature: TCAL-like)
    s(T) = 1 + sum_k d_k (T - T_ref)^k             relative gain change
    m    = M @ (U - a(T)) / s(T)                   normalised specific force, g, sensor frame

with M = diag(1/b) for the paper's model (eq. 8, m_i = (U_i - a_i) / b_i), so that the paper's a,
b stay the special case; a misaligned chip has small off-diagonal terms in M.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from tiltlink.core.tilt import calibrate, calibration_struct
from tiltlink.errors import InputError


class CalibrationError(InputError):
    """A fit was refused (too few or too similar poses, gain near zero, residuals too large ...)."""


IDENTITY_AXES = ((1, 0, 0), (0, 1, 0), (0, 0, 1))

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
        return self.offset + temperature_poly(temp_c, self.temp_ref_c, self.offset_temp_coeffs)

    def gain_scale_at(self, temp_c: ArrayLike) -> np.ndarray:
        """s(temp), the relative gain at temp: (3,) or (N, 3)."""
        return 1.0 + temperature_poly(temp_c, self.temp_ref_c, self.gain_temp_coeffs)

    def normalise(self, u: ArrayLike, temp_c: ArrayLike | None = None) -> np.ndarray:
        """m (g, sensor frame) for a sample (3,) or block (N, 3); temp_c None: at the reference temperature.

        With T = I and no temperature terms this is ``tilt.normalise`` (eq. 8). The kernel's model
        (tilt.h calibrate_sample), as the pipeline runs it.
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


def temperature_poly(temp_c: ArrayLike, temp_ref_c: float, coeffs: np.ndarray) -> np.ndarray:
    """sum_k coeffs[:, k] (temp - ref)^(k+1): (3,) for a scalar temperature, (N, 3) for (N,)."""
    dt = np.asarray(temp_c, dtype=np.float64) - temp_ref_c
    powers = np.stack([dt ** (k + 1) for k in range(coeffs.shape[1])], axis=-1)  # (..., K)
    return powers @ coeffs.T


__all__ = ["CalibrationError", "CalibrationModel", "IDENTITY_AXES", "temperature_poly"]
