"""Gyro-aided tilt end to end from the sim (issue 19): a real `tiltlink run` process on the sim with its
gyro at 1 kHz, and pymavlink peers on real UDP sockets on 127.0.0.1 receiving its ATTITUDE, scored
against the sim's truth (``truth_mav_deg``, ``truth_rate_frd``) at each message's time_boot_ms.

* tour: holds and rotations at 20-30 deg/s, to a ground station. The gyro has the sim's default
  bias, bias walk, noise and scale error.
* flight: the multirotor profile (the accelerometer reads along the thrust axis), beside a fake
  autopilot that is a quadrotor on the ground until tiltlink's first ATTITUDE, then armed and in
  the air: the fused ticks are exempt from the airborne guard (accel-only, every tick is rejected
  as ``airborne``, and the fused ATTITUDE's 1-degree bound in the air: tests/test_airborne_e2e.py).

The sim runs without motor vibration here (``vibration_rms_g = 0``), so the two runs differ from
tests/test_airborne_e2e.py's in more than the peer.
"""

from __future__ import annotations

import subprocess
import time

import numpy as np
import pytest
from gcs_peer import GcsPeer
from installed import tiltlink_argv
from pymavlink.dialects.v20 import common as mavlink2
from test_airborne_e2e import FakeAutopilot, _accounting
from tiltlink.drivers.sim import SimSensor

from tiltlink.config import config_from_dict

RUN_S = 7.0
SIM = {"gyro": True, "rate_hz": 1000.0, "vibration_rms_g": 0.0, "hold_s": [2.0, 2.5]}
SETUPS = {
    "tour": {**SIM, "rotation_deg_s": [20.0, 30.0]},
    "flight": {**SIM, "profile": "flight"},
}
FUSED_START_REASONS = {"not_converged"}  # the fused estimator's own, before it has seen rest


def _toml(sim: dict) -> str:
    def value(v: object) -> str:
        if isinstance(v, bool):
            return str(v).lower()
        if isinstance(v, str):
            return f'"{v}"'
        return repr(v)

    return '[rerun]\nsink = "off"\n[sensor.sim]\n' + "".join(f"{k} = {value(v)}\n" for k, v in sim.items())


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Both runs at once: {name: (returncode, stderr, ATTITUDE messages)}."""
    tmp = tmp_path_factory.mktemp("gyro_sim")
    peers = {
        "tour": GcsPeer(),
        "flight": FakeAutopilot(mavlink2.MAV_TYPE_QUADROTOR, None, takeoff_on_attitude=True),
    }
    started = {}
    for name, sim in SETUPS.items():
        config = tmp / f"{name}.toml"
        config.write_text(_toml(sim), encoding="utf-8")
        connect = f"udpout:127.0.0.1:{peers[name].port}"
        argv = tiltlink_argv("run", "--config", str(config), "--duration", str(RUN_S), "--connect", connect)
        started[name] = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp, text=True)
    deadline = time.monotonic() + RUN_S + 40
    while time.monotonic() < deadline and any(p.poll() is None for p in started.values()):
        peers["tour"].pump()
        peers["flight"].step()
    results = {}
    for name, proc in started.items():
        if proc.poll() is None:
            proc.kill()
        _, err = proc.communicate(timeout=10)
        peer = peers[name]
        for _ in range(20):
            peer.pump()
        messages = [m for _, m in peer.received] if name == "flight" else peer.received  # (arrival, msg) there
        peer.close()
        results[name] = (proc.returncode, err, [m for m in messages if m.get_type() == "ATTITUDE"])
    assert peers["flight"].takeoff_ms is not None, results["flight"][1]
    results["flight_takeoff_s"] = peers["flight"].takeoff_ms / 1e3
    return results


def _truth(name: str, attitude: list) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t_s, truth roll deg, truth pitch deg, truth FRD rate deg/s) at each ATTITUDE's time_boot_ms.

    time_boot 0 is the sim's first sample (t = 0); a fresh sim with the run's settings tells the truth.
    """
    sim = SimSensor(config_from_dict({"sensor": {"sim": SETUPS[name]}}).sensor.sim, realtime=False)
    t = np.array([m.time_boot_ms for m in attitude]) / 1e3
    roll, pitch = sim.truth_mav_deg(t)
    return t, roll, pitch, np.degrees(sim.truth_rate_frd(t))


def _errors(name: str, attitude: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_s, tilt error deg (roll and pitch), rate error deg/s (rollspeed and pitchspeed), (N, 2) each)."""
    t, roll, pitch, rate = _truth(name, attitude)
    got = np.degrees([(m.roll, m.pitch, m.rollspeed, m.pitchspeed) for m in attitude])
    return t, got[:, :2] - np.column_stack([roll, pitch]), got[:, 2:] - rate[:, :2]


@pytest.mark.parametrize("name", list(SETUPS))
def test_the_sims_gyro_reaches_mavlink_through_the_fused_path(runs, name):
    returncode, err, attitude = runs[name]
    assert returncode == 0, err
    ticks, accepted, rejected = _accounting(err)
    assert set(rejected) <= FUSED_START_REASONS, rejected  # no starting/moving (accel-only), no airborne
    # Converged after [gyro] rest_min_s (1.5 s) of the first hold, valid on every tick since
    assert rejected.get("not_converged", 0) <= 50 * 1.5 + 1 and accepted == ticks - sum(rejected.values()), err
    assert accepted == len(attitude) and accepted > 100, err


def test_the_tours_attitude_and_rates_follow_the_truth(runs):
    _, _, attitude = runs["tour"]
    t, tilt_error, rate_error = _errors("tour", attitude)
    _, _, _, rate = _truth("tour", attitude)
    assert np.abs(rate[:, :2]).max() > 15.0  # it did rotate, at the 20-30 deg/s asked
    # Rates: the gyro's, bias learnt at rest; its 1-2 % scale error is what is left
    np.testing.assert_allclose(rate_error, 0.0, atol=1.0)  # measured 0.56 deg/s at most
    # Angles (measured: 0.86 deg at most, 0.32 RMS): most of it at convergence (the bias, 0.5-0.8 deg/s,
    # turned for 1.5 s before it was learnt)
    np.testing.assert_allclose(tilt_error, 0.0, atol=1.5)
    assert np.sqrt(np.mean(tilt_error**2)) < 0.8


def test_fused_ticks_flow_while_the_autopilot_says_airborne(runs):
    """Issue 19 item 5: the airborne guard does not reject fused ticks."""
    _, err, attitude = runs["flight"]
    assert "the autopilot says airborne" in err
    t, tilt_error, rate_error = _errors("flight", attitude)
    np.testing.assert_allclose(rate_error, 0.0, atol=1.5)
    flying = t >= runs["flight_takeoff_s"] + 1.0  # tiltlink has heard IN_AIR by then
    assert flying.sum() > 100
    np.testing.assert_allclose(tilt_error[flying], 0.0, atol=1.0)
