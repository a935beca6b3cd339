"""The motion gate's numpy reference (tests/reference/motion_gate.py): its statistic, streaming, and BROAD."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from reference.motion_gate import MotionGate, MotionGateSettings
from scipy.spatial.transform import Rotation

from tiltlink.bench import broad

FS = 200.0
SLICE = Path(__file__).parent / "data" / "broad" / "16_undisturbed_fast_translation_B_31-39s.hdf5"


def _rotating(rate_deg_s: float, seconds: float) -> np.ndarray:
    """Gravity direction turning about x at a constant rate, |m| = 1 (eq. 13 passes throughout)."""
    t = np.arange(round(seconds * FS)) / FS
    return Rotation.from_euler("x", (rate_deg_s * t)[:, None], degrees=True).apply([0.0, 0.0, 1.0])


def test_closed_until_the_window_is_full_then_zero_when_still():
    gate = MotionGate(MotionGateSettings(window_s=0.5), FS)
    motion = gate.process(np.tile([0.1, -0.2, 0.97], (300, 1)))  # any length: the direction counts
    assert np.all(np.isnan(motion[:99])) and not gate.steady(motion[:99]).any()
    np.testing.assert_allclose(motion[99:], 0.0, atol=1e-5)  # float64 floor of 1 - |mean u|^2
    assert gate.steady(motion[99:]).all()


@pytest.mark.parametrize("rate_deg_s", [2.0, 8.0, 20.0])
def test_a_steady_rotation_reads_its_rms_angle_about_the_mean(rate_deg_s):
    window_s = 1.0
    gate = MotionGate(MotionGateSettings(window_s=window_s), FS)
    motion = gate.process(_rotating(rate_deg_s, 3.0))
    n = round(window_s * FS)
    angles = rate_deg_s * (np.arange(n) - (n - 1) / 2) / FS  # uniform spread about the middle
    expected = np.degrees(np.arcsin(np.sqrt(1 - np.mean(np.cos(np.radians(angles))) ** 2)))
    np.testing.assert_allclose(motion[n - 1 :], expected, rtol=1e-9)
    assert expected == pytest.approx(rate_deg_s * window_s / np.sqrt(12), rel=1e-3)
    assert gate.steady(motion[n:]).all() == (expected < 4.0)  # 4 deg: about 14 deg/s over 1 s


def test_any_block_split_and_step_give_the_same_bits():
    rng = np.random.default_rng(3)
    m = _rotating(10.0, 2.0) + rng.normal(0, 0.01, (400, 3))
    m[150] = np.nan
    whole = MotionGate(MotionGateSettings(window_s=0.25), FS).process(m)
    pieces = MotionGate(MotionGateSettings(window_s=0.25), FS)
    cuts = np.sort(rng.choice(np.arange(1, 400), 30, replace=False))
    split = np.concatenate([pieces.process(part) for part in np.split(m, cuts)])
    np.testing.assert_array_equal(split, whole)
    one = MotionGate(MotionGateSettings(window_s=0.25), FS)
    np.testing.assert_array_equal([one.step(row) for row in m], whole)


def test_a_non_finite_sample_closes_the_gate_for_one_window_and_reset_forgets():
    gate = MotionGate(MotionGateSettings(window_s=0.1), FS)  # 20 samples
    m = np.tile([0.0, 0.0, 1.0], (100, 1))
    m[50] = [np.nan, 0.0, 1.0]
    open_ = gate.steady(gate.process(m))
    assert not open_[:19].any() and open_[19:50].all()
    assert not open_[50:70].any() and open_[70:].all()
    gate.reset()
    assert np.isnan(gate.step([0.0, 0.0, 1.0]))


def test_disabled_is_always_open():
    gate = MotionGate(MotionGateSettings(enabled=False), FS)
    assert gate.steady(gate.process(_rotating(90.0, 0.5))).all()


def test_on_a_broad_translation_the_gate_rejects_what_eq13_accepts():
    trial = broad.read_broad(SLICE)
    run = broad.run_pipeline(trial, broad.broad_config({"validity": {"motion_gate": False}}))  # eq. 13 alone
    gate = MotionGate(MotionGateSettings(), trial.sample_rate_hz)
    gated = run.valid & gate.steady(gate.process(run.filtered))[run.sample_index]
    before, after = broad.score(trial, run).phase(True), broad.score(trial, run, gated).phase(True)
    assert before.rmse_deg > 40.0 and before.valid == 24
    assert after.valid == 19 and after.rmse_deg < 2.5
    rest = broad.score(trial, run, gated).phase(False)
    assert rest.valid_share > 0.75 and rest.rmse_deg < 0.25  # the first second fills the window
    # the kernel's gate (the defaults) passes exactly these ticks
    np.testing.assert_array_equal(broad.run_pipeline(trial).valid, gated)
