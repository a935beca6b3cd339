"""Issue 3, "Done when": each fit recovers known constants within 3 standard uncertainties in >= 95 % of
200 seeded trials; the poses fit with misalignment brings the full-sphere static error of the pipeline
below 0.1 deg RMS (uncalibrated: above 2 deg); the temperature fit cuts the tilt error across a 30 degC
sweep by at least 10x. Data comes straight from the sim's sensor model (tests/calibration_data.py).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from calibration_data import (
    SIX_POSES,
    TILTED_POSES,
    hold,
    make_sim,
    poses_from_sim,
    random_truth,
    truth_model_values,
    with_,
)

import tiltlink.calibration as cal
from tiltlink.calibration import CalibrationModel, Pose
from tiltlink.config import CalibrationSettings, Config
from tiltlink.core.pipeline import Pipeline
from tiltlink.core.tilt import gravity_from_roll_pitch, mav_roll_pitch_rad

TRIALS = 200


def _within(result: cal.FitResult, truth: dict[str, float], k: float = 3.0) -> tuple[bool, dict[str, bool]]:
    each = {key: abs(result.values[key] - truth[key]) <= k * result.uncertainties[key] for key in truth}
    return all(each.values()), each


def _score(outcomes: list[tuple[bool, dict[str, bool]]]) -> tuple[float, dict[str, float]]:
    joint = float(np.mean([o[0] for o in outcomes]))
    per = {key: float(np.mean([o[1][key] for o in outcomes])) for key in outcomes[0][1]}
    return joint, per


def test_poses_with_misalignment_recover_the_constants_in_95_percent_of_200_trials():
    rng = np.random.default_rng(2008)
    outcomes = []
    for _ in range(TRIALS):
        truth = random_truth(rng)
        result = cal.fit_poses(poses_from_sim(make_sim(truth), SIX_POSES + TILTED_POSES))
        assert result.accepted, result.refusals
        assert set(result.values) == set(truth_model_values(truth))
        outcomes.append(_within(result, truth_model_values(truth)))
    joint, per = _score(outcomes)
    assert joint >= 0.95, (joint, per)  # all 9 constants of a trial at once


def test_six_poses_recover_offsets_and_gains_in_95_percent_of_200_trials():
    rng = np.random.default_rng(6)
    outcomes = []
    for _ in range(TRIALS):
        truth = random_truth(rng, misalignment=False)
        result = cal.fit_poses(poses_from_sim(make_sim(truth), SIX_POSES))
        assert result.accepted, result.refusals
        assert "t_xy" not in result.values  # 6 poses: offsets and gains only
        expected = {k: v for k, v in truth_model_values(truth).items() if not k.startswith("t_")}
        outcomes.append(_within(result, expected))
    joint, per = _score(outcomes)
    assert joint >= 0.95, (joint, per)


def _sweep_data(sim, step_deg=15.0, hold_s=0.5):
    u, f = [], []
    for alpha in np.arange(-90, 91, step_deg):
        block = hold(sim, 0.0, alpha, hold_s)
        u.append(block.accel_raw)
        f.append(np.tile(cal.sweep_reference_g(alpha, 0.0), (len(block), 1)))
    for beta in np.arange(-90, 91, step_deg):
        block = hold(sim, beta, 0.0, hold_s)
        u.append(block.accel_raw)
        f.append(np.tile(cal.sweep_reference_g(0.0, beta), (len(block), 1)))
    return np.vstack(u), np.vstack(f)


def _sweep_truth(settings) -> dict[str, float]:
    """The sweep's constants: a and G = diag(b) T^-1 (U = a + G f); b_i = G_ii, e_ij = G_ij / G_ii."""
    xy, xz, yz = settings.misalignment
    g = np.diag(settings.gain) @ np.linalg.inv(np.array([[1, xy, xz], [xy, 1, yz], [xz, yz, 1]]))
    truth = {f"a_{k}": v for k, v in zip("xyz", settings.offset)}
    for i, k in enumerate("xyz"):
        truth[f"b_{k}"] = g[i, i]
        for j, other in enumerate("xyz"):
            if i != j:
                truth[f"e_{k}{other}"] = g[i, j] / g[i, i]
    return truth


