"""The gyro-fusion reference (tests/reference/gyro_fusion.py): known attitudes, bias, validity."""

from __future__ import annotations

import math

import numpy as np
import pytest
from reference.gyro_fusion import GyroFusion, Settings
from scipy.spatial.transform import Rotation

RATE_HZ = 200.0


def _angle_deg(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    u = np.atleast_2d(u)
    v = np.atleast_2d(v)
    cos = np.sum(u * v, axis=1) / np.linalg.norm(u, axis=1) / np.linalg.norm(v, axis=1)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _rotating(up0, omega_body, bias, seconds: float, rest_s: float = 0.0, seed: int = 1):
    """A body at rest for rest_s, then turning at a constant body rate; the accelerometer reads up."""
    rng = np.random.default_rng(seed)
    n = int(seconds * RATE_HZ)
    t = np.arange(n) / RATE_HZ
    moving_s = np.clip(t - rest_s, 0.0, None)
    # up is fixed in the world; in the body it turns by -omega t (the body turns by +omega t)
    up = Rotation.from_rotvec(-np.outer(moving_s, omega_body)).apply(up0)
    rate = np.where((t >= rest_s)[:, None], np.asarray(omega_body, float), 0.0)
    gyr = rate + np.asarray(bias, float) + rng.normal(0.0, 0.002, (n, 3))
    acc = up + rng.normal(0.0, 0.002, (n, 3))
    return t, acc, gyr, up


@pytest.mark.parametrize(
    "up_true",
    [(0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0)],
    ids=["level", "pitch+90", "pitch-90", "upside-down", "roll+90"],
)
def test_known_attitudes_at_rest(up_true):
    t, acc, gyr, _ = _rotating(up_true, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), seconds=3.0)
    up, rates, valid, reason = GyroFusion().process(t, acc, gyr)
    assert np.all(_angle_deg(up, up_true) < 0.5)
    assert reason[0] == "not_converged" and not valid[0]
    assert valid[-1] and reason[-1] == ""  # rest seen for rest_min_s: converged
    assert np.all(np.abs(rates[-1]) < 0.01)


@pytest.mark.parametrize("axis", [(0.0, 1.0, 0.0), (1.0, 0.0, 0.0)], ids=["pitch-turn", "roll-turn"])
def test_full_turn_through_90_and_upside_down(axis):
    """A full turn at 0.5 rad/s passes ±90° and upside-down: the error stays small, no singularity."""
    bias = (0.01, -0.02, 0.005)
    omega = 0.5 * np.asarray(axis)
    t, acc, gyr, up_true = _rotating((0.0, 0.0, 1.0), omega, bias, seconds=5.0 + 2 * math.pi / 0.5, rest_s=5.0)
    fusion = GyroFusion()
    up, rates, valid, _ = fusion.process(t, acc, gyr)
    moving = t >= 5.0
    assert np.all(valid[moving])
    assert np.max(_angle_deg(up[moving], up_true[moving])) < 1.0
    assert np.allclose(fusion.bias_rad_s, bias, atol=2e-3)  # learnt at rest before the turn
    assert np.allclose(rates[moving][-1], omega, atol=0.01)


def test_bias_estimated_in_motion_without_rest():
    """No rest at all: the bias comes only from the accelerometer's corrections while turning."""
    bias = np.array([0.02, -0.015, 0.01])
    omega = (0.3, 0.0, 0.0)
    t, acc, gyr, up_true = _rotating((0.0, 0.6, 0.8), omega, bias, seconds=200.0, seed=2)
    no_motion_bias = GyroFusion(Settings(bias_tau_motion_s=0.0))
    up_off, *_ = no_motion_bias.process(t, acc, gyr)
    fusion = GyroFusion()
    up, _, valid, _ = fusion.process(t, acc, gyr)
    assert not fusion.at_rest
    assert np.linalg.norm(np.asarray(fusion.bias_rad_s) - bias) < 0.3 * np.linalg.norm(bias)
    assert fusion.bias_rad_s[0] == pytest.approx(bias[0], abs=1e-3)  # x is always perpendicular to gravity
    late = t > 150.0
    err_on = np.sqrt(np.mean(_angle_deg(up[late], up_true[late]) ** 2))
    err_off = np.sqrt(np.mean(_angle_deg(up_off[late], up_true[late]) ** 2))
    assert err_on < 0.5 * err_off
    assert valid[late].all()


def test_block_equals_samples_one_by_one():
    t, acc, gyr, _ = _rotating((0.0, 0.0, 1.0), (0.2, -0.4, 0.1), (0.01, 0.0, -0.01), seconds=6.0, rest_s=2.0)
    whole = GyroFusion().process(t, acc, gyr)
    one = GyroFusion()
    parts = [one.process(t[i : i + 1], acc[i : i + 1], gyr[i : i + 1]) for i in range(len(t))]
    for k in range(4):
        np.testing.assert_array_equal(whole[k], np.concatenate([p[k] for p in parts]))


def test_saturation_and_untrusted_accelerometer_invalidate():
    settings = Settings(gyro_range_rad_s=1.0, gyro_hold_s=2.0, settle_s=3.0)
    t, acc, gyr, _ = _rotating((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), seconds=20.0)
    gyr[int(4 * RATE_HZ)] = (1.5, 0.0, 0.0)  # one sample at full scale at 4 s
    trusted = np.ones(len(t), bool)
    trusted[int(10 * RATE_HZ) :] = False  # accelerometer untrusted from 10 s (e.g. airborne)
    _, _, valid, reason = GyroFusion(settings).process(t, acc, gyr, trusted)
    assert valid[int(3.9 * RATE_HZ)]
    assert set(reason[int(4 * RATE_HZ) : int(6.9 * RATE_HZ)]) == {"gyro_saturated"}
    assert valid[int(7.1 * RATE_HZ) : int(11.9 * RATE_HZ)].all()
    assert set(reason[int(12.1 * RATE_HZ) :]) == {"accel_untrusted"}


