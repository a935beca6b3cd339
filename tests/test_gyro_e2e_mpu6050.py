"""Gyro-aided tilt end to end from an MPU-6050 (issue 19): `tiltlink run` reads the register model
(tests/chipmodels.py) through its driver at 1 kHz, accel + temperature + gyro in the FIFO, and a
ground station made of pymavlink on a real UDP socket on 127.0.0.1 receives its ATTITUDE.

The I2C bus cannot exist here, so the model stands where ``/dev/i2c-N`` would: the driver's
``open_bus`` hands it out, and it answers smbus2's calls as the data sheet's register map does,
on the host's clock. The chip holds a known attitude, rolls at a known rate, and holds again; its
gyro has a bias and noise, its accelerometer noise. The same run with ``[gyro] use = "off"`` beside
it is the accel-only control.
"""

from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np
import pytest
from chipmodels import I2cBusModel, Mpu6050Model, RealClock
from gcs_peer import GcsPeer
from tiltlink.drivers import i2c_bus

from tiltlink.app.run import RunSummary, run
from tiltlink.config import config_from_dict

PITCH_DEG = 10.0  # held throughout
ROLL_START_DEG, ROLL_RATE_DEG_S = -30.0, 40.0  # the roll: held, then about the body x axis at this rate ...
REST_S, ROLL_S, END_REST_S = 2.5, 1.5, 1.0  # ... for these stretches (rest first: the fused estimator converges)
RUN_S = REST_S + ROLL_S + END_REST_S + 0.3
GYRO_BIAS_DEG_S = np.array([0.6, -0.4, 0.25])  # the chip's zero-rate offset, learnt by tiltlink at rest
GYRO_NOISE_DEG_S, ACCEL_NOISE_G = 0.05, 0.004  # white noise per sample (MPU-6050: ~0.05 deg/s, ~4 mg at 1 kHz)
BUS_FUSED, BUS_ACCEL_ONLY = 3, 4  # the two runs' /dev/i2c-N


def truth_roll_deg(t_s: np.ndarray) -> np.ndarray:
    """Roll (aeronautical, deg) at chip time t_s (0: its first sample)."""
    return ROLL_START_DEG + ROLL_RATE_DEG_S * np.clip(np.asarray(t_s) - REST_S, 0.0, ROLL_S)


def truth_roll_rate_deg_s(t_s: np.ndarray) -> np.ndarray:
    t_s = np.asarray(t_s)
    return np.where((t_s >= REST_S) & (t_s < REST_S + ROLL_S), ROLL_RATE_DEG_S, 0.0)