def test_sweep_recovers_the_constants_in_95_percent_of_200_trials():
    rng = np.random.default_rng(57)
    outcomes = []
    for _ in range(TRIALS):
        truth = random_truth(rng)
        u, f = _sweep_data(make_sim(truth))
        result = cal.fit_sweep(u, f)
        assert result.accepted, result.refusals
        outcomes.append(_within(result, _sweep_truth(truth)))
    joint, per = _score(outcomes)
    assert joint >= 0.95, (joint, per)  # all 12 constants of a trial at once


def test_three_positions_recover_offsets_and_gains_in_95_percent_of_200_trials():
    rng = np.random.default_rng(3)
    outcomes = []
    for _ in range(TRIALS):
        truth = random_truth(rng)  # with misalignment: covered by the positioning uncertainty
        sim = make_sim(truth)
        poses = {
            name: Pose.from_samples(name, hold(sim, roll, pitch, 2.0).accel_raw)
            for name, roll, pitch in (("level", 0, 0), ("pitch90", 0, 90), ("roll90", 90, 0))
        }
        result = cal.fit_three(poses)
        assert result.accepted, result.refusals
        expected = {k: v for k, v in truth_model_values(truth).items() if not k.startswith("t_")}
        outcomes.append(_within(result, expected))
    joint, per = _score(outcomes)
    assert joint >= 0.95, (joint, per)


def test_paper_sweep_without_cross_axis_is_eq_5_to_7():
    truth = random_truth(np.random.default_rng(11), misalignment=False)
    u, f = _sweep_data(make_sim(truth))
    result = cal.fit_sweep(u, f, cross_axis=False)
    assert result.accepted
    assert np.array_equal(result.model.misalignment, np.eye(3))
    ok, each = _within(result, {k: v for k, v in truth_model_values(truth).items() if not k.startswith("t_")})
    assert ok, each


# ----------------------------------------------------------------------------- full sphere


def _pipeline_config(model: CalibrationModel) -> Config:
    values = model.settings_values()
    settings = CalibrationSettings(
        offset=tuple(values["offset"]),
        gain=tuple(values["gain"]),
        misalignment=tuple(tuple(r) for r in values["misalignment"]),
        temp_ref_c=values["temp_ref_c"],
        offset_temp_coeffs=tuple(tuple(r) for r in values["offset_temp_coeffs"]),
        gain_temp_coeffs=tuple(tuple(r) for r in values["gain_temp_coeffs"]),
    )
    # The fixed low-pass (issue 8's lag compensation off): a jump between poses is no rotation it can predict.
    fixed = dataclasses.replace(Config().filter, lag_compensation=False)
    return dataclasses.replace(Config(), calibration=settings, filter=fixed)


def _static_errors_deg(config: Config, settings, directions: np.ndarray, hold_s=1.0, settle_s=0.5) -> np.ndarray:
    """Angle between the pipeline's ticks and the true gravity direction, in holds after settling."""
    sim = make_sim(settings)
    pipe = Pipeline(config, sim.sample_rate_hz)
    errors = []
    for g in directions:
        roll, pitch = np.degrees(mav_roll_pitch_rad(g))
        sim.move_to(roll, pitch, rate_deg_s=1e12)
        block = sim.read(hold_s)
        ticks = pipe.process(block).ticks
        late = ticks.t_mono_ns >= block.t_mono_ns[0] + settle_s * 1e9
        m = ticks.m_tilt[late]
        cosang = (m @ g) / np.linalg.norm(m, axis=1)
        errors.append(np.degrees(np.arccos(np.clip(cosang, -1, 1))))
    return np.concatenate(errors)


