"""Issue 5, reliability: `tiltlink run` survives a sensor that is unplugged and plugged back.

The "Replug" figure: the serial bridge is a real pseudo-terminal played by a thread
(tests/serial_bridge_play.py); the port tiltlink opens is a symlink, as /dev/serial/by-id names a
USB bridge. 20 times the test closes the pty (unplug: the link vanishes, as udev removes it) and
creates a new one behind the same link (replug). The installed console script runs throughout and
is heard on a raw UDP socket by pymavlink's MAVLink 2 parser. Each connection plays a different
tilt, so a sample of the old connection (or a filter state carried over) would show.
"""

from __future__ import annotations

import os
import socket
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from installed import tiltlink_argv as _tiltlink
from pymavlink.dialects.v20 import common as mavlink2
from serial_bridge_play import COUNTS_PER_G, BridgePlayer, Pty

from tiltlink.config import ValiditySettings
from tiltlink.core.tilt import gravity_from_roll_pitch, mav_roll_pitch_rad

CYCLES = 20
UP_S = 0.5  # the bridge plays this long after tiltlink publishes again
DOWN_S = 0.3  # unplugged this long
# The motion gate's window in the replug test: each reopened sensor's first window of ticks is `starting`,
# so the default 1 s would make each of the 20 cycles 0.7 s longer without testing anything more.
REPLUG_MOTION_WINDOW_S = 0.3
TILTS_DEG = ((10.0, -20.0), (35.0, 5.0))  # (roll, pitch), alternating per connection


