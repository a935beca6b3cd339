"""`tiltlink run` as a real process, heard by an independent MAVLink 2 parser on a real UDP socket.

Two 10-second runs go in parallel (default sim; sim with vibration and external acceleration
off). The received messages are scored against the sim's truth, reconstructed in this process
from the same seed, and against `tiltlink replay` of the same samples.
"""

from __future__ import annotations

import dataclasses
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from installed import tiltlink_argv as _tiltlink
from pymavlink.dialects.v20 import common as mavlink2
from tiltlink.drivers.sim import SimSensor

from tiltlink.config import Config, SimSettings, load_config
from tiltlink.core.pipeline import Pipeline
from tiltlink.core.tilt import gravity_from_roll_pitch

pytestmark = pytest.mark.slow

RUN_S = 10.0


class Listener:
    """A raw UDP socket on 127.0.0.1 decoding with pymavlink's MAVLink 2 parser."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.messages: dict[str, list] = defaultdict(list)
        self.received_at: dict[str, list[float]] = defaultdict(list)
        self.first_bytes: set[int] = set()

    def pump(self) -> None:
        try:
            data, _ = self.sock.recvfrom(65536)
        except TimeoutError:
            return
        now = time.monotonic()
        self.first_bytes.add(data[0])
        for msg in self.parser.parse_buffer(data) or []:
            self.messages[msg.get_type()].append(msg)
            self.received_at[msg.get_type()].append(now)

    def close(self) -> None:
        self.sock.close()


def _write_config(path: Path, rrd: Path, **sim_changes) -> Path:
    lines = ["[rerun]", f'path = "{rrd}"', "[sensor.sim]"]
    lines += [f"{k} = {str(v).lower() if isinstance(v, bool) else v}" for k, v in sim_changes.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Both runs, started together; returns {name: (config_path, rrd_path, listener, returncode, stderr)}."""
    tmp = tmp_path_factory.mktemp("runs")
    setups = {
        "default": {},
        "calm": {"vibration_rms_g": 0.0, "ext_accel": False},
    }
    started = {}
    for name, changes in setups.items():
        listener = Listener()
        rrd = tmp / f"{name}.rrd"
        cfg = _write_config(tmp / f"{name}.toml", rrd, **changes)
        proc = subprocess.Popen(
            _tiltlink(
                "run", "--config", str(cfg), "--duration", str(RUN_S), "--connect", f"udpout:127.0.0.1:{listener.port}"
            ),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            cwd=tmp,
            text=True,
        )
        started[name] = (cfg, rrd, listener, proc)
    deadline = time.monotonic() + RUN_S + 40
    while time.monotonic() < deadline and any(p.poll() is None for *_, p in started.values()):
        for *_, listener, _p in started.values():
            listener.pump()
    results = {}
    for name, (cfg, rrd, listener, proc) in started.items():
        if proc.poll() is None:
            proc.kill()
        out, err = proc.communicate(timeout=10)
        for _ in range(20):
            listener.pump()
        listener.close()
        results[name] = (cfg, rrd, listener, proc.returncode, err)
    return results


def _expected_ticks(config: Config, seconds: float):
    """The ticks of the same sim, computed in this process: (t_s, valid)."""
    sim = SimSensor(config.sensor.sim, realtime=False, clock_ns=lambda: 0)
    sim.open()
    pipeline = Pipeline(config, sim.sample_rate_hz)
    ticks = pipeline.process(sim.read(seconds)).ticks
    return ticks.t_mono_ns / 1e9, ticks.valid, sim


def test_process_exits_cleanly(runs):
    for name, (*_, code, err) in runs.items():
        assert code == 0, f"{name}: exit {code}: {err[-2000:]}"
        assert "Traceback" not in err


def test_mavlink2_heartbeats(runs):
    _, _, listener, *_ = runs["default"]
    assert listener.first_bytes == {0xFD}
    beats = listener.messages["HEARTBEAT"]
    assert len(beats) >= 9
    hb = beats[-1]
    assert hb.type == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER
    assert hb.autopilot == mavlink2.MAV_AUTOPILOT_INVALID
    assert hb.system_status == mavlink2.MAV_STATE_ACTIVE
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in beats} == {(1, 191)}


