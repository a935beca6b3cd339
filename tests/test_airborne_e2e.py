"""The airborne guard end to end (issue 18 item 3): a real `tiltlink run` on the sim's flight profile
(a multirotor whose accelerometer reads along its thrust axis) beside a fake autopilot made of
pymavlink and its own UDP socket on 127.0.0.1.

A quadrotor that says it is armed and in air: once tiltlink has heard it, every tick is rejected
as `airborne` and no ATTITUDE is sent. A rover that says it is armed: nothing is rejected as
airborne, and tiltlink's ATTITUDE flows. The same quadrotor with the sim's gyro (issue 19),
disarmed on the ground until tiltlink's first ATTITUDE, then armed and in air, moving and tilted
with its thrust along body z: the fused ATTITUDE flows throughout and stays within 1° of the
sim's truth (the same seeded sim, rebuilt here from the run's config).
"""

from __future__ import annotations

import re
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from autopilot_peer import AutopilotPeer
from installed import tiltlink_argv
from pymavlink.dialects.v20 import common as mavlink2
from tiltlink.drivers.sim import SimSensor

from tiltlink.config import load_config

RUN_S = 5.0
GYRO_RUN_S = 15.0  # the gyro run: the first hover (3 s) on the ground, then flying


class FakeAutopilot(AutopilotPeer):
    """Armed; every 0.2 s (once tiltlink's port is known) its HEARTBEAT and, if given, EXTENDED_SYS_STATE."""

    def __init__(self, mav_type: int, landed_state: int | None, *, takeoff_on_attitude: bool = False) -> None:
        """takeoff_on_attitude: disarmed and on the ground until tiltlink's first ATTITUDE, then armed, in air."""
        super().__init__(mav_type)
        self.armed = not takeoff_on_attitude
        self.landed_state = mavlink2.MAV_LANDED_STATE_ON_GROUND if takeoff_on_attitude else landed_state
        self.takeoff_ms: int | None = None  # the time_boot_ms of the ATTITUDE that set it flying
        self._takeoff_on_attitude = takeoff_on_attitude
        self._next_send = 0.0

    def step(self) -> None:
        self.pump()
        attitudes = self.of_type("ATTITUDE")
        if self._takeoff_on_attitude and self.takeoff_ms is None and attitudes:
            self.takeoff_ms = attitudes[0][1].time_boot_ms
            self.armed, self.landed_state, self._next_send = True, mavlink2.MAV_LANDED_STATE_IN_AIR, 0.0
        now = time.monotonic()
        if self.peer is not None and now >= self._next_send:
            self._next_send = now + 0.2
            self.heartbeat()
            if self.landed_state is not None:
                self.send(self.mav.extended_sys_state_encode(mavlink2.MAV_VTOL_STATE_UNDEFINED, self.landed_state))


def _accounting(stderr: str) -> tuple[int, int, dict[str, int]]:
    """(ticks, accepted, rejected by reason) from tiltlink's last log lines."""
    ticks, accepted = map(int, re.search(r"(\d+) ticks = accepted (\d+) \+ rejected", stderr).groups())
    rejected_text = re.search(r"rejected (\{[^}]*\}|none)", stderr).group(1)
    rejected = {k: int(v) for k, v in re.findall(r"'(\w+)': (\d+)", rejected_text)}
    return ticks, accepted, rejected


