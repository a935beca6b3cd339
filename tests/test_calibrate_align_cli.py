"""`tiltlink calibrate align --live` (issue 20) as a real process beside a fake autopilot on 127.0.0.1.

The sim stands level; the config's [mount] trim is 3 deg off (roll 2.0, pitch -2.236), so tiltlink
reads 3 deg of tilt the autopilot does not. Align writes the trim that takes it out (0, 0 within
0.1 deg); a `tiltlink run` with the written config then reads a TILT_DIFF below 0.2 deg.
"""

from __future__ import annotations

import math
import subprocess
import time
from pathlib import Path

import pytest
from autopilot_peer import AutopilotPeer
from installed import tiltlink_argv

from tiltlink.calibration import IDENTITY_AXES
from tiltlink.config import load_config
from tiltlink.core.tilt import mount_rotation

pytestmark = pytest.mark.slow

WRONG_TRIM_DEG = (2.0, -2.236)
CONFIG = f"""[sensor.sim]
profile = "static"
hold_s = [60.0, 60.0]
vibration_rms_g = 0.0
ext_accel = false

[mount]
trim_roll_deg = {WRONG_TRIM_DEG[0]}
trim_pitch_deg = {WRONG_TRIM_DEG[1]}

[rerun]
sink = "off"
"""


def _beside_autopilot(argv: list[str], cwd: Path) -> tuple[subprocess.CompletedProcess, AutopilotPeer]:
    """Runs argv while a level, disarmed quadrotor's autopilot sends HEARTBEAT (5 Hz) and ATTITUDE (50 Hz)."""
    peer = AutopilotPeer()
    proc = subprocess.Popen(
        [*argv, "--connect", f"udpout:127.0.0.1:{peer.port}"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=cwd,
        text=True,
    )
    next_heartbeat_s = 0.0
    deadline = time.monotonic() + 60
    while proc.poll() is None and time.monotonic() < deadline:
        peer.pump()
        now = time.monotonic()
        if now >= next_heartbeat_s:
            peer.heartbeat()
            next_heartbeat_s = now + 0.2
        peer.send(peer.mav.attitude_encode(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        time.sleep(0.015)
    if proc.poll() is None:
        proc.kill()
    out, err = proc.communicate(timeout=10)
    peer.close()
    return subprocess.CompletedProcess(argv, proc.returncode, out, err), peer


def test_align_trims_a_3_deg_mount_error_and_the_difference_then_reads_below_0_2_deg(tmp_path):
    config = tmp_path / "tiltlink.toml"
    config.write_text(CONFIG)
    assert math.degrees(math.acos(mount_rotation(IDENTITY_AXES, *WRONG_TRIM_DEG)[2, 2])) == pytest.approx(3.0, abs=0.01)
    done, _ = _beside_autopilot(
        tiltlink_argv("calibrate", "align", "--live", "--config", str(config), "--write", "--align-s", "4"), tmp_path
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "verdict: accepted" in done.stdout and "wrote" in done.stdout, done.stdout
    mount = load_config(config).mount
    assert abs(mount.trim_roll_deg) < 0.1 and abs(mount.trim_pitch_deg) < 0.1, (mount, done.stdout)

    ran, peer = _beside_autopilot(tiltlink_argv("run", "--config", str(config), "--duration", "4"), tmp_path)
    assert ran.returncode == 0, ran.stderr
    diffs = [m.value for _, m in peer.of_type("NAMED_VALUE_FLOAT") if m.name == "TILT_DIFF"]
    assert len(diffs) >= 3, ran.stderr
    assert max(diffs[1:]) < 0.2, diffs  # the first may still carry the filter's start


def test_align_without_live_or_an_autopilot_is_one_line_and_exit_2(tmp_path):
    config = tmp_path / "tiltlink.toml"
    config.write_text(CONFIG)
    no_live = subprocess.run(
        tiltlink_argv("calibrate", "align", "--config", str(config)), capture_output=True, text=True, timeout=60
    )
    assert no_live.returncode == 2 and "calibrate align: needs --live" in no_live.stderr, no_live.stderr
    alone = subprocess.run(
        tiltlink_argv(
            "calibrate", "align", "--live", "--config", str(config), "--align-s", "1", "--connect", "udpout:127.0.0.1:9"
        ),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert alone.returncode == 2 and "0 tick(s) compared with the autopilot" in alone.stderr, alone.stderr
    assert "Traceback" not in alone.stderr
