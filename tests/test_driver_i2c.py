"""The ADXL345 and MPU-6050 drivers against register-level chip models on a replayed clock."""

from __future__ import annotations

import numpy as np
import pytest
from chipmodels import (
    ADXL_BW_RATE,
    ADXL_DATA_FORMAT,
    ADXL_FIFO_CTL,
    ADXL_POWER_CTL,
    MPU_ACCEL_CONFIG,
    MPU_CONFIG,
    MPU_FIFO_EN,
    MPU_PWR_MGMT_1,
    MPU_SMPLRT_DIV,
    Adxl345Model,
    I2cBusModel,
    Mpu6050Model,
    ReplayClock,
)
from tiltlink.drivers import create_driver
from tiltlink.drivers.adxl345 import Adxl345Sensor
from tiltlink.drivers.mpu6050 import Mpu6050Sensor

from tiltlink.config import Adxl345Settings, Mpu6050Settings, config_from_dict
from tiltlink.errors import ConfigError, DriverError
from tiltlink.samples import GAP_FIFO_OVERRUN


def _motion(seed: int):
    """Gravity tilted and wobbling, plus vibration and noise: every sample differs."""
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi, 3)

    def accel_g(t: np.ndarray) -> np.ndarray:
        t = np.asarray(t)[:, None]
        g = np.array([0.3, -0.4, 0.866]) + 0.05 * np.sin(2 * np.pi * 0.5 * t + phase)
        g = g + 0.2 * np.sin(2 * np.pi * 137.0 * t + phase[::-1])
        return g + 0.004 * np.sin(1e4 * t * (1 + np.arange(3)))  # deterministic "noise"

    return accel_g


def _run(driver, clock, seconds: float, block_s: float = 0.01):
    blocks = []
    end = clock.now_ns + round(seconds * 1e9)
    while clock.now_ns < end:
        blocks.append(driver.read(block_s))
    return blocks


def _joined(blocks):
    return (
        np.concatenate([b.t_mono_ns for b in blocks]),
        np.concatenate([b.accel_raw for b in blocks]),
        [g for b in blocks for g in b.gaps],
    )


# ----------------------------------------------------------------------------- ADXL345


def _adxl(bus_hz=400_000.0, osc_error=0.012, **settings):
    clock = ReplayClock()
    chip = Adxl345Model(clock, _motion(1), osc_error=osc_error)
    bus = I2cBusModel(clock, chip, bus_hz=bus_hz)
    driver = Adxl345Sensor(Adxl345Settings(**settings), bus=bus, clock_ns=clock.monotonic_ns, sleep=clock.sleep)
    return clock, chip, bus, driver


def test_adxl345_sustains_3200_hz_with_no_lost_sample():
    clock, chip, bus, driver = _adxl()
    with driver:
        assert driver.sample_rate_hz == 3200.0
        assert chip.reg[ADXL_BW_RATE] == 0x0F and chip.reg[ADXL_DATA_FORMAT] == 0x0B
        assert chip.reg[ADXL_FIFO_CTL] == 0x90 and chip.reg[ADXL_POWER_CTL] == 0x08
        blocks = _run(driver, clock, 6.0)
    t, g, gaps = _joined(blocks)
    made, made_t = chip.all_made(), chip.all_made_t()
    assert chip.lost == 0 and gaps == [] and driver.lost_samples == 0
    assert len(made) >= 6.0 * 3200 * 1.012 - 1
    assert len(made) - len(g) <= 32  # at most what is still in the FIFO at the end
    np.testing.assert_array_equal(g, made[: len(g)] / 256.0)  # every sample, in order, exact
    assert all(b.temp_c is None for b in blocks)
    # Python calls: a status transfer per poll and one per 21 FIFO levels, not one per sample.
    assert bus.transfers / len(g) < 0.2
    # Times: the chip runs 1.2 % fast; the mapped times follow it within 0.5 ms once fitted.
    err_s = t / 1e9 - made_t[: len(t)]
    settled = made_t[: len(t)] > made_t[0] + 4.0
    assert np.max(np.abs(err_s[settled])) < 0.5e-3
    assert np.all(np.diff(t) > 0)
    assert np.median(np.diff(t[settled])) == pytest.approx(1e9 / 3200 / 1.012, rel=1e-3)


