"""The tilt math of Łuczak (PAR 7-8/2008), eq. 8-13, and the aeronautical attitude of docs/design.md §5.

Pure functions over numpy arrays: no I/O, no state. Each takes one sample ``(3,)`` or a block
``(N, 3)`` and returns arrays of the matching shape. The equations themselves are the kernel's
(tiltlink/core/tilt.h), the one implementation the pipeline runs too. Frames are named in the
arguments: ``*_sensor`` is the chip's own axes, ``*_tilt`` the vehicle's FLU tilt frame.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from tiltlink.core._kernel import ffi, lib
from tiltlink.core.ticks import REASON_OF_CODE

_MAX_TEMP_TERMS = 4  # kernel.h tl_calibration.offset_temp's columns


def calibration_struct(
    offset: ArrayLike,
    gain: ArrayLike,
    misalignment: ArrayLike | None = None,
    temp_ref_c: float = 25.0,
    offset_temp_coeffs: ArrayLike | None = None,
    gain_temp_coeffs: ArrayLike | None = None,
) -> object:
    """The kernel's ``tl_calibration`` for a model (eq. 8 when the misalignment is I and no temperature terms)."""
    c = ffi.new("tl_calibration *")
    c.offset = np.broadcast_to(np.asarray(offset, dtype=np.float64), (3,)).tolist()
    c.gain = np.broadcast_to(np.asarray(gain, dtype=np.float64), (3,)).tolist()
    t = np.eye(3) if misalignment is None else np.asarray(misalignment, dtype=np.float64).reshape(3, 3)
    for i in range(3):
        c.misalignment[i] = t[i].tolist()
    c.temp_ref_c = float(temp_ref_c)
    columns = 0
    for name, coeffs in (("offset_temp", offset_temp_coeffs), ("gain_temp", gain_temp_coeffs)):
        d = np.zeros((3, 0)) if coeffs is None else np.asarray(coeffs, dtype=np.float64).reshape(3, -1)
        if not np.any(d):
            continue
        if d.shape[1] > _MAX_TEMP_TERMS:
            raise ValueError(f"calibration: {d.shape[1]} temperature terms, the kernel takes at most {_MAX_TEMP_TERMS}")
        padded = np.zeros((3, _MAX_TEMP_TERMS))
        padded[:, : d.shape[1]] = d
        for i in range(3):
            getattr(c, name)[i] = padded[i].tolist()
        columns = max(columns, d.shape[1])
    c.temp_terms = columns
    c.paper_eq8 = int(np.array_equal(t, np.eye(3)))
    return c


def calibrate(calibration: object, u: ArrayLike, temp_c: ArrayLike | None = None) -> np.ndarray:
    """m (g, sensor frame) of raw samples (3,) or (N, 3) through a ``calibration_struct`` (tilt.h)."""
    raw = np.asarray(u, dtype=np.float64)
    rows = np.ascontiguousarray(raw.reshape(-1, 3))
    out = np.empty_like(rows)
    temp = ffi.NULL
    if temp_c is not None:
        temp_rows = np.ascontiguousarray(np.broadcast_to(np.asarray(temp_c, dtype=np.float64), raw.shape[:-1]))
        temp = ffi.from_buffer("double[]", temp_rows.reshape(-1))
    lib.tl_calibrate(
        calibration, ffi.from_buffer("double[]", rows), temp, rows.shape[0], ffi.from_buffer("double[]", out)
    )
    return out.reshape(raw.shape)


def normalise(u: ArrayLike, offset: ArrayLike, gain: ArrayLike) -> np.ndarray:
    """Paper eq. 8: m_i = (U_i - a_i) / b_i. U, a, b in the driver unit; m in g (sensor frame). A sample or (N, 3)."""
    return calibrate(calibration_struct(offset, gain), u)


def normalise_matrix(u: ArrayLike, offset: ArrayLike, matrix: ArrayLike) -> np.ndarray:
    """The full model m = M @ (U - a) (issue 3); M = diag(1/b) is eq. 8. U, a in the driver unit; M in 1/unit.

    A sample (3,) or each row of a block (N, 3); m in g, sensor frame.
    """
    m = np.asarray(matrix, dtype=np.float64)
    c = calibration_struct(offset, np.ones(3), m)
    c.paper_eq8 = 0  # M itself, whatever it is
    return calibrate(c, u)


