"""eq. 8-13 and SPEC §5, against scipy's Rotation and against every case of eq. 11-12."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from reference import tilt as reference_tilt
from scipy.spatial.transform import Rotation

from tiltlink.config import mount_matrix
from tiltlink.core import tilt


def _wrap_deg(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


# ----------------------------------------------------------------------------- eq. 8


def test_normalise_is_eq8_for_a_sample_and_a_block():
    offset, gain = np.array([1.5, 1.49, 1.51]), np.array([0.3, 0.29, 0.31])
    m = np.array([[0.1, -0.2, 1.0], [0.0, 0.0, -1.0]])
    u = offset + gain * m
    np.testing.assert_allclose(tilt.normalise(u, offset, gain), m, atol=1e-15)
    np.testing.assert_allclose(tilt.normalise(u[0], offset, gain), m[0], atol=1e-15)
    assert tilt.normalise(u.astype(np.float32), offset, gain).dtype == np.float64


# ----------------------------------------------------------------------------- mount and trim


@pytest.mark.parametrize(
    ("axes", "reading_sensor", "expected_tilt"),
    [
        ("FLU", (0, 0, 1), (0, 0, 1)),
        ("FRD", (0, 0, -1), (0, 0, 1)),  # chip face-down reads -1 g on its z when level
        ("FRD", (1, 0, 0), (1, 0, 0)),
        ("FRD", (0, 1, 0), (0, -1, 0)),
        ("RFU", (1, 0, 0), (0, -1, 0)),  # chip x points right
        ("LBU", (0, 1, 0), (-1, 0, 0)),
    ],
)
def test_mount_maps_sensor_axes_to_vehicle_axes(axes, reading_sensor, expected_tilt):
    rotation = tilt.mount_rotation(mount_matrix(axes))
    np.testing.assert_allclose(tilt.to_tilt_frame(reading_sensor, rotation), expected_tilt, atol=1e-15)
    np.testing.assert_allclose(np.linalg.det(rotation), 1.0)


@pytest.mark.parametrize(("roll", "pitch"), [(3.0, -7.0), (-2.0, 0.5), (0.0, 10.0), (12.0, 0.0)])
def test_trim_makes_the_misaligned_level_reading_level(roll, pitch):
    misaligned = tilt.gravity_from_roll_pitch(np.radians(roll), np.radians(pitch))
    measured_roll, measured_pitch = tilt.mav_roll_pitch_rad(misaligned)
    np.testing.assert_allclose(np.degrees([measured_roll, measured_pitch]), [roll, pitch], atol=1e-12)
    rotation = tilt.mount_rotation(mount_matrix("FLU"), roll, pitch)
    np.testing.assert_allclose(rotation @ misaligned, [0, 0, 1], atol=1e-15)


# ----------------------------------------------------------------------------- eq. 13


def test_validity_is_strict_and_names_the_reason():
    d = 0.05
    m = np.array(
        [
            [0, 0, 1.0],
            [0, 0, 1.0 + d],  # boundary: not valid (strict)
            [0, 0, 1.0 - d],
            [0, 0, 1.0 + d * 0.999],
            [0, 0, 1.0 - d * 0.999],
            [0.6, 0.0, -0.8],
            [0, 0, 2.0],
            [0, 0, 0.1],
            [np.nan, 0, 1],
            [0, np.inf, 1],
        ]
    )
    reasons = tilt.validity_reason(m, d).tolist()
    assert reasons == ["", "norm_high", "norm_low", "", "", "", "norm_high", "norm_low", "nonfinite", "nonfinite"]
    assert tilt.validity_reason(np.array([0.0, 0.0, 1.0]), d).shape == ()


# ----------------------------------------------------------------------------- eq. 9-12


def _eq11_by_cases(m: np.ndarray) -> tuple[float, float]:
    """The paper's three cases written out literally, one sample at a time."""
    mx, my, mz = (float(v) for v in m)

    def arctan_ratio(num: float, den: float) -> float:
        return math.degrees(math.atan(num / den)) if den > 0 else math.copysign(90.0, num)

    a2 = arctan_ratio(mx, math.hypot(my, mz))
    b2 = arctan_ratio(my, math.hypot(mx, mz))

    def case(angle2: float) -> float:
        if mz >= 0:
            return angle2
        return 180.0 - angle2 if angle2 >= 0 else -180.0 - angle2

    return case(a2), case(b2)