def test_adxl345_on_a_100_khz_bus_overruns_and_counts_the_loss():
    clock, chip, bus, driver = _adxl(bus_hz=100_000.0)
    with driver:
        blocks = _run(driver, clock, 3.0)
    t, g, gaps = _joined(blocks)
    assert chip.lost > 1000  # the bus cannot carry 3200 Hz
    assert gaps and all(gap.kind == GAP_FIFO_OVERRUN for gap in gaps)
    estimated = sum(gap.lost for gap in gaps)
    assert estimated == pytest.approx(chip.lost, rel=0.05)
    assert driver.lost_samples == estimated
    np.testing.assert_array_equal(np.isin(g * 256, chip.all_made()).all(axis=1), True)


def test_adxl345_ranges_and_clipping():
    clock = ReplayClock()
    chip = Adxl345Model(clock, lambda t: np.tile([0.0, 2.5, -1.0], (len(t), 1)))
    driver = Adxl345Sensor(
        Adxl345Settings(range_g=2, rate_hz=100.0),
        bus=I2cBusModel(clock, chip),
        clock_ns=clock.monotonic_ns,
        sleep=clock.sleep,
    )
    with driver:
        assert chip.reg[ADXL_BW_RATE] == 0x0A and chip.reg[ADXL_DATA_FORMAT] == 0x08
        block = driver.read(0.5)
    assert len(block) == pytest.approx(50, abs=2)
    np.testing.assert_array_equal(block.range_high, 511 / 256)
    np.testing.assert_array_equal(block.accel_raw[:, 1], 511 / 256)  # saturated at +2 g
    assert block.clipped().all()


# ----------------------------------------------------------------------------- MPU-6050


def _mpu(bus_hz=400_000.0, osc_error=-0.02, **settings):
    clock = ReplayClock()
    chip = Mpu6050Model(clock, _motion(2), osc_error=osc_error, temp_c=31.2)
    bus = I2cBusModel(clock, chip, bus_hz=bus_hz)
    driver = Mpu6050Sensor(Mpu6050Settings(**settings), bus=bus, clock_ns=clock.monotonic_ns, sleep=clock.sleep)
    return clock, chip, bus, driver


@pytest.mark.parametrize("bus_hz", [400_000.0, 100_000.0])
def test_mpu6050_sustains_1_khz_with_temperature_and_no_lost_sample(bus_hz):
    clock, chip, bus, driver = _mpu(bus_hz=bus_hz, gyro=False)  # the gyro: test_driver_mpu6050_gyro.py
    with driver:
        assert driver.sample_rate_hz == 1000.0
        assert chip.resets == 1 and chip.reg[MPU_PWR_MGMT_1] == 0x01
        assert chip.reg[MPU_CONFIG] == 3 and chip.reg[MPU_SMPLRT_DIV] == 0  # 44 Hz DLPF, 1 kHz
        assert chip.reg[MPU_ACCEL_CONFIG] == 0x08 and chip.reg[MPU_FIFO_EN] == 0x88  # +-4 g; accel + temp
        blocks = _run(driver, clock, 6.0)
    assert chip.reg[MPU_PWR_MGMT_1] & 0x40  # asleep after close
    t, g, gaps = _joined(blocks)
    made, made_t = chip.all_made(), chip.all_made_t()
    assert chip.lost == 0 and gaps == []
    # The chip samples from the moment it wakes; the FIFO takes them from FIFO_EN on (a few later).
    start = np.flatnonzero((made / 8192.0 == g[0]).all(axis=1))[0]
    assert start <= 10
    made, made_t = made[start:], made_t[start:]
    assert len(made) >= 6.0 * 1000 * 0.98 - 1 and len(made) - len(g) <= 128
    np.testing.assert_array_equal(g, made[: len(g)] / 8192.0)
    temps = np.concatenate([b.temp_c for b in blocks])
    np.testing.assert_allclose(temps, chip.temp_raw() / 340 + 36.53)
    assert abs(temps[0] - 31.2) < 0.01
    assert bus.transfers / len(g) < 0.25  # two per poll, a poll per 10 ms block
    err_s = t / 1e9 - made_t[: len(t)]
    settled = made_t[: len(t)] > made_t[0] + 4.0
    assert np.max(np.abs(err_s[settled])) < 1e-3


