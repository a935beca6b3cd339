"""The MPU-6050's gyro through its FIFO, against the register model (tests/chipmodels.py): every
full scale, 12- and 14-byte frames, saturation, and FIFO overflow with gyro frames."""

from __future__ import annotations

import numpy as np
import pytest
from chipmodels import (
    MPU_CONFIG,
    MPU_FIFO_EN,
    MPU_GYRO_CONFIG,
    I2cBusModel,
    Mpu6050Model,
    ReplayClock,
)
from test_driver_i2c import _motion, _run
from tiltlink.drivers.mpu6050 import Mpu6050Sensor

from tiltlink.config import Mpu6050Settings, config_from_dict
from tiltlink.errors import ConfigError
from tiltlink.samples import GAP_FIFO_OVERRUN

LSB_PER_DEG_S = {250: 131.0, 500: 65.5, 1000: 32.8, 2000: 16.4}  # MPU-6000/6050 Product Specification 6.1


def _rates(peak_deg_s: float, seed: int = 5):
    """A rate on each axis swinging to +-peak_deg_s at its own frequency: every sample differs."""
    phase = np.random.default_rng(seed).uniform(0, 2 * np.pi, 3)

    def gyro_deg_s(t: np.ndarray) -> np.ndarray:
        t = np.asarray(t)[:, None]
        return peak_deg_s * np.sin(2 * np.pi * np.array([1.3, 2.9, 0.7]) * t + phase)

    return gyro_deg_s


def _mpu(gyro_deg_s, **settings):
    clock = ReplayClock()
    chip = Mpu6050Model(clock, _motion(2), osc_error=0.01, temp_c=28.0, gyro_deg_s=gyro_deg_s)
    bus = I2cBusModel(clock, chip)
    driver = Mpu6050Sensor(Mpu6050Settings(**settings), bus=bus, clock_ns=clock.monotonic_ns, sleep=clock.sleep)
    return clock, chip, driver


def _aligned(chip, blocks):
    """The driver's accel, gyro and the chip's made samples from the first one read on."""
    accel = np.concatenate([b.accel_raw for b in blocks])
    gyro = np.concatenate([b.gyro_rad_s for b in blocks])
    lsb_per_g = 16384 >> ((chip.reg[0x1C] >> 3) & 3)
    made = chip.all_made() / lsb_per_g
    start = np.flatnonzero((made == accel[0]).all(axis=1))[0]
    assert start <= 10
    n = len(accel)
    return accel, gyro, made[start : start + n], chip.all_made_gyro()[start : start + n]


@pytest.mark.parametrize("range_deg_s", [250, 500, 1000, 2000])
@pytest.mark.parametrize("temperature", [True, False])
def test_gyro_through_the_fifo_at_each_full_scale(range_deg_s, temperature):
    clock, chip, driver = _mpu(_rates(0.8 * range_deg_s), gyro_range_deg_s=range_deg_s, temperature=temperature)
    with driver:
        fs_sel = {250: 0, 500: 1, 1000: 2, 2000: 3}[range_deg_s]
        assert chip.reg[MPU_GYRO_CONFIG] == fs_sel << 3
        assert chip.reg[MPU_FIFO_EN] == (0xF8 if temperature else 0x78)  # accel (+ temp) + XG YG ZG
        assert chip.reg[MPU_CONFIG] == 3  # DLPF_CFG 3: 44 Hz accel, 42 Hz gyro
        assert driver.describe().endswith("with gyro")
        blocks = _run(driver, clock, 1.5)
    assert chip.lost == 0 and not [g for b in blocks for g in b.gaps]
    accel, gyro, made_accel, made_gyro = _aligned(chip, blocks)
    assert len(accel) > 1400
    np.testing.assert_array_equal(accel, made_accel)
    np.testing.assert_allclose(gyro, np.radians(made_gyro / LSB_PER_DEG_S[range_deg_s]), rtol=1e-12, atol=0)
    assert np.abs(np.degrees(gyro)).max() == pytest.approx(0.8 * range_deg_s, rel=0.01)
    if temperature:
        np.testing.assert_allclose(np.concatenate([b.temp_c for b in blocks]), chip.temp_raw() / 340 + 36.53)
    else:
        assert all(b.temp_c is None for b in blocks)