class ThreadedListener(threading.Thread):
    """A raw UDP socket on 127.0.0.1; every message kept with its arrival time (host monotonic)."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.received: list[tuple[float, object]] = []
        self.lock = threading.Lock()
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            try:
                data, _ = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            now = time.monotonic()
            msgs = self.parser.parse_buffer(data) or []
            with self.lock:
                self.received.extend((now, m) for m in msgs)

    def of_type(self, name: str, since: float = 0.0) -> list[tuple[float, object]]:
        with self.lock:
            return [(t, m) for t, m in self.received if t >= since and m.get_type() == name]

    def close(self) -> None:
        self.stop.set()
        self.join(2)
        self.sock.close()


def _plug(link: Path, tilt_deg: tuple[float, float], fmt: str, seed: int) -> tuple[Pty, BridgePlayer]:
    pty = Pty()
    player = BridgePlayer(
        pty.master,
        gravity_from_roll_pitch(np.radians(tilt_deg[0]), np.radians(tilt_deg[1])),
        fmt=fmt,
        rate_hz=1000.0,
        seconds=600.0,
        seed=seed,
    )
    player.start()
    tmp = link.with_name(link.name + ".new")
    os.symlink(pty.path, tmp)
    os.replace(tmp, link)  # atomically, as udev does
    return pty, player


def _unplug(link: Path, pty: Pty, player: BridgePlayer) -> None:
    link.unlink()
    player.stop.set()
    player.join(2)
    pty.close()


def _angles_deg(msg) -> np.ndarray:
    return np.degrees([msg.roll, msg.pitch])


@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["binary", "ascii"])
def test_replug_20_times_recovers_each_time_and_never_publishes_a_wrong_sample(tmp_path, fmt):
    link = tmp_path / "serial" / "by-id" / "usb-tiltlink_bridge-if00"
    link.parent.mkdir(parents=True)
    expected = [np.degrees(mav_roll_pitch_rad(gravity_from_roll_pitch(*np.radians(t)))) for t in TILTS_DEG]
    cfg = tmp_path / "replug.toml"
    cfg.write_text(
        '[sensor]\ndriver = "serial"\n'
        f'[sensor.serial]\nport = "{link}"\nformat = "{fmt}"\nscale = {1 / COUNTS_PER_G!r}\n'
        "rate_hz = 1000.0\nprobe_s = 0.1\n"
        "[calibration]\noffset = [0.0, 0.0, 0.0]\ngain = [1.0, 1.0, 1.0]\n"
        "[mavlink]\nheartbeat_hz = 10.0\nstatustext_min_interval_s = 0.05\n"
        f"[validity]\nmotion_window_s = {REPLUG_MOTION_WINDOW_S}\n"
        f'[rerun]\npath = "{tmp_path / "replug.rrd"}"\n'
    )
    listener = ThreadedListener()
    listener.start()
    pty, player = _plug(link, TILTS_DEG[0], fmt, seed=0)
    proc = subprocess.Popen(
        _tiltlink("run", "--config", str(cfg), "--connect", f"udpout:127.0.0.1:{listener.port}"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=tmp_path,
        text=True,
    )
    plugged_at: list[float] = []
    unplugged_at: list[float] = []
    first_at: list[float] = []  # arrival of the first ATTITUDE of each connection
    first_boot_ms: list[int] = []
    try:
        deadline = time.monotonic() + 15
        while not listener.of_type("ATTITUDE") and time.monotonic() < deadline:
            assert proc.poll() is None, proc.communicate()[1][-2000:]
            time.sleep(0.01)
        assert listener.of_type("ATTITUDE"), "no ATTITUDE at start"
        for cycle in range(CYCLES):
            time.sleep(UP_S)
            unplugged_at.append(time.monotonic())
            _unplug(link, pty, player)
            time.sleep(DOWN_S)
            assert proc.poll() is None, f"tiltlink exited on unplug {cycle}: {proc.communicate()[1][-2000:]}"
            plugged_at.append(time.monotonic())
            pty, player = _plug(link, TILTS_DEG[(cycle + 1) % 2], fmt, seed=cycle + 1)
            deadline = plugged_at[-1] + 5
            while time.monotonic() < deadline:
                att = listener.of_type("ATTITUDE", since=plugged_at[-1])
                if att:
                    first_at.append(att[0][0])
                    first_boot_ms.append(att[0][1].time_boot_ms)
                    break
                time.sleep(0.005)
            else:
                pytest.fail(f"no ATTITUDE within 5 s of replug {cycle}")
        time.sleep(UP_S)
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
        _unplug(link, pty, player)
        listener.close()
    assert proc.returncode == 0, err[-2000:]
    assert "Traceback" not in err, err[-3000:]

    att = listener.of_type("ATTITUDE")
    arrival = np.array([t for t, _ in att])
    boot_s = np.array([m.time_boot_ms for _, m in att]) / 1e3
    # time_boot stays monotonic across every reconnect (one epoch for the whole run).
    assert np.all(np.diff(boot_s) > 0)
    # Host time of time_boot 0: the earliest arrival minus its time_boot (latency >= 0).
    epoch_s = float(np.min(arrival - boot_s))
    recovery_arrival = np.array(first_at) - np.array(plugged_at)
    recovery_sample = epoch_s + np.array(first_boot_ms) / 1e3 - np.array(plugged_at)
    figures = (
        f"replug recovery over {CYCLES} cycles ({fmt}): first ATTITUDE arrival after replug "
        f"median {np.median(recovery_arrival) * 1e3:.0f} ms, max {np.max(recovery_arrival) * 1e3:.0f} ms; "
        f"its sample time after replug median {np.median(recovery_sample) * 1e3:.0f} ms, "
        f"max {np.max(recovery_sample) * 1e3:.0f} ms"
    )
    print(figures)  # shown with pytest -s; README "Reliability" quotes it
    assert len(first_at) == CYCLES
    # issue 5: publishing resumes within 1 s, plus the motion gate's window (a new pipeline judges
    # steadiness afresh: the motion during the gap is unknown)
    assert np.max(recovery_arrival) < 1.0 + REPLUG_MOTION_WINDOW_S, figures

    # No wrong sample: every ATTITUDE is the tilt played on the connection it arrived in.
    bounds = [0.0, *plugged_at, float("inf")]
    for k in range(CYCLES + 1):
        inside = [m for t, m in att if bounds[k] <= t < bounds[k + 1]]
        assert inside, f"no ATTITUDE on connection {k}"
        error = np.abs(np.array([_angles_deg(m) for m in inside]) - expected[k % 2])
        assert np.max(error) < 0.5, f"connection {k}: off by {np.max(error):.3f} deg"

    # While down: CRITICAL heartbeats; while up (after the first tick): ACTIVE. Between the replug and the
    # first tick the ticks are starting (the motion gate's window): either, by the no-valid-tick rule.
    beats = listener.of_type("HEARTBEAT")
    for k in range(CYCLES):
        down = [m.system_status for t, m in beats if unplugged_at[k] + 0.05 < t < plugged_at[k]]
        assert down and all(s == mavlink2.MAV_STATE_CRITICAL for s in down), (k, down)
        up_end = unplugged_at[k + 1] if k + 1 < CYCLES else arrival[-1]
        up = [m.system_status for t, m in beats if first_at[k] + 0.15 < t < up_end]
        assert up and all(s == mavlink2.MAV_STATE_ACTIVE for s in up), (k, up)

    # Exactly one STATUSTEXT per transition, each in its window.
    texts = [(t, m.text.removeprefix("tiltlink: ")) for t, m in listener.of_type("STATUSTEXT")]
    lost = [t for t, text in texts if text.startswith("sensor lost: ")]
    back = [t for t, text in texts if text == "sensor back"]
    assert len(lost) == CYCLES and len(back) == CYCLES, texts
    for k in range(CYCLES):
        assert unplugged_at[k] < lost[k] < plugged_at[k] + 1.0
        assert plugged_at[k] < back[k] < plugged_at[k] + 1.0
    assert all(len(text) <= 50 for _, text in texts)
    assert any(text == "sensor lost: device gone: Input/output error" for _, text in texts), texts
    assert f"sensor lost {CYCLES} times" in err, err[-2000:]

    # Rerun went on through every outage: its events say so, and the recording reads back.
    import rerun as rr

    rows = [c.to_record_batch() for c in rr.chunk.RrdReader(tmp_path / "replug.rrd").stream()]
    events = [t for b in rows if "TextLog:text" in b.schema.names for t in b.column("TextLog:text").to_pylist()]
    flat = [t[0] if isinstance(t, list) else t for t in events]
    assert sum(t.startswith("sensor lost: ") for t in flat) == CYCLES, flat
    assert sum(t == "sensor back" for t in flat) == CYCLES, flat


# Real processes, ptys and sockets on a shared 2-core machine: a rare load-induced miss is retried.
@pytest.mark.flaky(reruns=2)
@pytest.mark.slow
def test_a_sensor_missing_at_start_is_waited_for_and_a_config_error_still_exits_2(tmp_path):
    link = tmp_path / "serial" / "by-id" / "usb-tiltlink_bridge-if00"
    link.parent.mkdir(parents=True)
    cfg = tmp_path / "late.toml"
    body = (
        "[calibration]\noffset = [0.0, 0.0, 0.0]\ngain = [1.0, 1.0, 1.0]\n"
        "[mavlink]\nheartbeat_hz = 10.0\nstatustext_min_interval_s = 0.05\n"
        '[rerun]\nsink = "off"\n[sensor]\ndriver = "serial"\n'
    )
    cfg.write_text(body + f'[sensor.serial]\nport = "{link}"\nscale = {1 / COUNTS_PER_G!r}\nprobe_s = 0.1\n')
    listener = ThreadedListener()
    listener.start()
    proc = subprocess.Popen(
        _tiltlink("run", "--config", str(cfg), "--connect", f"udpout:127.0.0.1:{listener.port}"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=tmp_path,
        text=True,
    )
    pty = player = None
    try:
        deadline = time.monotonic() + 15
        while not listener.of_type("STATUSTEXT") and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(1.0)
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert not listener.of_type("ATTITUDE")
        plugged = time.monotonic()
        pty, player = _plug(link, TILTS_DEG[1], "binary", seed=3)
        while not listener.of_type("ATTITUDE") and time.monotonic() < plugged + 5:
            time.sleep(0.01)
        att = listener.of_type("ATTITUDE")
        assert att and att[0][0] - plugged < 1.0 + ValiditySettings().motion_window_s  # as above
        time.sleep(0.3)
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
        if pty is not None:
            _unplug(link, pty, player)
        listener.close()
    assert proc.returncode == 0, err[-2000:]
    texts = [m.text.removeprefix("tiltlink: ") for _, m in listener.of_type("STATUSTEXT")]
    assert texts[0] == "sensor lost: serial port usb-ti~f00 does not exist", texts
    assert texts[1].startswith("tiltlink started: serial") and texts[2] == "sensor back", texts
    assert len(texts) == 3, texts
    beats = [m.system_status for t, m in listener.of_type("HEARTBEAT") if t < plugged]
    assert beats[-5:] == [mavlink2.MAV_STATE_CRITICAL] * 5
    expected = np.degrees(mav_roll_pitch_rad(gravity_from_roll_pitch(*np.radians(TILTS_DEG[1]))))
    assert np.max(np.abs(np.array([_angles_deg(m) for _, m in att]) - expected)) < 0.5

    # A configuration error is not waited for: one line, exit 2.
    cfg.write_text(body + '[sensor.serial]\nport = ""\n')
    done = subprocess.run(_tiltlink("run", "--config", str(cfg)), capture_output=True, text=True, timeout=30)
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr and "[sensor.serial] port is empty" in done.stderr


def test_gap_bursts_are_counted_and_warned_once_per_burst():
    from tiltlink.app.sensor_link import GapLog, lost_text
    from tiltlink.samples import GAP_DEVICE_RESTART, GAP_LOST_FRAMES, Gap

    log = GapLog(burst_s=1.0)
    s = 1_000_000_000
    events = [
        log.observe((Gap(10 * s, 3, GAP_LOST_FRAMES),)),
        log.observe((Gap(10 * s + s // 2, 2, GAP_LOST_FRAMES), Gap(11 * s, 1, GAP_LOST_FRAMES))),  # same burst
        log.observe((Gap(13 * s, 0, GAP_DEVICE_RESTART),)),  # a new burst
    ]
    assert [e.text if e else None for e in events] == [
        "sensor gap: 3 samples lost (lost_frames)",
        None,
        "sensor gap: 0 samples lost (device_restart)",
    ]
    assert (log.gaps, log.lost) == (4, 6)
    long = "serial port /dev/ttyACM0: no valid binary samples in 2.0 s (check the baud rate (230400), format)"
    assert lost_text(long) == "sensor lost: no valid binary samples in 2.0 s"
    assert len(lost_text("x" * 200)) == 50
    missing = "serial port /dev/ttyACM0 does not exist (hint)"
    assert lost_text(missing) == "sensor lost: serial port ttyACM0 does not exist"


# ----------------------------------------------------------------------------- MAVLink link faults


class StreamReader(threading.Thread):
    """Reads MAVLink 2 from a file descriptor or a connected socket until stopped or closed."""

    def __init__(self, read, received: list, lock: threading.Lock) -> None:
        super().__init__(daemon=True)
        self.read, self.received, self.lock = read, received, lock
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            try:
                data = self.read()
            except (OSError, ValueError):
                return
            if data is None:
                continue
            if not data:
                return
            now = time.monotonic()
            msgs = [m for m in self.parser.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]
            with self.lock:
                self.received.extend((now, m) for m in msgs)


def _pty_read(fd: int):
    import select

    def read():
        if not select.select([fd], [], [], 0.05)[0]:
            return None
        return os.read(fd, 65536)

    return read


def _attitudes(received, lock, since: float) -> list:
    with lock:
        return [(t, m) for t, m in received if t >= since and m.get_type() == "ATTITUDE"]


def _wait_attitude(received, lock, since: float, timeout_s: float) -> float:
    deadline = since + timeout_s
    while time.monotonic() < deadline:
        att = _attitudes(received, lock, since)
        if att:
            return att[0][0]
        time.sleep(0.01)
    pytest.fail(f"no ATTITUDE within {timeout_s} s")


def _samples_over_wall(err: str) -> tuple[float, int]:
    import re

    found = re.search(r"stopped after ([\d.]+) s: (\d+) samples", err)
    assert found, err[-2000:]
    return float(found.group(1)), int(found.group(2))


@pytest.mark.slow
def test_a_serial_autopilot_port_missing_at_start_and_unplugged_later_is_reopened(tmp_path):
    link = tmp_path / "serial" / "by-id" / "usb-ArduPilot_fmuv3-if00"
    link.parent.mkdir(parents=True)
    cfg = tmp_path / "ap.toml"
    rrd = tmp_path / "ap.rrd"
    cfg.write_text(f'[rerun]\npath = "{rrd}"\n[mavlink]\nreconnect_max_s = 0.5\n')
    received: list = []
    lock = threading.Lock()
    proc = subprocess.Popen(
        _tiltlink("run", "--config", str(cfg), "--duration", "6", "--connect", f"{link},115200"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=tmp_path,
        text=True,
    )

    def plug() -> tuple[Pty, StreamReader]:
        pty = Pty()
        reader = StreamReader(_pty_read(pty.master), received, lock)
        reader.start()
        os.symlink(pty.path, link)
        return pty, reader

    def unplug(pty: Pty, reader: StreamReader) -> None:
        link.unlink()
        reader.stop.set()
        reader.join(2)
        pty.close()

    try:
        _wait_started(proc, rrd)
        time.sleep(1.0)
        assert proc.poll() is None, proc.communicate()[1][-2000:]  # no port yet: it runs on
        first_plug = time.monotonic()
        pty, reader = plug()
        first_seen = _wait_attitude(received, lock, first_plug, 3.0)
        time.sleep(0.8)
        unplug(pty, reader)
        unplugged = time.monotonic()
        time.sleep(1.0)
        second_plug = time.monotonic()
        pty, reader = plug()
        second_seen = _wait_attitude(received, lock, second_plug, 3.0)
        time.sleep(0.5)
        _, err = proc.communicate(timeout=20)
        unplug(pty, reader)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err[-2000:]
    assert "Traceback" not in err
    before = [m.time_boot_ms for t, m in _attitudes(received, lock, first_plug) if t < unplugged]
    after = [m.time_boot_ms for t, m in _attitudes(received, lock, second_plug)]
    # The sensor side ran on while the port was gone: time_boot moved on by the time it was away.
    assert after[0] - before[-1] >= 900
    assert first_seen - first_plug < 1.5 and second_seen - second_plug < 1.5
    wall_s, samples = _samples_over_wall(err)
    assert samples >= 0.9 * 400 * (wall_s - 1.0)  # the sim's 400 Hz, all read (start-up aside)
    assert "link down" in err and "link back" in err
    _assert_recorded_throughout(rrd, err)


def _wait_started(proc: subprocess.Popen, rrd: Path) -> None:
    """Until the run has opened its recording (start-up, rerun's import included, takes seconds on a loaded host)."""
    deadline = time.monotonic() + 30
    while not rrd.exists() and time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        time.sleep(0.05)
    assert rrd.exists(), "no recording: tiltlink did not start"


def _assert_recorded_throughout(rrd: Path, err: str) -> None:
    """The Rerun log went on while the MAVLink link was away: every sample read is in it, without a hole."""
    import re

    from tiltlink.rerun.reader import read_rrd

    found = re.search(r"read (\d+) samples = Rerun logged (\d+) \+ dropped (\d+)", err)
    assert found, err[-2000:]
    read, logged, dropped = map(int, found.groups())
    assert logged == read and dropped == 0, found.group(0)
    t_ns = read_rrd(rrd).t_mono_ns
    assert len(t_ns) == logged
    assert np.max(np.diff(t_ns)) < 0.01e9  # the sim's 2.5 ms samples, none missing while the link was down


@pytest.mark.slow
def test_a_tcp_autopilot_absent_at_start_and_gone_later_is_reconnected(tmp_path):
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    cfg = tmp_path / "tcp.toml"
    rrd = tmp_path / "tcp.rrd"
    cfg.write_text(f'[rerun]\npath = "{rrd}"\n[mavlink]\nreconnect_max_s = 0.5\n')
    received: list = []
    lock = threading.Lock()
    proc = subprocess.Popen(
        _tiltlink("run", "--config", str(cfg), "--duration", "6", "--connect", f"tcp:127.0.0.1:{port}"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=tmp_path,
        text=True,
    )

    def serve() -> tuple[socket.socket, socket.socket, StreamReader]:
        server = socket.socket()
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        server.bind(("127.0.0.1", port))
        server.listen(1)
        server.settimeout(5)
        conn, _ = server.accept()
        conn.settimeout(0.05)

        def read():
            try:
                return conn.recv(65536)
            except TimeoutError:
                return None

        reader = StreamReader(read, received, lock)
        reader.start()
        return server, conn, reader

    def hang_up(server, conn, reader) -> None:
        reader.stop.set()
        reader.join(2)
        conn.close()
        server.close()

    try:
        _wait_started(proc, rrd)
        time.sleep(1.0)
        assert proc.poll() is None, proc.communicate()[1][-2000:]  # nobody listening: it runs on
        first = time.monotonic()
        peer = serve()
        _wait_attitude(received, lock, first, 3.0)
        time.sleep(0.8)
        hang_up(*peer)
        gone = time.monotonic()
        time.sleep(1.0)
        second = time.monotonic()
        peer = serve()
        _wait_attitude(received, lock, second, 3.0)
        time.sleep(0.5)
        _, err = proc.communicate(timeout=20)
        hang_up(*peer)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err[-2000:]
    assert "Traceback" not in err
    before = [m.time_boot_ms for t, m in _attitudes(received, lock, first) if t < gone]
    after = [m.time_boot_ms for t, m in _attitudes(received, lock, second)]
    assert after[0] - before[-1] >= 900
    wall_s, samples = _samples_over_wall(err)
    assert samples >= 0.9 * 400 * (wall_s - 1.0)
    assert "link down" in err and "link back" in err
    _assert_recorded_throughout(rrd, err)


# ----------------------------------------------------------------------------- systemd watchdog


@pytest.mark.slow
def test_under_systemd_tiltlink_says_ready_and_pets_the_watchdog_at_half_the_interval(tmp_path):
    """A real AF_UNIX datagram socket stands in for systemd's notify socket."""
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = tmp_path / "notify"
    notify.bind(str(path))
    notify.settimeout(0.1)
    cfg = tmp_path / "sd.toml"
    cfg.write_text('[rerun]\nsink = "off"\n')
    env = dict(os.environ, NOTIFY_SOCKET=str(path), WATCHDOG_USEC="400000")
    listener = ThreadedListener()  # somewhere for the MAVLink to go
    listener.start()
    proc = subprocess.Popen(
        _tiltlink("run", "--config", str(cfg), "--duration", "3", "--connect", f"udpout:127.0.0.1:{listener.port}"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=tmp_path,
        text=True,
        env=env,
    )
    got: list[tuple[float, str]] = []
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and (proc.poll() is None or not got or got[-1][1] != "STOPPING=1"):
        try:
            data = notify.recv(4096)
        except TimeoutError:
            if proc.poll() is not None:
                break
            continue
        got.append((time.monotonic(), data.decode()))
    _, err = proc.communicate(timeout=20)
    notify.close()
    listener.close()
    assert proc.returncode == 0, err[-2000:]
    states = [s for _, s in got]
    assert states[0].split("\n")[0] == "READY=1" and states[-1] == "STOPPING=1", states
    pets = np.array([t for t, s in got if s == "WATCHDOG=1"])
    # Every half interval (0.2 s) for about 3 s; never a gap near the 0.4 s watchdog.
    assert len(pets) >= 10, states
    assert np.max(np.diff(pets)) < 0.35, np.diff(pets)


def test_notifier_from_the_environment_and_the_abstract_namespace():
    from tiltlink.app.sdnotify import SystemdNotifier

    assert SystemdNotifier.from_environment({}) is None
    assert SystemdNotifier.from_environment({"NOTIFY_SOCKET": "relative"}) is None
    name = f"tiltlink-test-{os.getpid()}"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind("\0" + name)
    server.settimeout(2)
    other_pid = {"NOTIFY_SOCKET": "@" + name, "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": str(os.getpid() + 1)}
    n = SystemdNotifier.from_environment(other_pid)
    assert n is not None and n.watchdog_period_ns is None  # the watchdog is meant for another process
    n.close()
    n = SystemdNotifier.from_environment({"NOTIFY_SOCKET": "@" + name, "WATCHDOG_USEC": "1000000"})
    assert n is not None and n.watchdog_period_ns == 500_000_000
    n.ready(0)
    n.tick(400_000_000)  # not yet due
    n.tick(500_000_000)
    assert [server.recv(100) for _ in range(3)] == [b"READY=1", b"WATCHDOG=1", b"WATCHDOG=1"]
    n.close()
    server.close()
    gone = SystemdNotifier("/nonexistent/notify")
    assert gone.notify("READY=1") is False  # never raises
    gone.close()


@pytest.mark.slow
def test_a_bridge_that_stops_sending_is_a_lost_sensor_and_is_back_when_it_sends_again(tmp_path):
    pty = Pty()
    tilt = TILTS_DEG[0]
    m = gravity_from_roll_pitch(*np.radians(tilt))
    player = BridgePlayer(pty.master, m, rate_hz=1000.0, seconds=600.0, seed=1)
    player.start()
    cfg = tmp_path / "silent.toml"
    cfg.write_text(
        '[sensor]\ndriver = "serial"\n'
        f'[sensor.serial]\nport = "{pty.path}"\nscale = {1 / COUNTS_PER_G!r}\nprobe_s = 0.1\ntimeout_s = 0.5\n'
        "[calibration]\noffset = [0.0, 0.0, 0.0]\ngain = [1.0, 1.0, 1.0]\n"
        '[mavlink]\nheartbeat_hz = 10.0\nstatustext_min_interval_s = 0.05\n[rerun]\nsink = "off"\n'
    )
    listener = ThreadedListener()
    listener.start()
    proc = subprocess.Popen(
        _tiltlink("run", "--config", str(cfg), "--connect", f"udpout:127.0.0.1:{listener.port}"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=tmp_path,
        text=True,
    )
    try:
        deadline = time.monotonic() + 15
        while not listener.of_type("ATTITUDE") and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.5)
        player.stop.set()  # the bridge hangs: the port stays, nothing comes
        player.join(2)
        silent = time.monotonic()
        time.sleep(2.0)
        assert proc.poll() is None
        resumed = time.monotonic()
        player = BridgePlayer(pty.master, m, rate_hz=1000.0, seconds=600.0, seed=2)
        player.start()
        while not listener.of_type("ATTITUDE", since=resumed) and time.monotonic() < resumed + 5:
            time.sleep(0.01)
        back = listener.of_type("ATTITUDE", since=resumed)
        time.sleep(0.3)
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
        player.stop.set()
        player.join(2)
        pty.close()
        listener.close()
    assert proc.returncode == 0, err[-2000:]
    assert back, "no ATTITUDE after the bridge sent again"
    recovery_s = back[0][0] - resumed
    print(f"silent bridge: first ATTITUDE {recovery_s * 1e3:.0f} ms after it sent again")
    assert recovery_s < 2.0  # backoff (<= 0.5 s) + an open attempt in progress (<= timeout_s) + probe_s
    texts = [(t, msg.text.removeprefix("tiltlink: ")) for t, msg in listener.of_type("STATUSTEXT")]
    lost = [(t, x) for t, x in texts if x.startswith("sensor lost: ")]
    assert [x for _, x in lost] == ["sensor lost: no valid sample for 0.5 s"], texts
    assert silent + 0.4 < lost[0][0] < silent + 1.5
    assert not [t for t, _ in listener.of_type("ATTITUDE") if lost[0][0] + 0.05 < t < resumed], "ATTITUDE while lost"
    assert [x for _, x in texts if x == "sensor back"] == ["sensor back"]
    beats = [msg.system_status for t, msg in listener.of_type("HEARTBEAT") if silent + 1.0 < t < resumed]
    assert beats and set(beats) == {mavlink2.MAV_STATE_CRITICAL}
    expected = np.degrees(mav_roll_pitch_rad(m))
    error = np.abs(np.array([_angles_deg(msg) for _, msg in listener.of_type("ATTITUDE")]) - expected)
    assert np.max(error) < 0.5
