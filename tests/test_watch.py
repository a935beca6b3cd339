"""`tiltlink watch` (MAVSDK as the ground station): only tiltlink's own values, even beside an autopilot
that shares its system id and sends its own ATTITUDE."""

from __future__ import annotations

import math
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from autopilot_peer import AutopilotPeer
from gcs_peer import free_udp_port
from pymavlink.dialects.v20 import common as mavlink2
from tiltlink.drivers.sim import SimSensor

from tiltlink.app.watch import mavsdk_url
from tiltlink.app.watch_model import Watch
from tiltlink.app.watch_render import attitude_indicator, render
from tiltlink.config import load_config
from tiltlink.core import tilt
from tiltlink.errors import InputError

TILTLINK = Path(sys.executable).with_name("tiltlink")
TILTLINK_ROLL_DEG = -20.0
AUTOPILOT_ROLL_DEG = 30.0
OFFSET_DEG = (3.0, -2.0)  # the autopilot's roll, pitch against the sim's truth in the run beside it: < warn_deg


def test_mavsdk_urls() -> None:
    assert mavsdk_url("udpin:0.0.0.0:14550") == "udpin://0.0.0.0:14550"
    assert mavsdk_url("udpout:10.0.0.2:14550") == "udpout://10.0.0.2:14550"
    assert mavsdk_url("tcp:127.0.0.1:5760") == "tcpout://127.0.0.1:5760"
    assert mavsdk_url("/dev/ttyUSB0,57600") == "serial:///dev/ttyUSB0:57600"
    assert mavsdk_url("udpin://0.0.0.0:14551") == "udpin://0.0.0.0:14551"
    with pytest.raises(InputError, match=r"--connect 'bogus:1': must be udpin:HOST:PORT"):
        mavsdk_url("bogus:1")


def test_attitude_indicator_signs() -> None:
    level = attitude_indicator(0.0, 0.0)
    assert "-o-" in level[4] and set(level[5].strip("|")) == {"."} and set(level[3].strip("|")) == {" "}
    right_down = attitude_indicator(math.radians(20), 0.0)  # right wing down: horizon up on the right
    left_col, right_col = 3, len(right_down[0]) - 4
    assert right_down[2][right_col] == "." and right_down[2][left_col] == " "
    nose_up = attitude_indicator(0.0, math.radians(20))  # nose up: the horizon moves down
    assert "=" in nose_up[6] and nose_up[5].strip("|").strip() == ""
    inverted = attitude_indicator(math.radians(180), 0.0)
    assert set(inverted[0].strip("|")) == {"."}  # the ground is above


