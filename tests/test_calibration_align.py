"""tiltlink/calibration/align.py: the level trim that makes tiltlink agree with the autopilot."""

from __future__ import annotations

import numpy as np
import pytest
from tiltlink.drivers.sim import SimSensor

from tiltlink.calibration import IDENTITY_AXES, CalibrationError, fit_align, level_trim_deg
from tiltlink.calibration.align import align_trim_deg
from tiltlink.config import Config, SimSettings, config_from_dict
from tiltlink.core.crosscheck import crosscheck_recorded
from tiltlink.core.pipeline import Pipeline
from tiltlink.core.tilt import gravity_from_roll_pitch, mount_rotation
from tiltlink.samples import SampleBlock

MOUNT_ERROR_DEG = (2.0, -np.degrees(np.arccos(np.cos(np.radians(3.0)) / np.cos(np.radians(2.0)))))  # 3.0 deg in all
AP_PERIOD_NS = 33_333_333  # a perfect autopilot's ATTITUDE at 30 Hz


def _config(trim_deg=(0.0, 0.0)) -> Config:
    return config_from_dict(
        {
            "calibration": {"offset": [0.0] * 3, "gain": [1.0] * 3},
            "mount": {"axes": "FLU", "trim_roll_deg": trim_deg[0], "trim_pitch_deg": trim_deg[1]},
        }
    )


def _rest_stream(roll_deg: float, pitch_deg: float, seconds: float = 10.0, seed: int = 5):
    """A sim vehicle standing still at (roll, pitch), its chip mounted MOUNT_ERROR_DEG off; raw in g.

    Returns the block (what the chip reads) and a perfect autopilot's ATTITUDEs (times, roll, pitch rad).
    """
    settings = SimSettings(
        seed=seed, realtime=False, offset=(0.0, 0.0, 0.0), gain=(1.0, 1.0, 1.0), adc_bits=0, ext_accel=False
    )
    sim = SimSensor(settings, realtime=False, clock_ns=lambda: 0)
    sim.open()
    sim.move_to(roll_deg, pitch_deg, rate_deg_s=1e12)
    block = sim.read(seconds)
    # The chip sits rotated on the vehicle: level, it reads roll/pitch MOUNT_ERROR_DEG (the trim undoes exactly that).
    error = mount_rotation(IDENTITY_AXES, *MOUNT_ERROR_DEG).T
    chip = SampleBlock(t_mono_ns=block.t_mono_ns, accel_raw=block.accel_raw @ error.T)
    ap_t = np.arange(5_000_000, int(block.t_mono_ns[-1]), AP_PERIOD_NS, dtype=np.int64)
    roll, pitch = (np.radians(v) for v in sim.truth_mav_deg(ap_t / 1e9))
    return chip, (ap_t, roll, pitch)


def _crosscheck(block: SampleBlock, attitudes, trim_deg=(0.0, 0.0)):
    config = _config(trim_deg)
    ticks = Pipeline(config, 400.0).process(block).ticks
    out, _ = crosscheck_recorded(config.crosscheck, *attitudes, ticks.t_mono_ns, ticks.m_tilt, ticks.valid)
    rest = out.compared & (out.t_ns > 1_000_000_000)  # after the filter's start-up
    return out, ticks.m_tilt[: len(out)], rest


@pytest.mark.parametrize(("roll_deg", "pitch_deg"), [(1.5, -2.0), (20.0, 10.0)])
def test_a_3_deg_mount_error_is_trimmed_within_0_1_deg_and_the_difference_drops_below_0_2_deg(roll_deg, pitch_deg):
    assert np.degrees(np.arccos(mount_rotation(IDENTITY_AXES, *MOUNT_ERROR_DEG)[2, 2])) == pytest.approx(3.0)
    block, attitudes = _rest_stream(roll_deg, pitch_deg)
    out, m_tilt, rest = _crosscheck(block, attitudes)
    # The mount error shows as an offset: all of it level, less tilted (a part turns about gravity there).
    assert 2.5 < np.median(out.difference_deg[rest]) < 3.05
    result = fit_align(m_tilt[rest], out.autopilot_tilt[rest])
    assert result.accepted and result.method == "align"
    assert result.trim_deg == pytest.approx(MOUNT_ERROR_DEG, abs=0.1)
    for key in ("trim_roll_deg", "trim_pitch_deg"):
        assert 0 < result.uncertainties[key] < 0.05
        assert abs(result.values[key] - MOUNT_ERROR_DEG[key == "trim_pitch_deg"]) < 5 * result.uncertainties[key] + 0.01
    trimmed, _, rest = _crosscheck(block, attitudes, result.trim_deg)
    assert rest.sum() > 400 and np.max(trimmed.difference_deg[rest]) < 0.2


def test_a_current_trim_is_replaced_not_added_to():
    block, attitudes = _rest_stream(1.5, -2.0, seconds=4.0)
    out, m_tilt, rest = _crosscheck(block, attitudes, (1.0, 1.0))
    result = fit_align(m_tilt[rest], out.autopilot_tilt[rest], 1.0, 1.0)
    assert result.trim_deg == pytest.approx(MOUNT_ERROR_DEG, abs=0.1)


def test_against_a_level_autopilot_it_is_the_level_trim():
    rng = np.random.default_rng(7)
    m = gravity_from_roll_pitch(np.radians(2.5), np.radians(-1.5)) + rng.normal(0, 1e-3, (200, 3))
    level = np.tile([0.0, 0.0, 1.0], (200, 1))
    (roll, pitch), left = align_trim_deg(m, level)
    assert (roll, pitch) == pytest.approx(level_trim_deg(m), abs=1e-3)
    assert np.median(left) < 0.1


@pytest.mark.parametrize(
    ("m", "a", "message"),
    [
        (np.zeros((1, 3)) + [0, 0, 1], np.zeros((1, 3)) + [0, 0, 1], "1 sample(s); need at least 2"),
        (np.tile([0.0, 0.0, 1.0], (3, 1)), np.tile([0.0, 0.0, 1.0], (2, 1)), "3 readings for 2 autopilot directions"),
        (np.tile([0.0, 0.0, 1.0], (3, 1)), np.tile([np.nan, 0.0, 1.0], (3, 1)), "non-finite or zero row"),
        (np.tile([0.0, 0.0, 1.0], (3, 1)), np.zeros((3, 2)), "must be an (N, 3) block"),
    ],
)
def test_bad_input_is_refused_with_a_message(m, a, message):
    with pytest.raises(CalibrationError, match=message.replace("(", r"\(").replace(")", r"\)")):
        fit_align(m, a)


def test_moving_samples_and_a_huge_trim_are_refused():
    rng = np.random.default_rng(8)
    roll = np.radians(rng.uniform(-20, 20, 300))
    a = gravity_from_roll_pitch(roll, np.zeros(300))
    m = gravity_from_roll_pitch(roll + np.radians(rng.normal(0, 5, 300)), np.zeros(300))  # wobbling against it
    result = fit_align(m, a)
    assert not result.accepted and any("not still" in r for r in result.refusals)
    upright = np.tile([0.0, 0.0, 1.0], (10, 1))
    sideways = np.tile(gravity_from_roll_pitch(np.radians(60.0), 0.0), (10, 1))
    result = fit_align(sideways, upright)
    assert any("beyond 45 deg" in r for r in result.refusals)