def test_poses_fit_with_misalignment_brings_full_sphere_static_error_below_0p1_deg_rms():
    rng = np.random.default_rng(42)
    truth = random_truth(rng)
    result = cal.fit_poses(poses_from_sim(make_sim(truth), SIX_POSES + TILTED_POSES))
    assert result.accepted and "t_xy" in result.values
    directions = rng.normal(size=(80, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    evaluation = with_(truth, seed=truth.seed + 1)  # the same chip, fresh noise
    nominal = CalibrationModel([1.5, 1.5, 1.5], [0.3, 0.3, 0.3])  # ADXL330 datasheet values at 3 V
    before = _static_errors_deg(_pipeline_config(nominal), evaluation, directions)
    after = _static_errors_deg(_pipeline_config(result.model), evaluation, directions)
    rms_before, rms_after = float(np.sqrt(np.mean(before**2))), float(np.sqrt(np.mean(after**2)))
    assert rms_before > 2.0, rms_before
    assert rms_after < 0.1, rms_after
    # The 6-constant fit (no cross-axis terms) on the same chip is worse than the full one.
    six = cal.fit_poses(poses_from_sim(make_sim(truth), SIX_POSES + TILTED_POSES), misalignment=False)
    rms_six = float(np.sqrt(np.mean(_static_errors_deg(_pipeline_config(six.model), evaluation, directions) ** 2)))
    assert rms_six > rms_after


# ----------------------------------------------------------------------------- temperature

MPU6050_LIKE = dict(
    report_temp=True,
    temp_start_c=10.0,
    temp_end_c=40.0,
    temp_ramp_s=120.0,
    temp_ref_c=25.0,
    offset_temp_g=(1.0e-3, -0.8e-3, 1.2e-3),  # 24..36 mg over the 30 degC sweep
    offset_temp2_g=(1.5e-5, 1.0e-5, -2.0e-5),
    gain_temp=(2.0e-4, -1.5e-4, 1.0e-4),
)


def _recording(settings, roll_deg, pitch_deg, seconds=120.0):
    sim = make_sim(settings)
    sim.move_to(roll_deg, pitch_deg, rate_deg_s=1e12)
    sim.read(0.01)
    return sim.read(seconds)


def _sweep_error_deg(config: Config, settings, roll_deg, pitch_deg, settle_s=1.0) -> float:
    """RMS tilt error of the pipeline across the temperature sweep, holding (roll, pitch)."""
    block = _recording(settings, roll_deg, pitch_deg)
    ticks = Pipeline(config, settings.rate_hz).process(block).ticks
    late = ticks.t_mono_ns >= block.t_mono_ns[0] + settle_s * 1e9
    g = gravity_from_roll_pitch(np.radians(roll_deg), np.radians(pitch_deg))
    m = ticks.m_tilt[late]
    err = np.degrees(np.arccos(np.clip((m @ g) / np.linalg.norm(m, axis=1), -1, 1)))
    return float(np.sqrt(np.mean(err**2)))


def test_temperature_offset_fit_cuts_the_tilt_error_across_a_30_degc_sweep_10x():
    truth = random_truth(np.random.default_rng(5), misalignment=False, **MPU6050_LIKE)
    base = CalibrationModel(truth.offset, truth.gain, temp_ref_c=25.0)  # calibrated at 25 degC
    block = _recording(truth, 0.0, 0.0)  # TCAL-style: the vehicle sits level while it warms up
    assert np.ptp(block.temp_c) == pytest.approx(30.0, abs=0.1)
    result = cal.fit_temperature(block.accel_raw, block.temp_c, np.full(len(block), "level"), base)
    assert result.accepted, result.refusals
    evaluation = with_(truth, seed=truth.seed + 1)
    before = _sweep_error_deg(_pipeline_config(base), evaluation, 0.0, 0.0)
    after = _sweep_error_deg(_pipeline_config(result.model), evaluation, 0.0, 0.0)
    assert before > 0.5, before  # tens of mg of drift
    assert after * 10 <= before, (before, after)


def test_temperature_offset_and_gain_fit_from_three_poses_cuts_the_error_10x_at_another_attitude():
    truth = random_truth(np.random.default_rng(8), misalignment=False, **MPU6050_LIKE)
    base = CalibrationModel(truth.offset, truth.gain, temp_ref_c=25.0)
    u, temp, labels = [], [], []
    for k, (name, roll, pitch) in enumerate((("level", 0, 0), ("left", -90, 0), ("nose_up", 0, 90))):
        block = _recording(with_(truth, seed=truth.seed + 10 + k), roll, pitch)  # one warm-up per pose
        u.append(block.accel_raw)
        temp.append(block.temp_c)
        labels += [name] * len(block)
    result = cal.fit_temperature(np.vstack(u), np.concatenate(temp), np.array(labels), base, gain=True)
    assert result.accepted, result.refusals
    for i, axis in enumerate("xyz"):
        assert f"c1_{axis}" in result.values and f"c2_{axis}" in result.values
        assert result.values[f"d1_{axis}"] == pytest.approx(
            truth.gain_temp[i], abs=4 * result.uncertainties[f"d1_{axis}"]
        )
    evaluation = with_(truth, seed=truth.seed + 1)
    before = _sweep_error_deg(_pipeline_config(base), evaluation, 35.0, -40.0)
    after = _sweep_error_deg(_pipeline_config(result.model), evaluation, 35.0, -40.0)
    assert after * 10 <= before, (before, after)