def test_watch_shows_the_autopilots_attitude_as_its_own_and_ignores_everyone_elses() -> None:
    now = [100.0]
    w = Watch(clock=lambda: now[0])
    w.on_message("HEARTBEAT", 1, 1, {"type": 2, "autopilot": 3, "system_status": 4})
    w.on_message("HEARTBEAT", 1, 191, {"type": 18, "autopilot": 8, "system_status": 4})
    w.on_message("HEARTBEAT", 1, 154, {"type": 26, "autopilot": 3, "system_status": 4})  # a gimbal: not the autopilot
    for i in range(100):
        now[0] += 0.02
        w.on_message("ATTITUDE", 1, 1, {"roll": 0.5, "pitch": 0.0, "time_boot_ms": i * 20})
        w.on_message("ATTITUDE", 1, 191, {"roll": -0.3, "pitch": 0.1, "time_boot_ms": i * 20})
        w.on_message("ATTITUDE", 1, 154, {"roll": 1.2, "pitch": 0.0, "time_boot_ms": i * 20})
    w.on_message("PARAM_VALUE", 1, 191, {"param_id": "TILT_RATE_HZ", "param_value": 100.0})
    w.on_message("STATUSTEXT", 1, 191, {"text": "tiltlink: started"})
    w.on_message("STATUSTEXT", 1, 5, {"text": "before its HEARTBEAT"})
    w.on_message("HEARTBEAT", 1, 5, {"type": 18, "autopilot": 8, "system_status": 4})
    w.on_message("STATUSTEXT", 1, 1, {"text": "ArduPilot"})
    w.on_message("NAMED_VALUE_FLOAT", 1, 191, {"name": "TILT_DIFF", "value": 45.8, "time_boot_ms": 2000})
    states = {(s.system_id, s.component_id): s for s in w.snapshot()}
    assert states[(1, 191)].roll_rad == -0.3 and states[(1, 1)].roll_rad == 0.5 and states[(1, 154)].roll_rad is None
    assert states[(1, 1)].is_autopilot and not states[(1, 154)].is_autopilot and not states[(1, 191)].is_autopilot
    assert states[(1, 191)].attitude_rate_hz(now[0]) == pytest.approx(50, rel=0.05)
    assert states[(1, 191)].not_published_percent(now[0]) == pytest.approx(50, abs=3)
    assert states[(1, 1)].attitude_rate_hz(now[0]) == 0.0  # the autopilot's ATTITUDE is not counted as tiltlink's
    text = render(list(states.values()), now[0], "test")
    assert "aeronautical (ATTITUDE)  roll  -17.19 deg  pitch   +5.73 deg" in text and "ArduPilot" not in text
    assert "autopilot (ATTITUDE)     roll  +28.65 deg  pitch   +0.00 deg  (system 1 component 1)  (0.0 s ago)" in text
    autopilot_lines = [line for line in text.splitlines() if "+28.65" in line]
    assert len(autopilot_lines) == 2 and all("autopilot (ATTITUDE)" in line for line in autopilot_lines)  # 5 and 191
    assert "+68.75" not in text  # the gimbal's 1.2 rad nowhere
    assert "difference (TILT_DIFF)     45.80 deg  (0.0 s ago)" in text
    assert "not tiltlink: system 1 component 1 (HEARTBEAT type 2, autopilot 3): the autopilot" in text
    assert "not tiltlink: system 1 component 154 (HEARTBEAT type 26, autopilot 3)\n" in text
    assert "STATUSTEXT tiltlink: started" in text and "STATUSTEXT before its HEARTBEAT" in text
    now[0] += 5.0  # TILT_DIFF no longer coming (tiltlink stopped comparing), the autopilot's HEARTBEAT gone
    text = render(w.snapshot(), now[0], "test")
    assert "difference (TILT_DIFF)     45.80 deg  (5.0 s ago, STALE: not comparing now)" in text
    assert "(system 1 component 1, link LOST)  (5.0 s ago)" in text


def test_watch_without_an_autopilot_says_so() -> None:
    w = Watch(clock=lambda: 1.0)
    w.on_message("HEARTBEAT", 3, 191, {"type": 18, "autopilot": 8, "system_status": 4})
    text = render(w.snapshot(), 1.0, "test")
    assert "autopilot (ATTITUDE)     ---  (no autopilot HEARTBEAT heard on system 3)" in text
    assert "difference (TILT_DIFF)       ---  (not sent: no valid tick beside a fresh autopilot ATTITUDE)" in text


def _constant_csv(path: Path, roll_deg: float, seconds: float = 10.0, rate_hz: float = 400.0) -> None:
    n = int(seconds * rate_hz)
    m = tilt.gravity_from_roll_pitch(math.radians(roll_deg), 0.0).tolist()
    rows = "".join(f"{i / rate_hz:.6f},{m[0]!r},{m[1]!r},{m[2]!r}\n" for i in range(n))
    path.write_text("time_s,x,y,z\n" + rows, encoding="utf-8")


def _fake_autopilot(port: int, stop: threading.Event) -> None:
    """An ArduPilot-like autopilot, system 1 component 1, sending HEARTBEAT and its own ATTITUDE (roll 30 deg)."""
    import socket

    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        i = 0
        while not stop.is_set():
            msgs = [mav.attitude_encode(i * 20, math.radians(AUTOPILOT_ROLL_DEG), 0.05, 1.0, 0.0, 0.0, 0.0)]
            if i % 50 == 0:
                msgs.append(
                    mav.heartbeat_encode(
                        mavlink2.MAV_TYPE_QUADROTOR,
                        mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
                        0,
                        0,
                        mavlink2.MAV_STATE_STANDBY,
                    )
                )
            for msg in msgs:
                sock.sendto(msg.pack(mav), ("127.0.0.1", port))
                mav.seq = (mav.seq + 1) % 256
            i += 1
            time.sleep(0.02)