def test_mpu6050_rate_divider_dlpf_and_accel_only_fifo():
    clock, chip, bus, driver = _mpu(rate_hz=250.0, dlpf_hz=260, range_g=16, temperature=False, gyro=False)
    with driver:
        assert chip.reg[MPU_CONFIG] == 0 and chip.reg[MPU_SMPLRT_DIV] == 31  # 8 kHz / 32
        assert chip.reg[MPU_FIFO_EN] == 0x08 and chip.reg[MPU_ACCEL_CONFIG] == 0x18
        block = driver.read(1.0)
    assert block.temp_c is None
    # A second on the driver's clock: the chip runs 2 % slow, which the clock map fits only after 1 s.
    assert 250 * 0.98 - 3 <= len(block) <= 251
    made = chip.all_made() / 2048.0
    start = np.flatnonzero((made == block.accel_raw[0]).all(axis=1))[0]
    np.testing.assert_array_equal(block.accel_raw, made[start : start + len(block)])
    np.testing.assert_array_equal(block.range_low, -16.0)


def test_mpu6050_fifo_overflow_is_a_gap_of_the_right_size():
    clock, chip, bus, driver = _mpu(gyro=False)
    with driver:
        before = _run(driver, clock, 5.0)
        clock.sleep(0.5)  # the host stalls: 500 samples made, 128 fit in the FIFO
        after = _run(driver, clock, 2.0)
    _, g, gaps = _joined(before + after)
    assert len(gaps) == 1 and gaps[0].kind == GAP_FIFO_OVERRUN
    in_fifo_at_end = len(chip.fifo) // 8
    truly_lost = len(chip.all_made()) - len(g) - in_fifo_at_end
    assert truly_lost > 300
    assert gaps[0].lost == pytest.approx(truly_lost, abs=2)
    # After the reset the FIFO starts on a frame again: the samples after the gap are exact.
    tail = np.concatenate([b.accel_raw for b in after])[-500:]
    made = chip.all_made() / 8192.0
    start = np.flatnonzero((made == tail[0]).all(axis=1))[-1]
    np.testing.assert_array_equal(tail, made[start : start + len(tail)])


# ----------------------------------------------------------------------------- one wake-up per tick


def _ticks(driver, clock, chip, seconds: float, tick_s: float = 0.02):
    """Reads up to each tick's sample as `tiltlink run` does (_read_s, align_reads); per read: (waits, polls, behind).

    behind: samples the chip made more than a tick before the read returned that it has not handed out.
    """
    rate = driver.sample_rate_hz
    per_tick = rate * tick_s
    delivered = len(driver.read(tick_s))
    first = chip.all_made_t()[0]
    counts = []
    end = clock.now_ns + round(seconds * 1e9)
    while clock.now_ns < end:
        waits, polls = driver.waits, driver.polls
        wanted = max(1, int(np.ceil(per_tick - delivered % per_tick - 1e-9)))
        delivered += len(driver.read(wanted / rate))
        made_t = chip.all_made_t() - first  # the FIFO's first sample is the driver's first
        behind = np.count_nonzero(made_t <= clock.now_ns / 1e9 - first - tick_s) - delivered
        counts.append((driver.waits - waits, driver.polls - polls, behind))
    return np.array(counts)


@pytest.mark.parametrize(
    ("make", "settings", "polls_per_tick"),
    [
        ("mpu", {}, 1),  # 1 kHz: 20 samples a tick, the FIFO holds 128
        ("mpu", {"temperature": False, "rate_hz": 500.0}, 1),
        ("adxl", {"rate_hz": 800.0}, 1),  # 16 samples a tick, the FIFO holds 32
        ("adxl", {}, 3),  # 3200 Hz: 64 samples a tick, read every 24 at most (the FIFO holds 10 ms)
    ],
)
def test_a_read_of_a_tick_sleeps_once_per_fifo_burst_and_is_never_a_tick_late(make, settings, polls_per_tick):
    """Issue 17: one sleep and one burst per 50 Hz tick (or per 3/4 FIFO when a tick does not fit in it)."""
    clock, chip, bus, driver = (_mpu if make == "mpu" else _adxl)(**settings)
    with driver:
        counts = _ticks(driver, clock, chip, 4.0)
    waits, polls, behind = counts.T
    assert len(counts) > 150
    steady = slice(10, None)  # the clock map settles in the first reads
    assert np.all((polls[steady] >= 1) & (polls[steady] <= polls_per_tick)), np.unique(polls, return_counts=True)
    # At most one sleep per burst (none when the burst itself took until the next one is due)
    assert np.all((waits[steady] >= 1) & (waits[steady] <= polls[steady])), np.unique(waits, return_counts=True)
    assert np.max(behind) <= 0  # every sample made a tick before the read returned is out


