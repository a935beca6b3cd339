"""The calibration model m = T (U - a(T)) / (b s(T)): eq. 8 as the special case, bit for bit; the pipeline
applies temperature terms only when a block has temp_c; the sim's new imperfections and move_to()."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from calibration_data import make_sim, random_truth, with_
from scipy.spatial.transform import Rotation
from tiltlink.drivers.sim import SimSensor

from tiltlink.calibration.model import CalibrationModel
from tiltlink.config import CalibrationSettings, Config, SimSettings
from tiltlink.core.pipeline import Pipeline
from tiltlink.core.tilt import gravity_from_roll_pitch, normalise, normalise_matrix
from tiltlink.samples import SampleBlock


def test_default_model_is_eq_8_bit_for_bit():
    rng = np.random.default_rng(1)
    u = rng.normal(1.5, 0.3, (1000, 3))
    cal = CalibrationSettings()
    model = CalibrationModel.from_settings(cal)
    assert model.is_paper_model
    expected = normalise(u, cal.offset, cal.gain)
    assert np.array_equal(model.normalise(u), expected)
    assert np.array_equal(model.normalise(u, np.full(1000, 60.0)), expected)  # no temperature terms: ignored
    assert np.array_equal(model.normalise(u[0]), expected[0])  # (3,) and (N, 3) with one body


def test_matrix_form_and_inverse():
    rng = np.random.default_rng(2)
    t = np.eye(3) + 0.01 * (lambda a: a + a.T)(rng.normal(size=(3, 3)))
    model = CalibrationModel(
        [1.5, 1.4, 1.6], [0.3, 0.31, 0.29], t, 25.0, rng.normal(0, 1e-3, (3, 3)), rng.normal(0, 1e-4, (3, 2))
    )
    m = rng.normal(size=(50, 3))
    temp = rng.uniform(0, 50, 50)
    assert model.normalise(model.raw_from_g(m, temp), temp) == pytest.approx(m, abs=1e-12)
    u = model.raw_from_g(m)
    assert normalise_matrix(u, model.offset, model.matrix) == pytest.approx(m, abs=1e-12)


def test_pipeline_applies_temperature_only_with_temp_c():
    model = CalibrationModel([1.5] * 3, [0.3] * 3, offset_temp_coeffs=[[3e-4, 0, 0], [0, 0, 0], [0, 0, 0]])
    values = model.settings_values()
    config = dataclasses.replace(
        Config(),
        calibration=CalibrationSettings(
            offset=tuple(values["offset"]),
            gain=tuple(values["gain"]),
            offset_temp_coeffs=tuple(tuple(r) for r in values["offset_temp_coeffs"]),
        ),
    )
    n = 400
    t = np.arange(n) * 2_500_000
    temp = np.full(n, 45.0)
    u = model.raw_from_g(np.tile([0.0, 0.0, 1.0], (n, 1)), temp)
    with_temp = Pipeline(config, 400.0).process(SampleBlock(t, u, temp_c=temp))
    assert with_temp.accel_tilt_g == pytest.approx(np.tile([0, 0, 1.0], (n, 1)), abs=1e-12)
    without = Pipeline(config, 400.0).process(SampleBlock(t, u))  # no temperature: the reference-temperature model
    assert without.accel_tilt_g[:, 0] == pytest.approx(np.full(n, 20 * 3e-4 / 0.3))


def test_default_sim_output_is_unchanged_by_the_new_options():
    """Explicit zero options take the same path as before: no temp_c, the same samples."""
    a = SimSensor(SimSettings(realtime=False), realtime=False)
    b = SimSensor(SimSettings(realtime=False, misalignment=(0.0, 0.0, 0.0), gain_temp=(0.0, 0.0, 0.0)), realtime=False)
    a.open()
    b.open()
    x, y = a.read(2.0), b.read(2.0)
    assert x.temp_c is None and np.array_equal(x.accel_raw, y.accel_raw)


def test_sim_temperature_drift_is_mpu6050_like_and_reported():
    s = random_truth(
        np.random.default_rng(4),
        misalignment=False,
        report_temp=True,
        temp_start_c=10.0,
        temp_end_c=40.0,
        temp_ramp_s=30.0,
        offset_temp_g=(1e-3, 1e-3, 1e-3),
        noise_density_ug=0.0,
        adc_bits=0,
    )
    sim = make_sim(s)
    sim.move_to(0.0, 0.0, rate_deg_s=1e12)
    block = sim.read(40.0)
    assert block.temp_c[0] == pytest.approx(10.0) and block.temp_c[-1] == pytest.approx(40.0)
    block = SampleBlock(block.t_mono_ns[1:], block.accel_raw[1:], block.temp_c[1:])
    m = CalibrationModel(s.offset, s.gain).normalise(block.accel_raw)
    drift_mg = 1e3 * (m[-1] - m[0])
    assert drift_mg == pytest.approx([30, 30, 30], abs=0.01)  # tens of mg over 30 degC


def test_sim_misalignment_is_undone_by_the_calibration_matrix():
    s = random_truth(np.random.default_rng(5), noise_density_ug=0.0, adc_bits=0)
    xy, xz, yz = s.misalignment
    model = CalibrationModel(s.offset, s.gain, [[1, xy, xz], [xy, 1, yz], [xz, yz, 1]])
    sim = make_sim(s)
    sim.move_to(30.0, -50.0, rate_deg_s=1e12)
    sim.read(0.01)
    block = sim.read(0.5)
    g = gravity_from_roll_pitch(np.radians(30.0), np.radians(-50.0))
    assert model.normalise(block.accel_raw) == pytest.approx(np.tile(g, (len(block), 1)), abs=1e-12)


def test_move_to_turns_at_the_rate_and_holds():
    sim = make_sim(with_(random_truth(np.random.default_rng(6)), noise_density_ug=0.0))
    sim.read(1.0)
    reached = sim.move_to(0.0, 90.0, rate_deg_s=45.0)
    assert reached == pytest.approx(1.0 + 2.0)  # 90 deg at 45 deg/s from t = 1 s
    assert sim.truth_gravity_tilt(np.array([2.0]))[0] == pytest.approx(
        Rotation.from_euler("y", -45, degrees=True).inv().apply([0, 0, 1]), abs=1e-9
    )
    assert sim.truth_gravity_tilt(np.array([100.0]))[0] == pytest.approx([1, 0, 0], abs=1e-12)
    assert sim.in_hold(np.array([3.5, 1000.0])).all()


def test_to_reference_undoes_the_temperature_terms():
    model = CalibrationModel(
        [1.5, 1.4, 1.6],
        [0.3, 0.31, 0.29],
        offset_temp_coeffs=[[1e-3, 1e-5, 0]] * 3,
        gain_temp_coeffs=[[2e-4, 0, 0]] * 3,
    )
    m = np.random.default_rng(9).normal(size=(20, 3))
    temp = np.linspace(0, 50, 20)
    assert model.to_reference(model.raw_from_g(m, temp), temp) == pytest.approx(model.raw_from_g(m), abs=1e-12)
