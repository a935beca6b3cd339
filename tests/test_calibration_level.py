"""Level trim (SPEC §1): consistent with tilt.mount_rotation, composes with an existing trim."""

from __future__ import annotations

import numpy as np
import pytest

from tiltlink.calibration import CalibrationError, level_trim_deg
from tiltlink.config import mount_matrix
from tiltlink.core.tilt import gravity_from_roll_pitch, mav_roll_pitch_rad, mount_rotation, to_tilt_frame


@pytest.mark.parametrize("axes", ["FLU", "FRD", "RFU", "BRU"])
def test_trim_makes_a_level_vehicle_read_level(axes: str) -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        roll, pitch = rng.uniform(-20, 20, 2)
        # The chip sits on the vehicle rotated so that, mounted with `axes`, level reads (roll, pitch).
        m_tilt_untrimmed = gravity_from_roll_pitch(np.radians(roll), np.radians(pitch))
        m_sensor = np.asarray(mount_matrix(axes), dtype=float) @ m_tilt_untrimmed
        block = m_sensor + rng.normal(0, 1e-3, (500, 3))
        old = rng.uniform(-5, 5, 2)
        m_pipeline = to_tilt_frame(block, mount_rotation(mount_matrix(axes), *old))
        trim = level_trim_deg(m_pipeline, *old)
        assert trim == pytest.approx((roll, pitch), abs=0.02)
        level = to_tilt_frame(m_sensor, mount_rotation(mount_matrix(axes), *trim))
        mav_roll, mav_pitch = mav_roll_pitch_rad(level)
        assert np.degrees([mav_roll, mav_pitch]) == pytest.approx([0, 0], abs=0.02)


def test_one_sample_and_mean() -> None:
    m = gravity_from_roll_pitch(np.radians(2.0), np.radians(-1.0))
    assert level_trim_deg(m) == pytest.approx((2.0, -1.0))
    assert level_trim_deg(np.vstack([m, m])) == pytest.approx((2.0, -1.0))


@pytest.mark.parametrize(
    ("reading", "message"),
    [
        (np.array([0.0, 0.0, 0.0]), "not finite or is zero"),
        (np.array([np.nan, 0.0, 1.0]), "not finite or is zero"),
        (np.array([0.0, 1.0, 0.2]), "within 45 deg"),
        (np.zeros((0, 3)), "not finite or is zero"),
        (np.zeros((2, 2)), "expected a (3,) sample"),
    ],
)
def test_refusals(reading: np.ndarray, message: str) -> None:
    with pytest.raises(CalibrationError, match=message.replace("(", r"\(").replace(")", r"\)")):
        level_trim_deg(reading)