class RollingChip(Mpu6050Model):
    """An MPU-6050 face-up, X forward (mount FLU), pitched by PITCH_DEG, rolling as ``truth_roll_deg``.

    With pitch held and no yaw, the body rate is (roll rate, 0, 0) in FRD, so the chip's FLU axes
    read it on x alone. The specific force on the chip's axes is (sin θ, sin φ cos θ, cos φ cos θ)
    g (docs/design.md §5). Times are the host's, in seconds; the motion's t = 0 is the first sample
    the chip made, ``fifo_start_s`` that of the first one read from the FIFO (tiltlink's time_boot 0;
    later than the first made when the FIFO overflowed before tiltlink's first read).
    """

    def __init__(self, clock: RealClock, seed: int) -> None:
        self._rng = np.random.default_rng(seed)
        self.t0_s: float | None = None
        self.fifo_start_s: float | None = None
        self._fifo_t: deque[float] = deque()  # host time of each whole sample in the FIFO, oldest first
        super().__init__(clock, self._accel_g, gyro_deg_s=self._gyro_deg_s, temp_c=31.0)

    def _motion_t(self, t_s: np.ndarray) -> np.ndarray:
        if self.t0_s is None:
            self.t0_s = float(t_s[0])
        return np.asarray(t_s) - self.t0_s

    def _accel_g(self, t_s: np.ndarray) -> np.ndarray:
        roll, pitch = np.radians(truth_roll_deg(self._motion_t(t_s))), np.radians(PITCH_DEG)
        f = np.column_stack(
            [np.full_like(roll, np.sin(pitch)), np.sin(roll) * np.cos(pitch), np.cos(roll) * np.cos(pitch)]
        )
        return f + self._rng.normal(0.0, ACCEL_NOISE_G, f.shape)

    def _gyro_deg_s(self, t_s: np.ndarray) -> np.ndarray:
        rate = np.zeros((len(t_s), 3))
        rate[:, 0] = truth_roll_rate_deg_s(self._motion_t(t_s))
        return rate + GYRO_BIAS_DEG_S + self._rng.normal(0.0, GYRO_NOISE_DEG_S, rate.shape)

    def _store(self, counts: np.ndarray, t_s: np.ndarray) -> None:
        super()._store(counts, t_s)
        if self.reg[0x6A] & 0x40:  # USER_CTRL FIFO_EN: these went in the FIFO (the oldest lost on overflow)
            self._fifo_t.extend(t_s.tolist())
            frame = self.frame_bytes(np.zeros((1, 3), np.int64)).shape[1]  # bytes per sample, from FIFO_EN
            while len(self._fifo_t) > len(self.fifo) // frame:
                self._fifo_t.popleft()

    def write_register(self, register: int, value: int) -> None:
        if (register == 0x6A and value & 0x04) or (register == 0x6B and value & 0x80):  # FIFO_RESET, DEVICE_RESET
            self._fifo_t.clear()
        super().write_register(register, value)

    def read_register(self, register: int) -> int:
        if register == 0x74 and self.fifo_start_s is None and self._fifo_t:  # FIFO_R_W: tiltlink's first sample
            self.fifo_start_s = self._fifo_t[0]
        return super().read_register(register)