def test_watch_once_reports_only_tiltlinks_values_beside_a_fake_autopilot(tmp_path: Path) -> None:
    pytest.importorskip("mavsdk")
    csv, config = tmp_path / "roll.csv", tmp_path / "tiltlink.toml"
    _constant_csv(csv, TILTLINK_ROLL_DEG)
    config.write_text(
        f'[sensor]\ndriver = "csv"\n[sensor.csv]\npath = "{csv}"\n'
        "[calibration]\noffset = [0.0, 0.0, 0.0]\ngain = [1.0, 1.0, 1.0]\n"
        '[rerun]\nsink = "off"\n',
        encoding="utf-8",
    )
    port = free_udp_port()
    watch = subprocess.Popen(
        [str(TILTLINK), "watch", "--connect", f"udpin:127.0.0.1:{port}", "--once", "--timeout", "12"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    stop = threading.Event()
    autopilot = threading.Thread(target=_fake_autopilot, args=(port, stop), daemon=True)
    run = None
    try:
        time.sleep(0.5)  # watch binds the port
        autopilot.start()
        run = subprocess.Popen(
            [str(TILTLINK), "run", "--config", str(config), "--connect", f"udpout:127.0.0.1:{port}"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        out, err = watch.communicate(timeout=30)
    finally:
        stop.set()
        for proc in (watch, run):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
        autopilot.join(timeout=5)
    assert watch.returncode == 0, out + err
    assert "1 tiltlink component(s), 1 other(s)" in out, out
    assert "system 1 component 191 (tiltlink)  link OK" in out and "sensor OK (ACTIVE)" in out
    assert "not tiltlink: system 1 component 1 (HEARTBEAT type 2, autopilot 3)" in out
    aero = re.search(r"aeronautical \(ATTITUDE\)\s+roll\s+([-+0-9.]+) deg\s+pitch\s+([-+0-9.]+) deg", out)
    full = re.search(r"full range \(paper\)\s+roll\s+([-+0-9.]+) deg\s+pitch\s+([-+0-9.]+) deg", out)
    assert aero and full, out
    assert float(aero.group(1)) == pytest.approx(TILTLINK_ROLL_DEG, abs=0.05)
    assert float(full.group(1)) == pytest.approx(TILTLINK_ROLL_DEG, abs=0.05)
    assert abs(float(aero.group(2))) < 0.05 and abs(float(full.group(2))) < 0.05
    autopilot = re.search(r"autopilot \(ATTITUDE\)\s+roll\s+([-+0-9.]+) deg\s+pitch\s+([-+0-9.]+) deg", out)
    assert autopilot and float(autopilot.group(1)) == pytest.approx(AUTOPILOT_ROLL_DEG, abs=0.01), out
    assert out.count("+30.00") == 1  # on the autopilot's line only
    assert "difference (TILT_DIFF)       ---  (not sent" in out  # tiltlink does not hear this autopilot
    rate = re.search(r"ATTITUDE\s+([0-9.]+) Hz of 50 Hz\s+not published \(rejected or lost\)\s+([0-9.]+) %", out)
    assert rate, out
    assert 40 < float(rate.group(1)) < 60 and float(rate.group(2)) < 20


def test_watch_cli_bad_connect_is_exit_2_and_nobody_heard_is_exit_1() -> None:
    done = subprocess.run(
        [str(TILTLINK), "watch", "--connect", "bogus:1", "--once"], capture_output=True, text=True, timeout=30
    )
    assert done.returncode == 2 and done.stderr.startswith("tiltlink: error: --connect 'bogus:1': must be")
    assert done.stderr.count("\n") == 1
    port = free_udp_port()
    done = subprocess.run(
        [str(TILTLINK), "watch", "--connect", f"udpin:127.0.0.1:{port}", "--once", "--timeout", "1"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert done.returncode == 1, done.stderr
    assert "0 tiltlink component(s), 0 other(s)" in done.stdout
    assert "no tiltlink component (HEARTBEAT type ONBOARD_CONTROLLER) heard" in done.stderr


def test_rerun_stream_logs_what_a_tiltlink_component_sends(tmp_path: Path) -> None:
    """--rerun's conversion, written to a file sink here (the CLI serves it live) and read back."""
    import pyarrow as pa
    import rerun as rr

    from tiltlink.app.watch_rerun import RerunStream
    from tiltlink.config import RerunSettings

    path = tmp_path / "watch.rrd"
    w = Watch()
    stream = RerunStream(RerunSettings(sink="file", path=str(path)))
    w.listeners.append(stream)
    w.on_message("HEARTBEAT", 1, 191, {"type": 18, "autopilot": 8, "system_status": 4})
    w.on_message("HEARTBEAT", 1, 1, {"type": 2, "autopilot": 3, "system_status": 4})
    w.on_message("HEARTBEAT", 1, 154, {"type": 26, "autopilot": 3, "system_status": 4})  # a gimbal
    for i in range(20):
        w.on_message("NAMED_VALUE_FLOAT", 1, 191, {"name": "TILT_ROLL", "value": -20.0, "time_boot_ms": i * 20})
        attitude = {"roll": math.radians(-20.0), "pitch": 0.0, "rollspeed": 0.0, "pitchspeed": 0.0}
        w.on_message("ATTITUDE", 1, 191, {**attitude, "time_boot_ms": i * 20})
        w.on_message("ATTITUDE", 1, 1, {**attitude, "roll": 0.5, "time_boot_ms": 777_000 + i * 20})
        w.on_message("ATTITUDE", 1, 154, {**attitude, "roll": 1.2, "time_boot_ms": i * 20})
        if i % 10 == 9:
            w.on_message("NAMED_VALUE_FLOAT", 1, 191, {"name": "TILT_DIFF", "value": 48.6, "time_boot_ms": i * 20})
    stream.close()

    def logged(entity: str) -> tuple[list[int], list[float]]:
        times, values = [], []
        for chunk in rr.chunk.RrdReader(path).stream():
            if chunk.entity_path == entity and not chunk.is_static:
                batch = chunk.to_record_batch()
                times += batch.column("t").cast(pa.int64()).to_pylist()
                values += [v[0] for v in batch.column("Scalars:scalars").to_pylist()]
        return times, values

    times, values = logged("/angles/mav/roll_deg")
    assert sorted(times) == [i * 20_000_000 for i in range(20)]  # the sender's time_boot_ms
    assert np.allclose(values, -20.0)  # the autopilot's 0.5 rad never appears as tiltlink's
    times, values = logged("/angles/autopilot/roll_deg")
    assert len(values) == 20 and np.allclose(values, math.degrees(0.5))  # the gimbal's 1.2 rad never appears
    assert max(times) < 1_000_000_000  # by arrival, on tiltlink's clock: not the autopilot's time_boot_ms
    times, values = logged("/crosscheck/difference_deg")
    assert sorted(times) == [180_000_000, 380_000_000] and np.allclose(values, 48.6)


def _sim_config(path: Path) -> Path:
    """A still sim pose, no vibration: tiltlink's ticks valid throughout."""
    path.write_text(
        '[sensor.sim]\nvibration_rms_g = 0.0\next_accel = false\nprofile = "static"\nhold_s = [60.0, 60.0]\n'
        '[rerun]\nsink = "off"\n',
        encoding="utf-8",
    )
    return path


class _RelayedAutopilot(AutopilotPeer):
    """The fake autopilot, plus a router's job: tiltlink's datagrams and its own go on to the watch too,
    and the watch's (PARAM_REQUEST_READ) to tiltlink, each over its own real UDP socket."""

    def __init__(self, watch_port: int) -> None:
        super().__init__()
        self.watch = ("127.0.0.1", watch_port)
        self.relay = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.relay.bind(("127.0.0.1", 0))
        self.relay.setblocking(False)

    def send(self, msg: Any) -> None:
        if self.peer is None:
            return
        data = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.sock.sendto(data, self.peer)
        self.relay.sendto(data, self.watch)

    def pump(self) -> list[tuple[float, Any]]:
        new = super().pump()
        for _, msg in new:
            self.relay.sendto(bytes(msg.get_msgbuf()), self.watch)
        while self.peer is not None:
            try:
                data = self.relay.recv(65535)
            except BlockingIOError:
                break
            self.sock.sendto(data, self.peer)
        return new

    def close(self) -> None:
        self.relay.close()
        super().close()


def test_watch_once_shows_both_attitudes_and_the_difference_of_a_real_run_beside_a_fake_autopilot(
    tmp_path: Path,
) -> None:
    """`tiltlink run` on the sim beside an autopilot whose ATTITUDE is the sim's truth + OFFSET_DEG."""
    pytest.importorskip("mavsdk")
    config = _sim_config(tmp_path / "tiltlink.toml")
    sim = SimSensor(load_config(config).sensor.sim, realtime=False, clock_ns=lambda: 0)
    sim.open()
    truth_roll_deg, truth_pitch_deg = (float(a[0]) for a in sim.truth_mav_deg(np.array([1.0])))
    ap_roll_deg, ap_pitch_deg = truth_roll_deg + OFFSET_DEG[0], truth_pitch_deg + OFFSET_DEG[1]
    expected_deg = math.degrees(
        math.acos(
            np.clip(
                np.dot(
                    tilt.gravity_from_roll_pitch(math.radians(truth_roll_deg), math.radians(truth_pitch_deg)),
                    tilt.gravity_from_roll_pitch(math.radians(ap_roll_deg), math.radians(ap_pitch_deg)),
                ),
                -1.0,
                1.0,
            )
        )
    )
    watch_port = free_udp_port()
    watch = subprocess.Popen(
        [str(TILTLINK), "watch", "--connect", f"udpin:127.0.0.1:{watch_port}", "--once", "--timeout", "20"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    peer = _RelayedAutopilot(watch_port)
    run_log = tmp_path / "run.stderr"
    with run_log.open("w") as log:
        run = subprocess.Popen(
            [str(TILTLINK), "run", "--config", str(config), "--connect", f"udpout:127.0.0.1:{peer.port}"],
            stdout=subprocess.DEVNULL,
            stderr=log,
            cwd=tmp_path,
        )
    next_heartbeat_s = next_attitude_s = 0.0
    try:
        while watch.poll() is None and run.poll() is None:
            peer.pump()
            now = time.monotonic()
            if now >= next_heartbeat_s:
                peer.heartbeat()
                next_heartbeat_s = now + 0.5
            if now >= next_attitude_s:  # 50 Hz
                boot_ms = round(now * 1000) % 4_000_000_000  # the autopilot's own clock: not tiltlink's
                roll, pitch = math.radians(ap_roll_deg), math.radians(ap_pitch_deg)
                peer.send(peer.mav.attitude_encode(boot_ms, roll, pitch, 0, 0, 0, 0))
                next_attitude_s = now + 0.02
        out, err = watch.communicate(timeout=30)
    finally:
        for proc in (watch, run):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        peer.close()
    assert watch.returncode == 0, out + err + run_log.read_text()
    assert "1 tiltlink component(s), 1 other(s)" in out, out
    assert "not tiltlink: system 1 component 1 (HEARTBEAT type 2, autopilot 3): the autopilot" in out
    mine = re.search(r"aeronautical \(ATTITUDE\)\s+roll\s+([-+0-9.]+) deg\s+pitch\s+([-+0-9.]+) deg", out)
    theirs = re.search(r"autopilot \(ATTITUDE\)\s+roll\s+([-+0-9.]+) deg\s+pitch\s+([-+0-9.]+) deg\s+\(system 1", out)
    diff = re.search(r"difference \(TILT_DIFF\)\s+([-+0-9.]+) deg\s+\(([0-9.]+) s ago\)", out)
    assert mine and theirs and diff, out
    assert float(mine.group(1)) == pytest.approx(truth_roll_deg, abs=0.1)  # tiltlink's own: the sim's truth
    assert float(mine.group(2)) == pytest.approx(truth_pitch_deg, abs=0.1)
    assert float(theirs.group(1)) == pytest.approx(ap_roll_deg, abs=0.01)  # the autopilot's, as it sent it
    assert float(theirs.group(2)) == pytest.approx(ap_pitch_deg, abs=0.01)
    assert float(diff.group(1)) == pytest.approx(expected_deg, abs=0.15)  # tiltlink's TILT_DIFF
    assert "STALE" not in out and "link LOST" not in out
