"""The tilt math of Łuczak (PAR 7-8/2008), eq. 8-13, and the aeronautical attitude of SPEC §5.

Pure functions over numpy: no I/O, no state. Each takes one sample ``(3,)`` or a block
``(N, 3)`` with the same body and returns arrays of the matching shape. Frames are named in the
arguments: ``*_sensor`` is the chip's own axes, ``*_tilt`` the vehicle's FLU tilt frame.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from tiltlink.samples import REASON_NONFINITE, REASON_NORM_HIGH, REASON_NORM_LOW, REASON_VALID


def normalise(u: ArrayLike, offset: ArrayLike, gain: ArrayLike) -> np.ndarray:
    """Paper eq. 8: m_i = (U_i - a_i) / b_i. U, a, b in the driver unit; m in g (sensor frame)."""
    u = np.asarray(u, dtype=np.float64)
    return (u - np.asarray(offset, dtype=np.float64)) / np.asarray(gain, dtype=np.float64)


def normalise_matrix(u: ArrayLike, offset: ArrayLike, matrix: ArrayLike) -> np.ndarray:
    """The full model m = M @ (U - a) (issue 3); M = diag(1/b) is eq. 8. U, a in the driver unit; M in 1/unit.

    A sample (3,) or each row of a block (N, 3); m in g, sensor frame.
    """
    u = np.asarray(u, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return (u - np.asarray(offset, dtype=np.float64)) @ np.asarray(matrix, dtype=np.float64).T


def mount_rotation(axes_tilt: ArrayLike, trim_roll_deg: float = 0.0, trim_pitch_deg: float = 0.0) -> np.ndarray:
    """The 3x3 matrix R with m_tilt = R @ m_sensor: the mount (SPEC §1), then the level trim.

    ``axes_tilt`` is three rows, the tilt-frame direction of the chip's x, y and z axes
    (``tiltlink.config.mount_matrix``). The trim is the roll and pitch (SPEC §5 sense) that the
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
    shape () for a sample, (N,) for a block.
    """
    m = np.asarray(m, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        n = np.linalg.norm(m, axis=-1)
        finite = np.all(np.isfinite(m), axis=-1)
        low = n <= 1.0 - delta_u
        high = n >= 1.0 + delta_u
    return np.where(
        ~finite,
        REASON_NONFINITE,
        np.where(low, REASON_NORM_LOW, np.where(high, REASON_NORM_HIGH, REASON_VALID)),
    ).astype(object)


def _sign_of_z(mz: np.ndarray) -> np.ndarray:
    """s = +1 if mz >= 0 else -1 (SPEC §4). A negative zero counts as >= 0, like +0."""
    return np.where(mz >= 0.0, 1.0, -1.0)


def seed_angles_deg(m_tilt: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Paper eq. 9-12: full-range pitch (alpha3) and roll (beta3) in degrees, m in the tilt frame (FLU).

    alpha2 = arctan(mx / sqrt(my^2 + mz^2)), beta2 = arctan(my / sqrt(mx^2 + mz^2))   (9), (10)
    alpha3 = alpha2 if mz >= 0, 180 - alpha2 if mz < 0 and alpha2 >= 0, -180 - alpha2 otherwise (11)
    and beta3 the same with beta2 (12). Written as atan2(mx, s*sqrt(my^2+mz^2)) with s = sign(mz)
    (+1 for mz >= 0). With mz < 0 and alpha2 = 0 (also -0.0) the result is +180, as in eq. 11.
    Each angle is in [-180, 180]; they are not a rotation sequence (upside-down level is (180, 180)).
    """
    m = np.asarray(m_tilt, dtype=np.float64)
    mx, my, mz = m[..., 0], m[..., 1], m[..., 2]
    s = _sign_of_z(mz)
    alpha2 = np.arctan2(mx, np.hypot(my, mz))  # denominator >= 0, so this is arctan(mx / ...)
    beta2 = np.arctan2(my, np.hypot(mx, mz))
    alpha3 = np.where(s > 0, alpha2, np.where(alpha2 >= 0, np.pi - alpha2, -np.pi - alpha2))
    beta3 = np.where(s > 0, beta2, np.where(beta2 >= 0, np.pi - beta2, -np.pi - beta2))
    return np.degrees(alpha3), np.degrees(beta3)