def _config(bus: int, port: int, use: str):
    return config_from_dict(
        {
            "sensor": {"driver": "mpu6050", "mpu6050": {"bus": bus, "rate_hz": 1000.0}},
            "calibration": {"offset": [0.0, 0.0, 0.0], "gain": [1.0, 1.0, 1.0]},  # the driver's unit is g
            "gyro": {"use": use},
            "mavlink": {"connect": f"udpout:127.0.0.1:{port}"},
            "rerun": {"sink": "off"},
        }
    )


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Both runs at once, each on its own chip and bus: {use: (chip, summary, ATTITUDE messages)}."""
    clock = RealClock()
    chips = {BUS_FUSED: RollingChip(clock, seed=19), BUS_ACCEL_ONLY: RollingChip(clock, seed=20)}
    buses = {number: I2cBusModel(clock, chip) for number, chip in chips.items()}
    peers = {"auto": GcsPeer(), "off": GcsPeer()}
    summaries: dict[str, RunSummary] = {}
    errors: list[BaseException] = []

    def one(use: str, bus: int) -> None:
        try:
            summaries[use] = run(_config(bus, peers[use].port, use), duration_s=RUN_S)
        except BaseException as exc:  # re-raised in the test's thread
            errors.append(exc)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(i2c_bus, "open_bus", lambda number: buses[number])  # /dev/i2c-N is the model
        workers = [
            threading.Thread(target=one, args=("auto", BUS_FUSED), daemon=True),
            threading.Thread(target=one, args=("off", BUS_ACCEL_ONLY), daemon=True),
        ]
        for worker in workers:
            worker.start()
        deadline = time.monotonic() + RUN_S + 30.0
        while any(w.is_alive() for w in workers) and time.monotonic() < deadline:
            for peer in peers.values():
                peer.pump()
        for worker in workers:
            worker.join(5.0)
        for peer in peers.values():
            peer.pump()
            peer.close()
    if errors:
        raise errors[0]
    assert set(summaries) == {"auto", "off"}, "a run did not finish"
    chip_of = {"auto": chips[BUS_FUSED], "off": chips[BUS_ACCEL_ONLY]}
    return {
        use: (chip_of[use], summaries[use], [m for m in peers[use].received if m.get_type() == "ATTITUDE"])
        for use in peers
    }


def _truth_time_s(chip: RollingChip, attitude: list) -> np.ndarray:
    """Chip time of each ATTITUDE: time_boot 0 is the first sample read from the FIFO."""
    assert chip.t0_s is not None and chip.fifo_start_s is not None
    return chip.fifo_start_s - chip.t0_s + np.array([m.time_boot_ms for m in attitude]) / 1e3


def test_the_gyro_reaches_mavlink_through_the_fused_path(runs):
    chip, summary, attitude = runs["auto"]
    made = len(chip.all_made_gyro())  # 1 kHz of accel + temperature + gyro samples, 14-byte FIFO frames ...
    assert made > 1000 * (RUN_S - 1.0) and summary.counters.samples > 0.9 * made  # ... read by tiltlink
    rejected = dict(summary.counters.rejected)
    # The fused estimator's own start-up reason, none of accel-only's (the motion gate's starting/moving)
    assert rejected.get("not_converged", 0) > 0, rejected
    assert not {"starting", "moving", "norm_low", "norm_high"} & set(rejected), rejected
    t = _truth_time_s(chip, attitude)
    rolling = (t > REST_S + 0.03) & (t < REST_S + ROLL_S - 0.03)  # clear of the rate's steps by a tick or two
    assert rolling.sum() >= 0.9 * 50 * (ROLL_S - 0.06)  # ATTITUDE at 50 Hz through the whole roll
    rollspeed = np.degrees([m.rollspeed for m in attitude])
    pitchspeed = np.degrees([m.pitchspeed for m in attitude])
    # The gyro's rate less the bias learnt at rest, from the roll's first tick on (0.06 deg/s per count
    # at +-2000 deg/s); accel-only's rate from the gravity direction takes ~0.15 s to rise to it
    np.testing.assert_allclose(rollspeed[rolling], ROLL_RATE_DEG_S, atol=0.5)
    np.testing.assert_allclose(pitchspeed[rolling], 0.0, atol=0.5)
    held = (t > REST_S + ROLL_S + 0.03) | (t < REST_S - 0.03)
    np.testing.assert_allclose(rollspeed[held], 0.0, atol=0.5)
    np.testing.assert_allclose(pitchspeed[held], 0.0, atol=0.5)


def test_the_fused_attitude_follows_the_chip_through_the_roll(runs):
    chip, _, attitude = runs["auto"]
    t = _truth_time_s(chip, attitude)
    roll_error = np.degrees([m.roll for m in attitude]) - truth_roll_deg(t)
    pitch_error = np.degrees([m.pitch for m in attitude]) - PITCH_DEG
    assert t.min() < REST_S - 0.5 and t.max() > REST_S + ROLL_S + 0.5  # published before, through and after
    # Converged on the rest, still carrying what the gyro bias turned before it was learnt (0.6 deg/s
    # for 1.5 s: ~1 deg, decaying at the rest time constant) ...
    np.testing.assert_allclose(roll_error, 0.0, atol=1.5)
    np.testing.assert_allclose(pitch_error, 0.0, atol=1.0)
    # ... and within 0.5 deg from the start of the roll on, the gyro carrying it
    np.testing.assert_allclose(roll_error[t > REST_S], 0.0, atol=0.5)
    np.testing.assert_allclose(pitch_error[t > REST_S], 0.0, atol=0.5)


def test_accel_only_on_the_same_chip_is_gated_while_it_rolls(runs):
    """The control: with [gyro] use = "off", the motion gate rejects the roll as `moving` once its
    window sees it (the first few tenths of a second pass)."""
    chip, summary, attitude = runs["off"]
    rejected = dict(summary.counters.rejected)
    assert rejected.get("moving", 0) > 0 and "not_converged" not in rejected, rejected
    t = _truth_time_s(chip, attitude)
    assert np.any(t < REST_S)  # at rest it is published
    assert not np.any((t > REST_S + 0.6) & (t < REST_S + ROLL_S)), "accel-only published through the roll"