def mount_rotation(axes_tilt: ArrayLike, trim_roll_deg: float = 0.0, trim_pitch_deg: float = 0.0) -> np.ndarray:
    """The 3x3 matrix R with m_tilt = R @ m_sensor: the mount (docs/design.md §1), then the level trim.

    ``axes_tilt`` is three rows, the tilt-frame direction of the chip's x, y and z axes
    (``tiltlink.config.mount_matrix``). The trim is the roll and pitch (docs/design.md §5 sense) that the
    mounted chip reads while the vehicle is level; it is removed, so a level vehicle reads level.
    That reading is m = Rx(-roll) Ry(pitch) e_z, so the trim applies Ry(-pitch) Rx(roll).
    """
    m_mount = np.asarray(axes_tilt, dtype=np.float64).T  # columns: chip axes in the tilt frame
    r, p = np.radians(trim_roll_deg), np.radians(trim_pitch_deg)
    cr, sr, cp, sp = np.cos(r), np.sin(r), np.cos(p), np.sin(p)
    undo_roll = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])  # Rx(roll)
    undo_pitch = np.array([[cp, 0.0, -sp], [0.0, 1.0, 0.0], [sp, 0.0, cp]])  # Ry(-pitch)
    return undo_pitch @ undo_roll @ m_mount


def to_tilt_frame(m_sensor: ArrayLike, rotation: ArrayLike) -> np.ndarray:
    """m_tilt = R @ m_sensor for a sample (3,) or each row of a block (N, 3). Non-finite stays non-finite."""
    with np.errstate(invalid="ignore"):
        return np.asarray(m_sensor, dtype=np.float64) @ np.asarray(rotation, dtype=np.float64).T


def norm(m: ArrayLike) -> np.ndarray:
    """|m| of a sample (scalar array) or of each row of a block (N,)."""
    return np.linalg.norm(np.asarray(m, dtype=np.float64), axis=-1)


def validity_reason(m: ArrayLike, delta_u: float) -> np.ndarray:
    """Paper eq. 13: valid when 1 - ΔU < |m| < 1 + ΔU (strict). Returns "" (valid) or the reason.

    Non-finite components are reason "nonfinite" (checked first). Returns a str array of
    shape () for a sample, (N,) for a block (tilt.h luczak_eq13_reason).
    """
    rows, shape = _rows(m)
    codes = np.empty(rows.shape[0], dtype=np.int8)
    lib.tl_tilt_reasons(
        ffi.from_buffer("double[]", rows), rows.shape[0], float(delta_u), ffi.from_buffer("int8_t[]", codes)
    )
    return REASON_OF_CODE[codes].reshape(shape)


def _rows(m: ArrayLike) -> tuple[np.ndarray, tuple[int, ...]]:
    """(N, 3) C-contiguous float64 rows of a sample (3,) or a block (..., 3), and the leading shape."""
    a = np.asarray(m, dtype=np.float64)
    return np.ascontiguousarray(a.reshape(-1, 3)), a.shape[:-1]


def _attitude(m_tilt: ArrayLike) -> tuple[tuple[int, ...], np.ndarray]:
    """tilt.h tilt_attitude of each m: (shape, (5 + 4, N) rows: pitch_deg, roll_deg, mav roll, mav pitch, q)."""
    rows, shape = _rows(m_tilt)
    n = rows.shape[0]
    out = np.empty((4, n))
    q = np.empty((n, 4))
    lib.tl_tilt_angles(
        ffi.from_buffer("double[]", rows),
        n,
        *(ffi.from_buffer("double[]", out[i]) for i in range(4)),
        ffi.from_buffer("double[]", q),
    )
    return shape, out, q