def _finish(proc: subprocess.Popen, autopilot: FakeAutopilot) -> tuple[int, str]:
    """(returncode, stderr) of a run that should have ended, killed if not; the autopilot reads what is left."""
    if proc.poll() is None:
        proc.kill()
    _, err = proc.communicate(timeout=10)
    for _ in range(20):
        autopilot.step()
    autopilot.close()
    return proc.returncode, err


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Both runs at once: {name: (autopilot, returncode, stderr)}."""
    tmp = tmp_path_factory.mktemp("airborne")
    setups = {
        "quadrotor": (mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_LANDED_STATE_IN_AIR),
        "rover": (mavlink2.MAV_TYPE_GROUND_ROVER, None),
    }
    started = {}
    for name, (mav_type, landed) in setups.items():
        autopilot = FakeAutopilot(mav_type, landed)
        config = Path(tmp / f"{name}.toml")
        config.write_text('[rerun]\nsink = "off"\n[sensor.sim]\nprofile = "flight"\nhold_s = [0.5, 1.0]\n')
        argv = tiltlink_argv(
            "run", "--config", str(config), "--duration", str(RUN_S), "--connect", f"udpout:127.0.0.1:{autopilot.port}"
        )
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp, text=True)
        started[name] = (autopilot, proc)
    deadline = time.monotonic() + RUN_S + 40
    while time.monotonic() < deadline and any(p.poll() is None for _, p in started.values()):
        for autopilot, _ in started.values():
            autopilot.step()
    return {name: (autopilot, *_finish(proc, autopilot)) for name, (autopilot, proc) in started.items()}


def test_an_armed_quadrotor_in_air_has_every_accel_only_tick_rejected_as_airborne(runs):
    autopilot, returncode, err = runs["quadrotor"]
    assert returncode == 0, err
    ticks, accepted, rejected = _accounting(err)
    assert "the autopilot says airborne" in err
    # Only the ticks before tiltlink first heard the autopilot (its first poll) may be anything else.
    assert rejected.get("airborne", 0) > 0.9 * ticks, err
    kinds = [msg.get_type() for _, msg in autopilot.received]
    attitudes = kinds.count("ATTITUDE")
    assert attitudes == accepted  # each accepted tick's ATTITUDE, and no other
    texts = [(i, msg.text) for i, (_, msg) in enumerate(autopilot.received) if msg.get_type() == "STATUSTEXT"]
    warned = [i for i, text in texts if "airborne" in text]
    assert warned, texts  # the reject STATUSTEXT names the dominant reason
    assert "ATTITUDE" not in kinds[warned[0] :]  # once rejecting as airborne: no attitude at all


def test_an_armed_rover_is_not_airborne_and_its_attitude_flows(runs):
    autopilot, returncode, err = runs["rover"]
    assert returncode == 0, err
    ticks, accepted, rejected = _accounting(err)
    assert "airborne" not in rejected and "the autopilot says airborne" not in err
    assert accepted > 0.5 * ticks, err
    assert len(autopilot.of_type("ATTITUDE")) == accepted
    assert not any("airborne" in msg.text for _, msg in autopilot.of_type("STATUSTEXT"))


@pytest.fixture(scope="module")
def gyro_run(tmp_path_factory):
    """The quadrotor with the sim's gyro: (autopilot, returncode, stderr, config path)."""
    tmp = tmp_path_factory.mktemp("airborne_gyro")
    config = Path(tmp / "gyro.toml")
    config.write_text('[rerun]\nsink = "off"\n[sensor.sim]\nprofile = "flight"\nhold_s = [3.0, 3.0]\ngyro = true\n')
    autopilot = FakeAutopilot(mavlink2.MAV_TYPE_QUADROTOR, None, takeoff_on_attitude=True)
    argv = tiltlink_argv(
        "run", "--config", str(config), "--duration", str(GYRO_RUN_S), "--connect", f"udpout:127.0.0.1:{autopilot.port}"
    )
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp, text=True)
    deadline = time.monotonic() + GYRO_RUN_S + 40
    while time.monotonic() < deadline and proc.poll() is None:
        autopilot.step()
    return autopilot, *_finish(proc, autopilot), config


def _down_frd(roll_rad: np.ndarray, pitch_rad: np.ndarray) -> np.ndarray:
    """Gravity's direction in the body frame (FRD) from MAVLink roll and pitch."""
    cp = np.cos(pitch_rad)
    return np.stack([-np.sin(pitch_rad), np.sin(roll_rad) * cp, np.cos(roll_rad) * cp], axis=1)


def test_a_quadrotor_with_a_gyro_keeps_its_attitude_within_a_degree_in_the_air(gyro_run):
    autopilot, returncode, err, config = gyro_run
    assert returncode == 0, err
    assert autopilot.takeoff_ms is not None and "the autopilot says airborne" in err, err
    _, accepted, rejected = _accounting(err)
    assert "airborne" not in rejected, err  # fused ticks are exempt from the guard
    attitudes = [msg for _, msg in autopilot.of_type("ATTITUDE")]
    assert len(attitudes) == accepted
    t_s = np.array([msg.time_boot_ms for msg in attitudes]) / 1000.0  # the sim's time: epoch = first sample
    sim = SimSensor(load_config(config).sensor.sim, realtime=False)  # the run's sim: same seed, same truth
    roll_true_deg, pitch_true_deg = sim.truth_mav_deg(t_s)
    down_true = _down_frd(np.radians(roll_true_deg), np.radians(pitch_true_deg))
    down = _down_frd(np.array([m.roll for m in attitudes]), np.array([m.pitch for m in attitudes]))
    error_deg = np.degrees(np.arccos(np.clip(np.sum(down * down_true, axis=1), -1.0, 1.0)))
    flying = t_s >= autopilot.takeoff_ms / 1000.0 + 1.0  # tiltlink has heard IN_AIR by then
    assert t_s.max() >= 6.0, t_s.max()  # three seconds of the flight (the first move starts at 3 s)
    assert np.degrees(np.arccos(down_true[flying, 2])).max() > 10.0  # tilted, the thrust along body z
    assert error_deg.max() <= 1.0, (error_deg.max(), t_s[np.argmax(error_deg)])
    print(f"fused ATTITUDE vs truth: max {error_deg.max():.3f} deg over {flying.sum()} ATTITUDE in the air")
