"""The sim's motion profiles (handheld, translate, turn, flight) and its gyro, against independent physics.

Every check recomputes what the sim reports from its truth with scipy's Rotation and finite
differences, never with the sim's own formulas: the specific force is R^T (a - g), the gyro
integrates to the orientation. Then the real Pipeline runs on the samples, to show what eq. 13
accepts on this motion and what the reference motion gate (tests/reference/motion_gate.py) keeps.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from reference.motion_gate import MotionGate, MotionGateSettings
from scipy.spatial.transform import Rotation
from tiltlink.drivers.sim import SimSensor

from tiltlink.config import Config, ConfigError, SimSettings, config_from_dict
from tiltlink.core.pipeline import Pipeline
from tiltlink.samples import SampleBlock

G0 = 9.80665
UP = np.array([0.0, 0.0, 1.0])
QUIET = {"vibration_rms_g": 0.0, "noise_density_ug": 0.0, "adc_bits": 0}  # the sensor reads the physics exactly
IDEAL_GYRO = {
    "gyro": True,
    "gyro_noise_density_deg_s": 0.0,
    "gyro_bias_deg_s": (0.0, 0.0, 0.0),
    "gyro_bias_walk_deg_s": 0.0,
    "gyro_scale_error": (0.0, 0.0, 0.0),
    "gyro_range_deg_s": 2000.0,
}


def _sim(**changes: object) -> SimSensor:
    sim = SimSensor(dataclasses.replace(SimSettings(), **changes), realtime=False, clock_ns=lambda: 0)
    sim.open()
    return sim


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.sum(a * b, axis=1)))


def _second_derivative(position, t: np.ndarray, h: float = 1e-4) -> np.ndarray:
    return (position(t + h) - 2 * position(t) + position(t - h)) / (h * h)


def _away_from_joins(sim: SimSensor, t: np.ndarray, h: float = 2e-4) -> np.ndarray:
    """Samples whose finite differences stay inside one piece of the motion (the jerk jumps at a join)."""
    return (sim.time_in_segment_s(t) > h) & (sim.time_in_segment_s(t + h) > h)


def _read_g(sim: SimSensor, seconds: float) -> tuple[np.ndarray, SampleBlock]:
    """Samples of a QUIET sim back in g, tilt frame (mount FLU), and the block."""
    block = sim.read(seconds)
    s = sim.settings
    return (block.accel_raw - np.asarray(s.offset)) / np.asarray(s.gain), block


# ------------------------------------------------------------------ specific force = R^T (a - g)


@pytest.mark.parametrize("profile", ["handheld", "translate", "flight"])
def test_specific_force_is_the_rotated_acceleration_minus_gravity(profile):
    sim = _sim(profile=profile, **QUIET)
    m, _ = _read_g(sim, 60.0)
    t = np.arange(len(m)) / sim.sample_rate_hz
    if profile == "handheld":  # the sensor at the lever arm from a fixed pivot, in the test's own terms
        arm = np.array(sim.settings.lever_arm_m)

        def position(tt):
            return sim.truth_orientation(tt).apply(arm)
    else:
        position = sim.truth_position_world_m
    inside = _away_from_joins(sim, t)
    assert inside.mean() > 0.99
    t, m = t[inside], m[inside]
    accel_g = _second_derivative(position, t) / G0
    expected = sim.truth_orientation(t).inv().apply(accel_g + UP)
    np.testing.assert_allclose(m, expected, atol=5e-6)  # 5 micro-g: the finite difference's rounding
    np.testing.assert_allclose(sim.specific_force_tilt(t), expected, atol=5e-6)
    assert np.abs(accel_g).max() > 0.08  # it does move


def test_translate_keeps_m_within_eq13_while_the_vector_tilts_by_degrees():
    sim = _sim(profile="translate", **QUIET)
    m, _ = _read_g(sim, 120.0)
    t = np.arange(len(m)) / sim.sample_rate_hz
    norm = np.linalg.norm(m, axis=1)
    error = _angle_deg(m, sim.truth_gravity_tilt(t))
    delta_u = Config().calibration.delta_u
    assert np.all(np.abs(norm - 1.0) <= delta_u)  # eq. 13 passes on every sample
    assert error.max() > 10.0 and np.mean(error > 5.0) > 0.2
    accel = sim.external_accel_world(t)
    np.testing.assert_allclose(accel[:, 2], 0.0, atol=1e-12)  # horizontal pushes only
    assert np.abs(accel).max() <= 0.22 + 1e-9


def test_turn_reads_a_steady_tilted_vector_from_the_centripetal_acceleration():
    sim = _sim(profile="turn", **QUIET)
    m, _ = _read_g(sim, 120.0)
    t = np.arange(len(m)) / sim.sample_rate_hz
    truth = sim.truth_orientation(t)
    np.testing.assert_allclose(sim.truth_gravity_tilt(t), np.tile(UP, (len(t), 1)), atol=1e-12)  # level
    h = 1e-3
    yaw_rate = (truth.inv() * sim.truth_orientation(t + h)).as_rotvec()[:, 2] / h  # rad/s about body z
    yaw_rate = (yaw_rate + (sim.truth_orientation(t - h).inv() * truth).as_rotvec()[:, 2] / h) / 2
    expected = np.column_stack([np.zeros_like(t), sim.settings.turn_speed_m_s * yaw_rate / G0, np.ones_like(t)])
    np.testing.assert_allclose(m, expected, atol=1e-5)
    steady = np.isclose(np.abs(yaw_rate), np.abs(yaw_rate).max(), rtol=1e-7, atol=0)  # the strongest turn's
    assert steady.sum() > 2 * sim.sample_rate_hz  # constant-rate part
    tilt = _angle_deg(m[steady], np.tile(UP, (steady.sum(), 1)))
    assert np.ptp(tilt) < 1e-4 and tilt.min() > 5.0  # steady, and several degrees off the truth
    assert np.all(np.abs(np.linalg.norm(m, axis=1) - 1) <= Config().calibration.delta_u)


def test_flight_reads_along_the_thrust_axis_plus_rotor_drag_while_tilted():
    sim = _sim(profile="flight", **QUIET)
    m, _ = _read_g(sim, 120.0)
    t = np.arange(len(m)) / sim.sample_rate_hz
    truth = sim.truth_orientation(t)
    h = 1e-3
    velocity = (sim.truth_position_world_m(t + h) - sim.truth_position_world_m(t - h)) / (2 * h)
    velocity_body = truth.inv().apply(velocity)
    k = sim.settings.flight_drag_per_s
    np.testing.assert_allclose(m[:, :2], -k * velocity_body[:, :2] / G0, atol=2e-5)  # thrust is along z only
    true_tilt = _angle_deg(sim.truth_gravity_tilt(t), np.tile(UP, (len(t), 1)))
    off_thrust = _angle_deg(m, np.tile(UP, (len(t), 1)))
    tilted = true_tilt > 5.0
    assert tilted.mean() > 0.1 and true_tilt.max() > 20.0
    drag_bound = np.degrees(np.arctan(k * np.linalg.norm(velocity_body[:, :2], axis=1) / G0 / m[:, 2]))
    assert np.all(off_thrust <= drag_bound + 1e-4)
    assert np.median(off_thrust[tilted]) < 2.0  # accel-only reads near level while the vehicle is tilted


# ------------------------------------------------------------------ the gyro


def _integrate(start: Rotation, rate_rad_s: np.ndarray, fs: float) -> Rotation:
    """Body-frame rates integrated sample to sample (trapezoid rate, exact rotation per step), scalar-last quats."""
    steps = Rotation.from_rotvec((rate_rad_s[:-1] + rate_rad_s[1:]) / 2 / fs).as_quat()
    q = start.as_quat()
    out = [q]
    for x, y, z, w in steps:  # q * dq (Hamilton product, x y z w)
        a, b, c, d = q
        q = np.array(
            [
                d * x + a * w + b * z - c * y,
                d * y - a * z + b * w + c * x,
                d * z + a * y - b * x + c * w,
                d * w - a * x - b * y - c * z,
            ]
        )
        out.append(q)
    return Rotation.from_quat(np.array(out))


@pytest.mark.parametrize("profile", ["tour", "handheld", "translate", "turn", "flight"])
def test_the_gyro_integrates_to_the_truth_orientation_within_its_noise(profile):
    seconds = 20.0
    ideal = _sim(profile=profile, **QUIET, **IDEAL_GYRO)
    noisy = _sim(profile=profile, **QUIET, **{**IDEAL_GYRO, "gyro_noise_density_deg_s": 0.005})
    t = np.arange(round(seconds * ideal.sample_rate_hz)) / ideal.sample_rate_hz
    truth = ideal.truth_orientation(t)
    errors = []
    for sim in (ideal, noisy):
        rate = sim.read(seconds).gyro_rad_s
        integrated = _integrate(truth[0], rate, sim.sample_rate_hz)
        errors.append(np.degrees((integrated.inv() * truth).magnitude()).max())
        assert np.abs(rate).max() > np.radians(3.0)  # it turns
    assert errors[0] < 0.01, errors  # the integration's own error
    assert errors[1] < 5 * 0.005 * np.sqrt(3 * seconds), errors  # angle random walk: density sqrt(t) per axis


def test_gyro_noise_density_and_bias_statistics_at_rest():
    fs = 400.0
    sim = _sim(**QUIET, gyro=True, hold_s=(1e5, 1e5), gyro_bias_walk_deg_s=0.0)  # one hold: true rate 0
    rate = np.degrees(sim.read(200.0).gyro_rad_s)
    sigma = 0.005 * np.sqrt(fs / 2)  # deg/s: the density over Nyquist
    np.testing.assert_allclose(rate.std(axis=0), sigma, rtol=0.02)
    np.testing.assert_allclose(rate.mean(axis=0), SimSettings().gyro_bias_deg_s, atol=5 * sigma / np.sqrt(len(rate)))


def test_gyro_bias_walks_at_its_density():
    fs = 400.0
    walk = 0.01  # deg/s per sqrt(s)
    sim = _sim(**QUIET, gyro=True, hold_s=(1e5, 1e5), gyro_noise_density_deg_s=0.0, gyro_bias_walk_deg_s=walk)
    rate = np.degrees(sim.read(200.0).gyro_rad_s)
    np.testing.assert_allclose(np.diff(rate, axis=0).std(axis=0), walk / np.sqrt(fs), rtol=0.02)
    np.testing.assert_allclose(rate[0], SimSettings().gyro_bias_deg_s, atol=4 * walk / np.sqrt(fs))
    spread = np.std(rate[-1] - rate[0])
    assert 0.2 * walk * np.sqrt(200) < spread < 3 * walk * np.sqrt(200)  # it wanders like sqrt(t)


def test_gyro_scale_error_and_bias_on_a_constant_rotation():
    scale = (0.02, -0.03, 0.01)
    sim = _sim(profile="rotate", rotation_deg_s=(30.0, 30.0), **QUIET, gyro=True, gyro_scale_error=scale)
    rate = np.degrees(sim.read(12.0).gyro_rad_s).mean(axis=0)
    bias = np.array(SimSettings().gyro_bias_deg_s)
    np.testing.assert_allclose(rate, bias + np.array([30.0 * (1 + scale[0]), 0.0, 0.0]), atol=0.02)


def test_gyro_saturates_at_its_full_scale():
    sim = _sim(profile="rotate", rotation_deg_s=(400.0, 400.0), **QUIET, **{**IDEAL_GYRO, "gyro_range_deg_s": 250.0})
    rate = sim.read(2.0).gyro_rad_s
    np.testing.assert_array_equal(rate[:, 0], np.radians(250.0))
    np.testing.assert_allclose(rate[:, 1:], 0.0, atol=1e-9)


def test_gyro_on_the_chip_axes_of_the_mount():
    settings = dataclasses.replace(SimSettings(), profile="rotate", rotation_deg_s=(30.0, 30.0), **QUIET, **IDEAL_GYRO)
    sim = SimSensor(settings, mount_axes="FRD", realtime=False, clock_ns=lambda: 0)
    sim.open()
    rate = np.degrees(sim.read(1.0).gyro_rad_s)
    np.testing.assert_allclose(rate, np.tile([30.0, 0.0, 0.0], (len(rate), 1)), atol=1e-9)
    settings = dataclasses.replace(settings, rotation_axis="y")
    sim = SimSensor(settings, mount_axes="FRD", realtime=False, clock_ns=lambda: 0)
    sim.open()
    rate = np.degrees(sim.read(1.0).gyro_rad_s)
    np.testing.assert_allclose(rate, np.tile([0.0, -30.0, 0.0], (len(rate), 1)), atol=1e-9)  # chip y is right


def test_gyro_samples_do_not_depend_on_how_reads_split_the_stream():
    """Short reads come from a read-ahead; move_to() drops it and rewinds the noise and the bias walk."""
    changes = {"profile": "handheld", "gyro": True, "gyro_bias_walk_deg_s": 0.05}
    whole, pieces = _sim(**changes), _sim(**changes)
    first = whole.read(1.5)
    short = [pieces.read(0.01) for _ in range(150)]
    np.testing.assert_array_equal(np.concatenate([b.gyro_rad_s for b in short]), first.gyro_rad_s)
    whole.move_to(30.0, 10.0, rate_deg_s=60.0)
    pieces.move_to(30.0, 10.0, rate_deg_s=60.0)
    after = np.concatenate([pieces.read(0.01).gyro_rad_s for _ in range(100)])
    np.testing.assert_array_equal(after, whole.read(1.0).gyro_rad_s)
    assert _sim(profile="handheld").read(1.0).gyro_rad_s is None  # off by default


@pytest.mark.parametrize("profile", ["handheld", "translate", "turn", "flight"])
def test_move_to_takes_over_any_profile_and_holds_the_pose(profile):
    """calibrate --live on the sim: the pose is reached from wherever the profile was, then held still."""
    sim = _sim(profile=profile, **QUIET, **IDEAL_GYRO)
    sim.read(7.3)  # mid-motion for most profiles
    reached = sim.move_to(30.0, -20.0, rate_deg_s=60.0)
    m, block = _read_g(sim, reached - 7.3 + 2.0)
    t = np.arange(len(m)) / sim.sample_rate_hz + 7.3
    held = t > reached + 1e-6
    roll, pitch = sim.truth_mav_deg(t[held])
    np.testing.assert_allclose(roll, 30.0, atol=1e-9)
    np.testing.assert_allclose(pitch, -20.0, atol=1e-9)
    np.testing.assert_allclose(m[held], sim.truth_gravity_tilt(t[held]), atol=1e-12)  # gravity only
    np.testing.assert_allclose(block.gyro_rad_s[held], 0.0, atol=1e-12)
    assert sim.in_hold(t[held]).all()


def test_the_gyro_leaves_the_accelerometer_samples_as_they_were():
    plain, with_gyro = _sim(profile="flight"), _sim(profile="flight", gyro=True)
    np.testing.assert_array_equal(plain.read(3.0).accel_raw, with_gyro.read(3.0).accel_raw)


def test_sample_block_gyro_is_optional_and_checked():
    block = SampleBlock(np.arange(4), np.zeros((4, 3)))
    assert block.gyro_rad_s is None
    block = SampleBlock(np.arange(4), np.zeros((4, 3)), gyro_rad_s=np.ones((4, 3), np.float32))
    assert block.gyro_rad_s.dtype == np.float64 and block.gyro_rad_s.shape == (4, 3)
    with pytest.raises(ValueError, match="3 gyro samples for 4 timestamps"):
        SampleBlock(np.arange(4), np.zeros((4, 3)), gyro_rad_s=np.zeros((3, 3)))


@pytest.mark.parametrize(
    ("sim", "message"),
    [
        ({"profile": "walk"}, "[sensor].sim.profile = 'walk': one of tour, static, rotate, handheld, translate, turn"),
        ({"gyro_range_deg_s": 0}, "[sensor].sim.gyro_range_deg_s = 0.0: must be in (0, 10000] deg/s"),
        ({"translate_accel_g": [0.3, 0.1]}, "[sensor].sim.translate_accel_g = [0.3, 0.1]: must be [low, high] g"),
        ({"flight_tilt_deg": [5, 80]}, "[sensor].sim.flight_tilt_deg = [5.0, 80.0]: must be [low, high] with 0 <"),
        ({"gyro_scale_error": [0, 0, 0.7]}, "[sensor].sim.gyro_scale_error = [0.0, 0.0, 0.7]: every term must be"),
        ({"translate_strokes": [0, 3]}, "[sensor].sim.translate_strokes = [0, 3]: must be [low, high] with 1 <="),
        ({"lever_arm_m": [3, 0, 0]}, "[sensor].sim.lever_arm_m = [3.0, 0.0, 0.0]: every term must be within"),
    ],
)
def test_bad_sim_settings_are_one_line_naming_the_key(sim, message):
    with pytest.raises(ConfigError) as caught:
        config_from_dict({"sensor": {"sim": sim}})
    assert str(caught.value).startswith(message) and "\n" not in str(caught.value)


# ------------------------------------------------------------------ what eq. 13 and the motion gate make of it


def _pipeline_on_sim(profile: str, seconds: int) -> dict[str, np.ndarray]:
    """The real Pipeline on the sim's samples (defaults, vibration and noise on), and the reference gate on its
    filtered samples, as tests/test_motion_gate.py does on a BROAD slice; the kernel's own gate off, so that
    ``valid`` is eq. 13's word alone."""
    config = config_from_dict({"validity": {"motion_gate": False}})
    sim = _sim(profile=profile)
    pipeline = Pipeline(config, sim.sample_rate_hz)
    gate = MotionGate(MotionGateSettings(), sim.sample_rate_hz)
    t_ns, m, valid, steady = [], [], [], []
    for _ in range(seconds):
        result = pipeline.process(sim.read(1.0))
        at_tick = np.searchsorted(result.block.t_mono_ns, result.ticks.t_mono_ns)
        steady.append(gate.steady(gate.process(result.filtered_tilt_g))[at_tick])
        t_ns.append(result.ticks.t_mono_ns)
        m.append(result.ticks.m_tilt)
        valid.append(result.ticks.valid)
    t_s = (np.concatenate(t_ns) - pipeline.epoch_ns) / 1e9
    m = np.concatenate(m)
    with np.errstate(invalid="ignore"):
        error = _angle_deg(m, sim.truth_gravity_tilt(t_s))
    return {"valid": np.concatenate(valid), "steady": np.concatenate(steady), "wrong": error > 5.0}


@pytest.mark.parametrize("profile", ["handheld", "translate"])
def test_eq13_alone_accepts_wrong_ticks_and_the_motion_gate_rejects_most(profile):
    run = _pipeline_on_sim(profile, 60)
    accepted_wrong = run["valid"] & run["wrong"]
    assert accepted_wrong.sum() > 60 and accepted_wrong.sum() / run["valid"].sum() > 0.03  # eq. 13 is fooled
    kept_wrong = accepted_wrong & run["steady"]
    assert kept_wrong.sum() < 0.5 * accepted_wrong.sum()  # the gate rejects most of them
    assert (run["valid"] & run["steady"]).mean() > 0.25  # ... and still passes the pauses


@pytest.mark.parametrize("profile", ["turn", "flight"])
def test_sustained_acceleration_fools_both_eq13_and_the_motion_gate(profile):
    """Accel-only physics: a sustained acceleration is a steady, tilted vector (the airborne guard, fused tilt)."""
    run = _pipeline_on_sim(profile, 60)
    kept_wrong = run["valid"] & run["steady"] & run["wrong"]
    assert kept_wrong.sum() > 0.9 * (run["valid"] & run["wrong"]).sum() > 500