def test_attitude_at_50hz_except_rejected_ticks(runs):
    cfg, _, listener, *_ = runs["default"]
    config = load_config(cfg)
    att = listener.messages["ATTITUDE"]
    quat = listener.messages["ATTITUDE_QUATERNION"]
    t_ms = np.array([m.time_boot_ms for m in att])
    assert len(att) > 250  # 500 ticks less the first second (starting: the motion gate's window) and the pushes
    assert np.all(np.diff(t_ms) > 0) and np.all(t_ms % 20 == 0)  # ticks on the 50 Hz grid
    assert [m.time_boot_ms for m in quat] == t_ms.tolist()
    # Exactly the valid ticks of the same sim, computed here, over the span that was received.
    t_s, valid, _ = _expected_ticks(config, RUN_S + 1)
    expected = np.round(t_s[valid] * 1000).astype(int)
    expected = expected[(expected >= t_ms[0]) & (expected <= t_ms[-1])]
    np.testing.assert_array_equal(t_ms, expected)
    in_span = (t_s * 1000 >= t_ms[0]) & (t_s * 1000 <= t_ms[-1])
    assert (~valid[in_span]).sum() >= 25  # the default sim's first external acceleration is in the run
    # The grid spans the run: 50 Hz of sample time, delivered at 50 Hz of wall time.
    ticks_in_span = (t_ms[-1] - t_ms[0]) / 20 + 1
    assert ticks_in_span >= 0.9 * (RUN_S - 1.0) * 50  # the first second is starting (the motion gate)
    arrived = np.array(listener.received_at["ATTITUDE"])
    wall_rate = (ticks_in_span - 1) / (arrived[-1] - arrived[0])
    assert wall_rate == pytest.approx(50.0, rel=0.05)


def _tilt_error_deg(att, sim: SimSensor) -> np.ndarray:
    t = np.array([m.time_boot_ms for m in att]) / 1000
    m = gravity_from_roll_pitch(np.array([a.roll for a in att]), np.array([a.pitch for a in att]))
    truth = sim.truth_gravity_tilt(t)
    return np.degrees(np.arccos(np.clip(np.sum(m * truth, axis=1), -1, 1)))


def test_angles_match_the_sims_truth(runs):
    cfg, _, listener, *_ = runs["default"]
    _, _, sim = _expected_ticks(load_config(cfg), 1)
    err = _tilt_error_deg(listener.messages["ATTITUDE"], sim)
    assert np.sqrt(np.mean(err**2)) <= 0.5


def test_angles_on_holds_without_vibration_or_external_acceleration(runs):
    cfg, _, listener, *_ = runs["calm"]
    _, _, sim = _expected_ticks(load_config(cfg), 1)
    att = listener.messages["ATTITUDE"]
    hold = sim.in_hold(np.array([m.time_boot_ms for m in att]) / 1000)
    assert hold.sum() > 100
    err = _tilt_error_deg([a for a, h in zip(att, hold) if h], sim)
    assert np.sqrt(np.mean(err**2)) <= 0.1


def test_named_values_carry_the_papers_full_range_angles(runs):
    cfg, _, listener, *_ = runs["default"]
    _, _, sim = _expected_ticks(load_config(cfg), 1)
    named = listener.messages["NAMED_VALUE_FLOAT"]
    by_name = defaultdict(dict)
    for m in named:
        by_name[m.name][m.time_boot_ms] = m.value
    assert set(by_name) == {"TILT_PITCH", "TILT_ROLL"}
    att_ms = [m.time_boot_ms for m in listener.messages["ATTITUDE"]]
    assert sorted(by_name["TILT_PITCH"]) == att_ms == sorted(by_name["TILT_ROLL"])
    t = np.array(att_ms) / 1000
    alpha3, beta3 = sim.truth_seed_deg(t)
    pitch = np.array([by_name["TILT_PITCH"][k] for k in att_ms])
    roll = np.array([by_name["TILT_ROLL"][k] for k in att_ms])
    assert np.sqrt(np.mean(((pitch - alpha3 + 180) % 360 - 180) ** 2)) <= 0.5
    assert np.sqrt(np.mean(((roll - beta3 + 180) % 360 - 180) ** 2)) <= 0.5