@pytest.mark.parametrize(
    ("m", "pitch", "roll"),
    [
        ((0, 0, 1), 0, 0),  # level
        ((0, 0, -1), 180, 180),  # upside-down level: the paper's angles are not a rotation sequence
        ((1, 0, 0), 90, 0),  # nose up 90, mz = 0
        ((-1, 0, 0), -90, 0),  # nose down 90
        ((0, 1, 0), 0, 90),
        ((0, -1, 0), 0, -90),
        ((0.5, 0, -np.sqrt(0.75)), 150, 180),  # mz < 0 and alpha2 >= 0 -> 180 - alpha2
        ((-0.5, 0, -np.sqrt(0.75)), -150, 180),  # mz < 0 and alpha2 < 0 -> -180 - alpha2
        ((0, 0.5, -np.sqrt(0.75)), 180, 150),
        ((0, -0.5, -np.sqrt(0.75)), 180, -150),
        ((-0.0, 0, -1), 180, 180),  # negative zero with mz < 0 gives +180 (alpha2 = -0.0 >= 0)
        ((0, -0.0, -1), 180, 180),
        ((0.5, 0.5, 0.0), 45, 45),  # mz = 0 exactly: case mz >= 0
        ((0.5, 0.5, -0.0), 45, 45),  # mz = -0.0 counts as >= 0
    ],
)
def test_seed_angles_every_case_of_eq11_12(m, pitch, roll):
    m = np.array(m, dtype=np.float64)
    alpha3, beta3 = tilt.seed_angles_deg(m)
    assert float(alpha3) == pytest.approx(pitch, abs=1e-12)
    assert float(beta3) == pytest.approx(roll, abs=1e-12)
    literal = _eq11_by_cases(m)
    assert float(alpha3) == pytest.approx(literal[0], abs=1e-12)
    assert float(beta3) == pytest.approx(literal[1], abs=1e-12)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(-2, 2, allow_nan=False), min_size=3, max_size=3).filter(lambda v: np.linalg.norm(v) > 1e-3))
def test_seed_angles_match_the_literal_cases_and_range(v):
    m = np.array(v)
    alpha3, beta3 = tilt.seed_angles_deg(m)
    literal = _eq11_by_cases(m)
    assert float(alpha3) == pytest.approx(literal[0], abs=1e-9)
    assert float(beta3) == pytest.approx(literal[1], abs=1e-9)
    assert -180 <= alpha3 <= 180 and -180 <= beta3 <= 180


def test_seed_angles_one_body_for_sample_and_block():
    rng = np.random.default_rng(3)
    block = rng.normal(size=(50, 3))
    a_block, b_block = tilt.seed_angles_deg(block)
    for i in range(50):
        a, b = tilt.seed_angles_deg(block[i])
        assert a.shape == () and a == a_block[i] and b == b_block[i]


# ----------------------------------------------------------------------------- SPEC §5 vs scipy


def _specific_force_tilt(rotation_body_to_ned: Rotation) -> np.ndarray:
    """What an accelerometer at rest reads, in FLU: f_FRD = R^T (0, 0, -g) in NED, then FRD->FLU."""
    f_frd = rotation_body_to_ned.inv().apply(np.array([0.0, 0.0, -1.0]))
    return f_frd * np.array([1.0, -1.0, -1.0])


def test_mav_attitude_matches_scipy_over_random_attitudes():
    rng = np.random.default_rng(20081)
    n = 20_000
    yaw = rng.uniform(-180, 180, n)
    pitch = np.degrees(np.arcsin(rng.uniform(-1, 1, n)))  # uniform on the sphere
    roll = rng.uniform(-180, 180, n)
    truth = Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll]), degrees=True)
    m = _specific_force_tilt(truth) * rng.uniform(0.5, 2.0, (n, 1))  # |m| does not matter

    phi, theta = tilt.mav_roll_pitch_rad(m)
    assert np.max(np.abs(_wrap_deg(np.degrees(phi) - roll))) < 1e-9
    assert np.max(np.abs(np.degrees(theta) - pitch)) < 1e-9

    # The zero-yaw quaternion is scipy's ZYX rotation with yaw 0, up to sign.
    q = tilt.zero_yaw_quaternion(phi, theta)
    expected = Rotation.from_euler("ZYX", np.column_stack([np.zeros(n), pitch, roll]), degrees=True).as_quat()
    expected_wxyz = np.column_stack([expected[:, 3], expected[:, :3]])
    ours = Rotation.from_quat(np.column_stack([q[:, 1:], q[:, 0]]))
    assert np.max(np.degrees((ours.inv() * Rotation.from_quat(expected)).magnitude())) < 1e-9
    sign = np.sign(np.sum(q * expected_wxyz, axis=1))[:, None]
    np.testing.assert_allclose(q, sign * expected_wxyz, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-15)


def test_mav_attitude_known_values():
    phi, theta = tilt.mav_roll_pitch_rad(np.array([[0, 0, 1.0], [0, 0, -1.0], [0, 1, 0], [1, 0, 0], [0, -0.0, -1]]))
    np.testing.assert_allclose(np.degrees(phi), [0, 180, 90, 0, 180], atol=1e-12)
    np.testing.assert_allclose(np.degrees(theta), [0, 0, 0, 90, 0], atol=1e-12)
    assert np.all(phi > -np.pi)  # (-180, 180]


def test_gravity_from_roll_pitch_inverts_spec5():
    rng = np.random.default_rng(5)
    roll, pitch = rng.uniform(-np.pi, np.pi, 100), rng.uniform(-np.pi / 2, np.pi / 2, 100)
    phi, theta = tilt.mav_roll_pitch_rad(tilt.gravity_from_roll_pitch(roll, pitch))
    np.testing.assert_allclose(_wrap_deg(np.degrees(phi - roll)), 0, atol=1e-9)
    np.testing.assert_allclose(theta, pitch, atol=1e-12)