# ----------------------------------------------------------------------------- wrong chips, unplugging


def test_wrong_chip_ids_name_the_chip_found():
    clock = ReplayClock()
    cases = [
        (
            Adxl345Sensor,
            Adxl345Settings(),
            Adxl345Model(clock, devid=0xE6),
            "adxl345"[:0]
            + "ADXL345: /dev/i2c-1 address 0x53 holds an ADXL346 (DEVID 0xE6), not an ADXL345 (DEVID 0xE5)",
        ),
        (
            Mpu6050Sensor,
            Mpu6050Settings(),
            Mpu6050Model(clock, who_am_i=0x70),
            "MPU-6050: /dev/i2c-1 address 0x68 holds an MPU-6500 (WHO_AM_I 0x70), not an MPU-6050 (WHO_AM_I 0x68)",
        ),
        (
            Mpu6050Sensor,
            Mpu6050Settings(address=0x69),
            Mpu6050Model(clock, who_am_i=0x71, address=0x69),
            "MPU-6050: /dev/i2c-1 address 0x69 holds an MPU-9250 (WHO_AM_I 0x71), not an MPU-6050 (WHO_AM_I 0x68)",
        ),
        (
            Mpu6050Sensor,
            Mpu6050Settings(),
            Mpu6050Model(clock, who_am_i=0x42),
            "MPU-6050: /dev/i2c-1 address 0x68 answers but is not an MPU-6050 (WHO_AM_I reads 0x42, expected 0x68) "
            "and matches no chip tiltlink knows",
        ),
    ]
    for cls, settings, chip, message in cases:
        driver = cls(settings, bus=I2cBusModel(clock, chip), clock_ns=clock.monotonic_ns, sleep=clock.sleep)
        before = bytes(chip.reg)
        with pytest.raises(DriverError) as exc:
            driver.open()
        assert str(exc.value) == message
        assert bytes(chip.reg) == before  # nothing was written to a chip that is not ours


def test_nothing_at_the_address():
    clock = ReplayClock()
    bus = I2cBusModel(clock, Adxl345Model(clock, address=0x1D))
    driver = Adxl345Sensor(Adxl345Settings(address=0x53), bus=bus, clock_ns=clock.monotonic_ns, sleep=clock.sleep)
    with pytest.raises(DriverError, match=r"^ADXL345: nothing answers at /dev/i2c-1 address 0x53 \(Remote I/O error\)"):
        driver.open()


@pytest.mark.parametrize("make", [_adxl, _mpu])
def test_unplugged_chip_raises_driver_error(make):
    clock, chip, bus, driver = make()
    with driver:
        assert len(driver.read(0.2)) > 100
        chip.plugged = False
        with pytest.raises(DriverError) as exc:
            driver.read(0.01)
    message = str(exc.value)
    assert message.startswith(f"{driver.name} on /dev/i2c-1 address 0x{chip.address:02X}: the chip stopped answering")
    assert "\n" not in message


def test_a_missing_bus():
    driver = Adxl345Sensor(Adxl345Settings(bus=250))
    with pytest.raises(DriverError, match=r"^/dev/i2c-250 does not exist \(enable I2C"):
        driver.open()


def test_settings_and_dispatch():
    with pytest.raises(ConfigError, match=r"\[sensor\].adxl345.rate_hz = 3000.0: must be 3200, 1600"):
        config_from_dict({"sensor": {"adxl345": {"rate_hz": 3000}}})
    with pytest.raises(ConfigError, match=r"\[sensor\].mpu6050.address = 83: must be 0x68"):
        config_from_dict({"sensor": {"mpu6050": {"address": 0x53}}})
    with pytest.raises(ConfigError, match=r"\[sensor\].mpu6050.dlpf_hz = 50: must be one of 260"):
        config_from_dict({"sensor": {"mpu6050": {"dlpf_hz": 50}}})
    assert isinstance(create_driver(config_from_dict({"sensor": {"driver": "adxl345"}})), Adxl345Sensor)
    assert isinstance(create_driver(config_from_dict({"sensor": {"driver": "mpu6050"}})), Mpu6050Sensor)