def seed_angles_deg(m_tilt: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Paper eq. 9-12: full-range pitch (alpha3) and roll (beta3) in degrees, m in the tilt frame (FLU).

    alpha2 = arctan(mx / sqrt(my^2 + mz^2)), beta2 = arctan(my / sqrt(mx^2 + mz^2))   (9), (10)
    alpha3 = alpha2 if mz >= 0, 180 - alpha2 if mz < 0 and alpha2 >= 0, -180 - alpha2 otherwise (11)
    and beta3 the same with beta2 (12). With mz < 0 and alpha2 = 0 (also -0.0) the result is +180,
    as in eq. 11. Each angle is in [-180, 180]; they are not a rotation sequence (upside-down level
    is (180, 180)). Computed by the kernel (tilt.h luczak_eq9_10, luczak_eq11_12_full_range).
    """
    shape, out, _ = _attitude(m_tilt)
    return out[0].reshape(shape), out[1].reshape(shape)


def mav_roll_pitch_rad(m_tilt: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """docs/design.md §5: aeronautical roll phi = atan2(my, mz) in (-pi, pi], pitch theta = eq. 9's alpha2.

    m in the tilt frame (FLU); angles in radians, for the FRD body frame of MAVLink ATTITUDE.
    A level vehicle upside-down reads roll = pi (not -pi).
    """
    shape, out, _ = _attitude(m_tilt)
    return out[2].reshape(shape), out[3].reshape(shape)


def attitude_quaternion(m_tilt: ArrayLike) -> np.ndarray:
    """The zero-yaw quaternion of each m (tilt frame), as a tick computes it: that of
    ``zero_yaw_quaternion(*mav_roll_pitch_rad(m_tilt))``, from m's components by the half-angle formulas
    (tilt.h zero_yaw_quaternion_of). Shape (..., 4).
    """
    shape, _, q = _attitude(m_tilt)
    return q.reshape((*shape, 4))


def zero_yaw_quaternion(roll_rad: ArrayLike, pitch_rad: ArrayLike) -> np.ndarray:
    """docs/design.md §5: (w, x, y, z) = [c(phi/2)c(th/2), s(phi/2)c(th/2), c(phi/2)s(th/2), -s(phi/2)s(th/2)].

    The rotation from the FRD body frame to the level (NED) frame for yaw 0 with the ZYX
    (yaw-pitch-roll) sequence, as ATTITUDE_QUATERNION q1..q4. Shape (..., 4).
    """
    roll, pitch = np.broadcast_arrays(np.asarray(roll_rad, dtype=np.float64), np.asarray(pitch_rad, dtype=np.float64))
    r, p = np.ascontiguousarray(roll.reshape(-1)), np.ascontiguousarray(pitch.reshape(-1))
    q = np.empty((r.shape[0], 4))
    lib.tl_quaternion(
        ffi.from_buffer("double[]", r), ffi.from_buffer("double[]", p), r.shape[0], ffi.from_buffer("double[]", q)
    )
    return q.reshape((*roll.shape, 4))


def tilt_to_frd(v_tilt: ArrayLike) -> np.ndarray:
    """A vector (or axial vector such as a rate) from the tilt frame (FLU) to the body frame (FRD)."""
    v = np.asarray(v_tilt, dtype=np.float64)
    return v * np.array([1.0, -1.0, -1.0])


def gravity_from_roll_pitch(roll_rad: ArrayLike, pitch_rad: ArrayLike) -> np.ndarray:
    """Inverse of docs/design.md §5: m_tilt = (sin th, sin phi cos th, cos phi cos th) for a vehicle at rest."""
    roll = np.asarray(roll_rad, dtype=np.float64)
    pitch = np.asarray(pitch_rad, dtype=np.float64)
    return np.stack([np.sin(pitch), np.sin(roll) * np.cos(pitch), np.cos(roll) * np.cos(pitch)], axis=-1)


def predict_forward(
    m_tilt: np.ndarray, rate_frd_rad_s: np.ndarray, delay_s: np.ndarray, limit_deg: float, deadband_deg_s: float = 0.0
) -> np.ndarray:
    """Lag compensation (tilt.h predict_forward): m turned forward by the body rate over the delay, at most limit_deg.

    dm/dt = -omega x m = m x omega, so over a delay tau the gravity direction moves by
    theta = |omega| tau about -omega_hat (Rodrigues), which keeps |m|. (K, 3) rows; omega FRD, rad/s.
    Below ``deadband_deg_s`` w0 the rate is shrunk to |omega| (1 - (w0 / |omega|)^2), zero at and below w0.
    """
    m = np.asarray(m_tilt, dtype=np.float64)
    rows = np.array(np.atleast_2d(m), dtype=np.float64, order="C")
    rates = np.ascontiguousarray(np.broadcast_to(np.asarray(rate_frd_rad_s, dtype=np.float64), rows.shape))
    tau = np.ascontiguousarray(np.broadcast_to(np.asarray(delay_s, dtype=np.float64), rows.shape[:1]))
    lag = ffi.new("tl_lag_settings *")
    lag.enabled, lag.limit_rad, lag.deadband_rad_s = 1, math.radians(limit_deg), math.radians(deadband_deg_s)
    lib.tl_predict_forward(
        ffi.from_buffer("double[]", rows),
        ffi.from_buffer("double[]", rates),
        ffi.from_buffer("double[]", tau),
        rows.shape[0],
        lag,
    )
    return rows.reshape(m.shape)


__all__ = [
    "attitude_quaternion",
    "calibrate",
    "calibration_struct",
    "gravity_from_roll_pitch",
    "mav_roll_pitch_rad",
    "mount_rotation",
    "norm",
    "normalise",
    "normalise_matrix",
    "predict_forward",
    "seed_angles_deg",
    "tilt_to_frd",
    "to_tilt_frame",
    "validity_reason",
    "zero_yaw_quaternion",
]