def test_perpendicular_rate_sign_is_the_body_rate():
    # Rolling right at 10 deg/s from level: m = (0, sin phi, cos phi), rollspeed (FRD x) must be +10.
    phi, rate = np.radians(20.0), np.radians(10.0)
    m = np.array([0.0, np.sin(phi), np.cos(phi)])
    dm = np.array([0.0, np.cos(phi), -np.sin(phi)]) * rate
    omega_frd = reference_tilt.tilt_to_frd(reference_tilt.perpendicular_rate(m, dm))
    np.testing.assert_allclose(np.degrees(omega_frd), [10.0, 0.0, 0.0], atol=1e-12)
    # Nose up at 5 deg/s from level: m = (sin th, 0, cos th), pitchspeed (FRD y) must be +5.
    th, rate = np.radians(15.0), np.radians(5.0)
    m = np.array([np.sin(th), 0.0, np.cos(th)])
    dm = np.array([np.cos(th), 0.0, -np.sin(th)]) * rate
    np.testing.assert_allclose(
        np.degrees(reference_tilt.tilt_to_frd(reference_tilt.perpendicular_rate(m, dm))), [0, 5, 0], atol=1e-12
    )


def test_kernel_angles_match_the_numpy_reference():
    """The kernel's eq. 9-12, roll/pitch, quaternion and eq. 13 against the numpy functions they replaced."""
    rng = np.random.default_rng(11)
    m = rng.normal(size=(4000, 3))
    special = [0.0, -0.0, 1.0, -1.0, 1e-300, np.nan, np.inf, -np.inf]
    m = np.vstack([m, np.array([[a, b, c] for a in special for b in special for c in special])])
    ref_mav_roll, ref_mav_pitch = reference_tilt.mav_roll_pitch_rad(m)
    mav_roll, mav_pitch = tilt.mav_roll_pitch_rad(m)
    for got, ref in [
        (tilt.seed_angles_deg(m), reference_tilt.seed_angles_deg(m)),
        ((mav_roll, mav_pitch), (ref_mav_roll, ref_mav_pitch)),
        (
            (tilt.zero_yaw_quaternion(ref_mav_roll, ref_mav_pitch),),
            (reference_tilt.zero_yaw_quaternion(ref_mav_roll, ref_mav_pitch),),
        ),
    ]:
        for g, r in zip(got, ref):
            np.testing.assert_allclose(g, r, rtol=0, atol=1e-12)
            np.testing.assert_array_equal(np.signbit(g[g == 0]), np.signbit(r[g == 0]))  # signed zeros too
    for delta_u in (0.0, 0.05, 0.5):
        np.testing.assert_array_equal(tilt.validity_reason(m, delta_u), reference_tilt.validity_reason(m, delta_u))


def test_the_ticks_quaternion_from_m_is_that_of_the_angles():
    """tilt.h zero_yaw_quaternion_of (half-angle formulas, no trig) against the reference quaternion of the
    reference roll and pitch: random m, every quadrant, roll near and at +-180 (my = +-0 with mz < 0), pitch
    near +-90, tiny and huge magnitudes, and the non-direction cases it hands to the angles' form."""
    rng = np.random.default_rng(12)
    m = rng.normal(size=(20000, 3)) * rng.choice([1e-200, 1e-6, 1.0, 1e6, 1e200], size=(20000, 1))
    roll = rng.uniform(-np.pi, np.pi, 4000)
    pitch = rng.uniform(-np.pi / 2, np.pi / 2, 4000)
    edges = [
        [0.0, 1e-17, -1.0],  # roll just short of +180
        [0.0, -1e-17, -1.0],  # ... of -180
        [0.3, 0.0, -1.0],  # roll +180 (my = +0)
        [0.3, -0.0, -1.0],  # roll +180 (my = -0: atan2 gives -pi, mapped to +pi)
        [1.0, 1e-9, 1e-9],  # pitch near +90
        [-1.0, 1e-9, -1e-9],  # pitch near -90, upside down
        [0.5, -0.0, 0.0],
        [0.5, 0.0, -0.0],
    ]
    special = [0.0, -0.0, 1.0, -1.0, 1e-300, np.nan, np.inf, -np.inf]
    m = np.vstack(
        [
            m,
            reference_tilt.gravity_from_roll_pitch(roll, pitch),
            np.array(edges),
            np.array([[a, b, c] for a in special for b in special for c in special]),
        ]
    )
    expected = reference_tilt.zero_yaw_quaternion(*reference_tilt.mav_roll_pitch_rad(m))
    got = tilt.attitude_quaternion(m)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(expected))
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-15)
    finite = np.isfinite(got).all(axis=1)
    np.testing.assert_allclose(np.linalg.norm(got[finite], axis=1), 1.0, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(tilt.attitude_quaternion(m[7]), got[7])  # one sample as a block's row