def mav_roll_pitch_rad(m_tilt: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """SPEC §5: aeronautical roll phi = atan2(my, mz) in (-pi, pi], pitch theta = atan2(mx, sqrt(my^2+mz^2)).

    m in the tilt frame (FLU); angles in radians, for the FRD body frame of MAVLink ATTITUDE.
    A level vehicle upside-down reads roll = pi (not -pi).
    """
    m = np.asarray(m_tilt, dtype=np.float64)
    mx, my, mz = m[..., 0], m[..., 1], m[..., 2]
    roll = np.arctan2(my, mz)
    roll = np.where(roll <= -np.pi, np.pi, roll)  # atan2(-0.0, -1) = -pi: fold to the half-open range
    pitch = np.arctan2(mx, np.hypot(my, mz))
    return roll, pitch


def zero_yaw_quaternion(roll_rad: ArrayLike, pitch_rad: ArrayLike) -> np.ndarray:
    """SPEC §5: (w, x, y, z) = [c(phi/2)c(th/2), s(phi/2)c(th/2), c(phi/2)s(th/2), -s(phi/2)s(th/2)].

    The rotation from the FRD body frame to the level (NED) frame for yaw 0 with the ZYX
    (yaw-pitch-roll) sequence, as ATTITUDE_QUATERNION q1..q4. Shape (..., 4).
    """
    h_roll = np.asarray(roll_rad, dtype=np.float64) / 2
    h_pitch = np.asarray(pitch_rad, dtype=np.float64) / 2
    cr, sr, cp, sp = np.cos(h_roll), np.sin(h_roll), np.cos(h_pitch), np.sin(h_pitch)
    return np.stack([cr * cp, sr * cp, cr * sp, -sr * sp], axis=-1)


def tilt_to_frd(v_tilt: ArrayLike) -> np.ndarray:
    """A vector (or axial vector such as a rate) from the tilt frame (FLU) to the body frame (FRD)."""
    v = np.asarray(v_tilt, dtype=np.float64)
    return v * np.array([1.0, -1.0, -1.0])


def gravity_from_roll_pitch(roll_rad: ArrayLike, pitch_rad: ArrayLike) -> np.ndarray:
    """Inverse of SPEC §5: m_tilt = (sin th, sin phi cos th, cos phi cos th) for a vehicle at rest."""
    roll = np.asarray(roll_rad, dtype=np.float64)
    pitch = np.asarray(pitch_rad, dtype=np.float64)
    return np.stack([np.sin(pitch), np.sin(roll) * np.cos(pitch), np.cos(roll) * np.cos(pitch)], axis=-1)


def perpendicular_rate(m_tilt: ArrayLike, dm_dt: ArrayLike) -> np.ndarray:
    """Body angular rate perpendicular to gravity from the gravity direction and its derivative.

    A world-fixed vector seen from a body turning at omega moves as dm/dt = -omega x m, so the
    component of omega perpendicular to m is omega_perp = (dm/dt x m) / |m|^2 (tilt frame, rad/s).
    (SPEC §6 writes m x dm/dt, which is the rate of the gravity vector, the opposite sign.)
    """
    m = np.asarray(m_tilt, dtype=np.float64)
    dm = np.asarray(dm_dt, dtype=np.float64)
    n2 = np.sum(m * m, axis=-1, keepdims=True)
    return np.cross(dm, m) / np.where(n2 > 0, n2, 1.0)


def tick_angles(m_rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """seed_angles_deg, mav_roll_pitch_rad and zero_yaw_quaternion of the same m, in one pass (same bits).

    ``m_rows`` is (3, K): the components mx, my, mz as contiguous rows (the pipeline's tick layout,
    where numpy's loops run along K instead of along 3). SPEC §5's pitch is eq. 9's alpha2, so it is
    computed once. Returns pitch_deg, roll_deg (eq. 11-12), mav_roll_rad, mav_pitch_rad (K,) and the
    quaternion (K, 4); tests/test_tilt.py compares each with the separate functions bit for bit.
    """
    mx, my, mz = m_rows[0], m_rows[1], m_rows[2]
    upside_down = ~(mz >= 0.0)  # s = -1 (NaN included, as _sign_of_z)
    alpha2 = np.arctan2(mx, np.hypot(my, mz))
    beta2 = np.arctan2(my, np.hypot(mx, mz))
    alpha3 = np.where(upside_down, np.where(alpha2 >= 0, np.pi, -np.pi) - alpha2, alpha2)
    beta3 = np.where(upside_down, np.where(beta2 >= 0, np.pi, -np.pi) - beta2, beta2)
    roll = np.arctan2(my, mz)
    roll[roll <= -np.pi] = np.pi
    h_roll, h_pitch = roll / 2, alpha2 / 2
    cr, sr, cp, sp = np.cos(h_roll), np.sin(h_roll), np.cos(h_pitch), np.sin(h_pitch)
    quaternion = np.empty((mx.shape[0], 4))
    np.multiply(cr, cp, out=quaternion[:, 0])
    np.multiply(sr, cp, out=quaternion[:, 1])
    np.multiply(cr, sp, out=quaternion[:, 2])
    np.multiply(-sr, sp, out=quaternion[:, 3])
    return np.degrees(alpha3), np.degrees(beta3), roll, alpha2, quaternion