def _rerun_cli() -> str:
    exe = Path(sys.executable).with_name("rerun")
    return str(exe) if exe.exists() else (shutil.which("rerun") or "rerun")


def test_recording_verifies_and_holds_the_samples(runs):
    import rerun as rr

    _, rrd, _, _, stderr = runs["default"]
    verify = subprocess.run([_rerun_cli(), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)
    assert verify.returncode == 0, verify.stderr
    rows = 0
    for chunk in rr.chunk.RrdReader(str(rrd)).stream():
        if getattr(chunk, "entity_path", None) == "/sensor/raw" and not chunk.is_static:  # not the series style
            rows += chunk.num_rows
    # every sample the run read, by its own accounting line (the count itself depends on start-up time under load)
    accounting = re.search(r"read (\d+) samples = Rerun logged (\d+) \+ dropped 0", stderr)
    assert accounting is not None, stderr
    assert rows == int(accounting[1]) == int(accounting[2])
    assert rows >= 0.8 * RUN_S * 400


def test_replay_gives_the_same_angles_as_the_live_run(runs, tmp_path):
    cfg, _, listener, *_ = runs["default"]
    config = load_config(cfg)
    sim = SimSensor(config.sensor.sim, realtime=False, clock_ns=lambda: 0)
    sim.open()
    block = sim.read(RUN_S + 1)
    csv_path = tmp_path / "samples.csv"
    data = np.column_stack([block.t_mono_ns / 1e9, block.accel_raw])
    np.savetxt(csv_path, data, delimiter=",", header="time_s,x,y,z", comments="", fmt="%.17g")
    out = tmp_path / "out.csv"
    done = subprocess.run(
        _tiltlink("replay", str(csv_path), "--out", str(out), "--config", str(cfg)),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    rows = np.genfromtxt(out, delimiter=",", names=True, dtype=None, encoding="utf-8")
    replayed = {round(float(r["time_s"]) * 1000): r for r in rows}
    att = listener.messages["ATTITUDE"]
    assert len(att) > 250  # the first second is starting (the motion gate's window filling)
    for m in att:
        r = replayed[m.time_boot_ms]
        assert r["valid"] == 1
        assert np.radians(r["mav_roll_deg"]) == pytest.approx(m.roll, abs=1e-6)
        assert np.radians(r["mav_pitch_deg"]) == pytest.approx(m.pitch, abs=1e-6)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_sigterm_closes_the_recording(tmp_path, signum):
    """SIGTERM (systemd stop) and SIGINT (Ctrl-C): exit 0, the recording closed with its footer, verified."""
    listener = Listener()
    rrd = tmp_path / "term.rrd"
    cfg = _write_config(tmp_path / "term.toml", rrd)
    proc = subprocess.Popen(
        _tiltlink("run", "--config", str(cfg), "--connect", f"udpout:127.0.0.1:{listener.port}"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and len(listener.messages["ATTITUDE"]) < 100:
            listener.pump()
        assert len(listener.messages["ATTITUDE"]) >= 100
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
        listener.close()
    assert proc.returncode == 0, err
    assert "Traceback" not in err and f"{signal.Signals(signum).name}: stopping" in err, err[-2000:]
    verify = subprocess.run([_rerun_cli(), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)
    assert verify.returncode == 0, verify.stderr


def test_sim_settings_used_here_are_the_defaults():
    # The e2e runs rely on the default sim being the one the default [calibration] describes.
    config = Config()
    assert config.calibration.offset == SimSettings().offset and config.calibration.gain == SimSettings().gain
    assert dataclasses.asdict(config.sensor.sim) == dataclasses.asdict(SimSettings())