def test_non_finite_sample_and_bad_input():
    fusion = GyroFusion()
    up, _, valid, reason = fusion.process([0.0, 0.01], [[0, 0, 1], [np.nan, 0, 1]], [[0, 0, 0], [0, 0, 0]])
    assert reason[1] == "non_finite" and not valid[1]
    np.testing.assert_allclose(up[1], [0, 0, 1])  # the state is held
    with pytest.raises(ValueError, match="lengths differ: 2, 1, 2"):
        fusion.process([0.0, 0.01], [[0, 0, 1]], [[0, 0, 0], [0, 0, 0]])
    with pytest.raises(ValueError, match="tau_s must be > 0"):
        Settings(tau_s=0.0)


def test_rest_is_found_through_motor_vibration():
    """1 g rms of motor vibration (aliased lines at 200 Hz, as a multirotor's) is not motion: the
    bias is learnt at rest and the estimate converges on it, not settle_s later."""
    bias = (0.01, -0.015, 0.005)
    t, acc, gyr, up = _rotating((0.2, -0.1, 0.97), (0.0, 0.0, 0.0), bias, seconds=5.0)
    for hz, axis_mix in ((37.0, (0.3, 0.2, 1.0)), (61.0, (1.0, 0.5, 0.4)), (83.0, (0.2, 1.0, 0.6))):
        acc += np.outer(np.sin(2 * np.pi * hz * t + hz), axis_mix) * 0.9
    assert np.sqrt(np.mean(np.sum((acc - up) ** 2, axis=1))) > 1.0  # g rms
    fusion = GyroFusion()
    est, _, valid, _ = fusion.process(t, acc, gyr)
    assert fusion.at_rest and valid[int(4.0 * RATE_HZ) :].all()  # settle_s is 12 s
    np.testing.assert_allclose(fusion.bias_rad_s, bias, atol=2e-4)
    assert _angle_deg(est[-1], up[-1])[0] < 0.5


def test_without_a_usable_accelerometer_rest_does_not_converge():
    """Rest alone learns the bias, but the direction needs the accelerometer: untrusted (airborne)
    from the first sample on, the estimate never becomes valid."""
    t, acc, gyr, _ = _rotating((0.2, -0.1, 0.97), (0.0, 0.0, 0.0), (0.01, 0.0, 0.0), seconds=20.0)
    acc[0] = (0.5, 0.0, 0.87)  # the one trusted sample, 30 deg off
    trusted = np.zeros(len(t), bool)
    trusted[0] = True
    fusion = GyroFusion(Settings(gyro_hold_s=100.0))
    _, _, valid, reason = fusion.process(t, acc, gyr, trusted)
    assert fusion.at_rest and not valid.any() and set(reason) == {"not_converged"}


def test_the_start_of_a_motion_is_not_learnt_as_bias():
    """The rest test passes for a moment into a slow start (the rate ramps up from zero): the bias
    goes back to its value from before, and is not pulled towards the motion's rate."""
    bias = np.array((0.01, -0.015, 0.005))
    n = int(8.0 * RATE_HZ)
    t = np.arange(n) / RATE_HZ
    ramp = np.clip(t - 4.0, 0.0, None) * math.radians(10.0)  # from 4 s: +10 deg/s each second about x
    gyr = np.outer(ramp, (1.0, 0.0, 0.0)) + bias
    up = Rotation.from_rotvec(-np.outer(np.cumsum(ramp) / RATE_HZ, (1.0, 0.0, 0.0))).apply((0.0, 0.0, 1.0))
    fusion = GyroFusion(Settings(bias_tau_motion_s=0.0))
    fusion.process(t, up, gyr)
    assert not fusion.at_rest
    np.testing.assert_allclose(fusion.bias_rad_s, bias, atol=math.radians(0.02))


def test_the_output_is_turned_on_by_the_samples_delay():
    """Samples that are delay_s old (the sensor's own filter): the output is the body now, not then."""
    omega = np.array((2.0, 0.0, 0.0))  # rad/s: 2.5 ms of it is 0.29 deg
    t = np.arange(int(5.0 * RATE_HZ)) / RATE_HZ
    turned = np.clip(t - 3.0, 0.0, None)  # at rest for 3 s, then turning about x
    gyr = np.outer(np.diff(turned, prepend=0.0) * RATE_HZ, omega)  # the mean rate over each interval
    delay_s = Settings().delay_s
    assert delay_s == pytest.approx(0.0025)
    acc = Rotation.from_rotvec(-np.outer(turned, omega)).apply((0.0, 0.0, 1.0))  # the samples: the body then
    up_now = Rotation.from_rotvec(-np.outer(turned + delay_s, omega)).apply((0.0, 0.0, 1.0))
    late = slice(int(4.0 * RATE_HZ), None)
    est, _, valid, _ = GyroFusion().process(t, acc, gyr)
    assert valid[late].all() and _angle_deg(est[late], up_now[late]).max() < 0.02
    est_then, _, _, _ = GyroFusion(Settings(delay_s=0.0)).process(t, acc, gyr)
    np.testing.assert_allclose(_angle_deg(est_then[late], up_now[late]), math.degrees(2.0 * delay_s), atol=0.02)
