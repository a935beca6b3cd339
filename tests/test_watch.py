"""`tiltlink watch` (MAVSDK as the ground station): only tiltlink's own values, even beside an autopilot
that shares its system id and sends its own ATTITUDE."""

from __future__ import annotations

import math
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from gcs_peer import free_udp_port
from pymavlink.dialects.v20 import common as mavlink2

from tiltlink.app.watch import Watch, attitude_indicator, mavsdk_url, render
from tiltlink.core import tilt
from tiltlink.errors import InputError

TILTLINK = Path(sys.executable).with_name("tiltlink")
TILTLINK_ROLL_DEG = -20.0
AUTOPILOT_ROLL_DEG = 30.0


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


def test_watch_ignores_attitude_of_components_that_are_not_tiltlink() -> None:
    now = [100.0]
    w = Watch(clock=lambda: now[0])
    w.on_message("HEARTBEAT", 1, 1, {"type": 2, "autopilot": 3, "system_status": 4})
    w.on_message("HEARTBEAT", 1, 191, {"type": 18, "autopilot": 8, "system_status": 4})
    for i in range(100):
        now[0] += 0.02
        w.on_message("ATTITUDE", 1, 1, {"roll": 0.5, "pitch": 0.0, "time_boot_ms": i * 20})
        w.on_message("ATTITUDE", 1, 191, {"roll": -0.3, "pitch": 0.1, "time_boot_ms": i * 20})
    w.on_message("PARAM_VALUE", 1, 191, {"param_id": "TILT_RATE_HZ", "param_value": 100.0})
    w.on_message("STATUSTEXT", 1, 191, {"text": "tiltlink: started"})
    w.on_message("STATUSTEXT", 1, 5, {"text": "before its HEARTBEAT"})
    w.on_message("HEARTBEAT", 1, 5, {"type": 18, "autopilot": 8, "system_status": 4})
    w.on_message("STATUSTEXT", 1, 1, {"text": "ArduPilot"})
    states = {(s.system_id, s.component_id): s for s in w.snapshot()}
    assert states[(1, 191)].roll_rad == -0.3 and states[(1, 1)].roll_rad is None
    assert states[(1, 191)].attitude_rate_hz(now[0]) == pytest.approx(50, rel=0.05)
    assert states[(1, 191)].not_published_percent(now[0]) == pytest.approx(50, abs=3)
    text = render(list(states.values()), now[0], "test")
    assert "-17.19 deg" in text and "+28.65" not in text and "ArduPilot" not in text
    assert "not tiltlink: system 1 component 1" in text and "STATUSTEXT tiltlink: started" in text
    assert "STATUSTEXT before its HEARTBEAT" in text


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
    assert "+30.00" not in out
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

    from tiltlink.app.watch import _RerunStream
    from tiltlink.config import RerunSettings

    path = tmp_path / "watch.rrd"
    w = Watch()
    stream = _RerunStream(RerunSettings(sink="file", path=str(path)))
    w.listeners.append(stream)
    w.on_message("HEARTBEAT", 1, 191, {"type": 18, "autopilot": 8, "system_status": 4})
    w.on_message("HEARTBEAT", 1, 1, {"type": 2, "autopilot": 3, "system_status": 4})
    for i in range(20):
        w.on_message("NAMED_VALUE_FLOAT", 1, 191, {"name": "TILT_ROLL", "value": -20.0, "time_boot_ms": i * 20})
        attitude = {"roll": math.radians(-20.0), "pitch": 0.0, "rollspeed": 0.0, "pitchspeed": 0.0}
        w.on_message("ATTITUDE", 1, 191, {**attitude, "time_boot_ms": i * 20})
        w.on_message("ATTITUDE", 1, 1, {**attitude, "roll": 0.5, "time_boot_ms": i * 20})
    stream.close()
    times, values = [], []
    for chunk in rr.chunk.RrdReader(path).stream():
        if chunk.entity_path == "/angles/mav/roll_deg" and not chunk.is_static:
            batch = chunk.to_record_batch()
            times += batch.column("t").cast(pa.int64()).to_pylist()
            values += [v[0] for v in batch.column("Scalars:scalars").to_pylist()]
    assert sorted(times) == [i * 20_000_000 for i in range(20)]  # the sender's time_boot_ms
    assert np.allclose(values, -20.0)  # the autopilot's 0.5 rad never appears