def test_a_saturated_gyro_reads_as_its_full_scale():
    clock, chip, driver = _mpu(_rates(400.0), gyro_range_deg_s=250)
    with driver:
        blocks = _run(driver, clock, 1.0)
    _, gyro, _, made_gyro = _aligned(chip, blocks)
    rails = (made_gyro == 32767) | (made_gyro == -32768)
    assert rails.sum() > 100
    np.testing.assert_array_equal(np.abs(gyro[rails]), np.radians(250.0))  # [gyro] gyro_range_deg_s = 250 flags it
    np.testing.assert_allclose(gyro[~rails], np.radians(made_gyro[~rails] / 131.0), rtol=1e-12, atol=0)


def test_fifo_overflow_with_gyro_frames_is_a_gap_of_the_right_size():
    clock, chip, driver = _mpu(_rates(300.0), temperature=False)  # 12-byte frames: 85 whole ones in 1024 bytes
    with driver:
        assert driver.fifo_depth == 85
        before = _run(driver, clock, 2.0)
        clock.sleep(0.4)  # the host stalls: 400 samples made, 85 fit in the FIFO
        after = _run(driver, clock, 1.0)
    gaps = [g for b in before + after for g in b.gaps]
    assert len(gaps) == 1 and gaps[0].kind == GAP_FIFO_OVERRUN
    got = sum(len(b) for b in before + after)
    truly_lost = len(chip.all_made()) - got - len(chip.fifo) // 12
    assert truly_lost > 250
    assert gaps[0].lost == pytest.approx(truly_lost, abs=2)
    # After the reset the FIFO starts on a frame again: accel and gyro after the gap are exact and paired.
    accel = np.concatenate([b.accel_raw for b in after])[-500:]
    gyro = np.concatenate([b.gyro_rad_s for b in after])[-500:]
    made = chip.all_made() / 8192.0
    start = np.flatnonzero((made == accel[0]).all(axis=1))[-1]
    np.testing.assert_array_equal(accel, made[start : start + 500])
    np.testing.assert_allclose(gyro, np.radians(chip.all_made_gyro()[start : start + 500] / 16.4), rtol=1e-12, atol=0)


def test_the_chip_model_loses_its_oldest_bytes_on_overflow_off_a_frame_boundary():
    clock = ReplayClock()
    chip = Mpu6050Model(clock, gyro_deg_s=_rates(100.0))
    chip.write_register(0x6B, 0x00)  # awake
    chip.write_register(MPU_FIFO_EN, 0xF8)  # 14-byte frames: 1024 is not a multiple
    chip.write_register(0x38, 0x10)  # FIFO_OFLOW_EN
    chip.write_register(0x6A, 0x40)  # FIFO_EN
    clock.sleep(0.2)
    chip.update()
    assert len(chip.fifo) == 1024 and chip.int_status & 0x10
    made = len(chip.all_made())
    assert chip.lost == pytest.approx(made - 1024 / 14, abs=1)
    assert (made * 14 - 1024) % 14 != 0  # the FIFO now starts inside a frame, as the register map warns


def test_accel_only_fifo_when_the_gyro_is_off():
    clock, chip, driver = _mpu(_rates(100.0), gyro=False)
    with driver:
        assert chip.reg[MPU_FIFO_EN] == 0x88
        assert not driver.describe().endswith("with gyro")
        block = driver.read(0.5)
    assert len(block) > 400 and block.gyro_rad_s is None


def test_gyro_settings_are_validated():
    with pytest.raises(ConfigError, match=r"\[sensor\].mpu6050.gyro_range_deg_s = 300: must be 250, 500, 1000 or 2000"):
        config_from_dict({"sensor": {"mpu6050": {"gyro_range_deg_s": 300}}})
    config = config_from_dict({"sensor": {"mpu6050": {"gyro_range_deg_s": 500, "gyro": False}}})
    assert config.sensor.mpu6050.gyro_range_deg_s == 500 and not config.sensor.mpu6050.gyro
