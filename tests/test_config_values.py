"""Issue 16, defects 5-7: config values that passed validation and then crashed, rate checks that came
after the first HEARTBEAT, and a FIFO that hung the start. Each is one line naming the file and the
key, exit 2, before anything is opened or sent."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tiltlink.app.cli import main
from tiltlink.config import ConfigError, MavlinkSettings, config_from_dict, load_config

TILTLINK = str(Path(sys.executable).with_name("tiltlink"))


def _one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("tiltlink: error: ") and "Traceback" not in err[0], err
    return err[0]


def _csv(path: Path, rate_hz: float = 400.0, n: int = 400) -> Path:
    t = np.arange(n) / rate_hz
    columns = [t, np.full(n, 1.502), np.full(n, 1.497), np.full(n, 1.813)]  # level, the sim's calibration
    np.savetxt(path, np.column_stack(columns), delimiter=",", header="time_s,x,y,z", comments="", fmt="%.9g")
    return path


@pytest.fixture
def listener() -> socket.socket:
    """A real UDP peer on 127.0.0.1: whatever tiltlink sends before it refuses the config lands here."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    yield sock
    sock.close()


def _received(sock: socket.socket) -> int:
    """Datagrams already delivered (a send on the loopback is delivered before sendto returns)."""
    count = 0
    while True:
        try:
            sock.recv(65536)
        except BlockingIOError:
            return count
        count += 1


# ----------------------------------------------------------------------------- defect 5

CRASHED = [  # each of these passed validation and then crashed run or replay with a traceback (exit 1)
    ("[mavlink]\nheartbeat_hz = 5e-324\n", "[mavlink].heartbeat_hz = 5e-324: must be in [0.1, 10] Hz"),
    ("[mavlink]\nreject_window_s = 1e300\n", "[mavlink].reject_window_s = 1e+300: must be in [0.1, 3600] s"),
    ("[mavlink]\nvibration_hz = 5e-324\n", "[mavlink].vibration_hz = 5e-324: must be 0 (off) or in [0.1, 50] Hz"),
    ("[rates]\nprocess_noise = 1e300\n", "[rates].process_noise = 1e+300: must be in [1e-06, 10000]"),
    ("[rates]\nmeasurement_noise = 1e300\n", "[rates].measurement_noise = 1e+300: must be in [1e-09, 10]"),
    (
        "[filter]\nadaptive_cutoff = true\ncutoff_floor_hz = 1e-300\n",
        "[filter].cutoff_floor_hz = 1e-300: must be >= 0.1 Hz and <= cutoff_ceiling_hz",
    ),
    (
        "[filter]\nnotch = true\nadaptive_cutoff = true\ncutoff_floor_hz = 1e-12\n",
        "[filter].cutoff_floor_hz = 1e-12: must be >= 0.1 Hz",
    ),
    ('[rerun]\nsink = "live"\nbind = "127.0.0.1\\u0000"\n', "[rerun].bind: must not contain control characters"),
    ('[rerun]\ndir = "lo\\u0000gs"\n', "[rerun].dir: must not contain control characters (U+0000 at character 3)"),
    ('[sensor.csv]\npath = "in\\u0000.csv"\n', "[sensor].csv.path: must not contain control characters"),
    ("[filter]\ncutoff_hz = " + "[" * 5000 + "]" * 5000 + "\n", "tables and lists nest deeper than 8 levels"),
    ("[filter]\ncutoff_hz = 1" + "0" * 400 + "\n", "[filter].cutoff_hz = 1000000000000000000000"),  # int > float
]


@pytest.mark.parametrize("command", ["run", "replay"])
@pytest.mark.parametrize(("toml", "message"), CRASHED, ids=[m.split(":")[0][:40] for _, m in CRASHED])
def test_values_that_crashed_are_one_line_naming_the_file_and_the_key_and_exit_2(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    toml: str,
    message: str,
    command: str,
) -> None:
    monkeypatch.chdir(tmp_path)
    config = tmp_path / "tiltlink.toml"
    config.write_text(toml, encoding="utf-8")
    if command == "run":
        argv = ["run", "--config", str(config), "--duration", "1", "--connect", "udpout:127.0.0.1:9"]
    else:
        argv = ["replay", str(_csv(tmp_path / "in.csv")), "--out", str(tmp_path / "out.csv"), "--config", str(config)]
    assert main(argv) == 2
    line = _one_error_line(capsys)
    assert line.startswith(f"tiltlink: error: {config}: ") and message in line, line
    assert len(line) < 400, line  # a value is quoted cut short, never echoed whole
    assert not list(tmp_path.rglob("*.rrd")) and not (tmp_path / "out.csv").exists()


@pytest.mark.parametrize(
    ("connect", "message"),
    [
        ("udpout:127.0.0.1:99999", "port '99999' must be an integer in 1..65535"),
        ("udpout:127.0.0.1:-1", "port '-1' must be an integer in 1..65535"),
        ("udpout:127.0.0.1:0", "port '0' must be an integer in 1..65535"),
        ("udpin:0.0.0.0:", "port '' must be an integer in 1..65535"),
        ("udpout:127.0.0.1", "must be udpin:HOST:PORT, udpout:HOST:PORT"),
        ("bogus:127.0.0.1:14550", "must be udpin:HOST:PORT, udpout:HOST:PORT"),
        ("udpout:bad host:14550", "must be udpin:HOST:PORT"),
        ("x.bin", "must be udpin:HOST:PORT"),  # pymavlink opened an existing x.bin as a flight log
        ("{tmp}/flight.bin", "flight.bin is a regular file, not a serial device"),
        ("{tmp}/flight.bin,57600", "flight.bin is a regular file, not a serial device"),
        ("{tmp}", "is a folder, not a serial device"),
        ("{tmp}/fifo", "fifo is a FIFO (named pipe), not a serial device"),
        ("/dev/ttyUSB0,fast", "baud rate 'fast' of /dev/ttyUSB0 must be an integer in 50..10000000"),
        ("/dev/ttyUSB0,0", "baud rate '0' of /dev/ttyUSB0 must be an integer"),
        ("udpout:127.0.0.1:14550\x00", "must not contain control characters (U+0000 at character 23)"),
    ],
)
def test_a_bad_connect_string_is_refused_before_anything_opens(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, connect: str, message: str
) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "x.bin").write_bytes(b"")  # an empty log: pymavlink's mmap of it crashed the run
    (tmp_path / "flight.bin").write_bytes(b"\xa3\x95" * 64)
    os.mkfifo(tmp_path / "fifo")
    connect = connect.format(tmp=tmp_path)
    assert main(["run", "--connect", connect, "--duration", "1"]) == 2
    line = _one_error_line(capsys)
    assert line.startswith("tiltlink: error: --connect: [mavlink].connect") and message in line, line
    assert not list(tmp_path.rglob("*.rrd"))
    # The same string in the config file: the error names the file.
    config = tmp_path / "tiltlink.toml"
    config.write_text(f"[mavlink]\nconnect = {MavlinkSettings(connect=connect).connect!r}\n".replace("'", '"'))
    if "\x00" not in connect:
        assert main(["run", "--config", str(config), "--duration", "1"]) == 2
        line = _one_error_line(capsys)
        assert line.startswith(f"tiltlink: error: {config}: [mavlink].connect") and message in line, line


@pytest.mark.parametrize(
    "connect",
    ["udpout:127.0.0.1:14550", "udpin:0.0.0.0:14550", "udp:0.0.0.0:1", "udpbcast:192.168.1.255:65535",
     "tcp:localhost:5760", "tcpin:0.0.0.0:5760", "udpout:gcs.example.org:14550", "/dev/ttyACM0",
     "/dev/serial/by-path/platform-usb-0:1.2:1.0-port0,921600"],
)  # fmt: skip
def test_good_connect_strings_are_accepted(connect: str) -> None:
    MavlinkSettings(connect=connect).validate("[mavlink]")


def test_nesting_is_bounded_and_every_string_key_refuses_control_characters() -> None:
    with pytest.raises(ConfigError, match="nest deeper than 8 levels"):
        config_from_dict({"filter": {"cutoff_hz": [[[[[[[[1.0]]]]]]]]}})
    for text in ("a\nb", "a\tb", "a\x1bb", "a\x7fb", "a\x85b"):
        with pytest.raises(ConfigError, match=r"^\[mount\].axes: must not contain control characters"):
            config_from_dict({"mount": {"axes": text}})
    with pytest.raises(ConfigError, match=r"^\[sensor\].csv.path: must be at most 4096 characters, not 5000$"):
        config_from_dict({"sensor": {"csv": {"path": "a" * 5000}}})
    config_from_dict({"sensor": {"csv": {"path": "données/überflug-航空.csv"}}})  # unicode paths are fine


# ----------------------------------------------------------------------------- defect 6


@pytest.mark.parametrize(
    ("toml", "message"),
    [  # the sim's rate (400 Hz) is in the config: refused before MAVLink opens
        (
            "[filter]\ncutoff_hz = 300\n",
            "[filter].cutoff_hz = 300.0: must be below the Nyquist frequency of the 400 Hz",
        ),
        ("[output]\nrate_hz = 1000\n", "[output].rate_hz = 1000.0: must be <= the sensor rate (400 Hz)"),
        (
            "[filter]\nnotch = true\ntrack_min_hz = 250\ntrack_max_hz = 300\n",
            "[filter].track_min_hz = 250.0: must be below the Nyquist",
        ),
        (  # an I2C chip's output data rate is in the config too (no /dev/i2c-N is needed to refuse it)
            '[sensor]\ndriver = "adxl345"\n[sensor.adxl345]\nrate_hz = 100.0\n[output]\nrate_hz = 200\n',
            "[output].rate_hz = 200.0: must be <= the sensor rate (100 Hz)",
        ),
        (  # a CSV's rate is known once it is open: refused before the first send
            '[sensor]\ndriver = "csv"\n[sensor.csv]\npath = "in.csv"\n[filter]\ncutoff_hz = 300\n',
            "[filter].cutoff_hz = 300.0: must be below the Nyquist frequency of the 400 Hz",
        ),
    ],
    ids=["cutoff", "output-rate", "tracker", "adxl345-odr", "csv-measured"],
)
@pytest.mark.parametrize("duration", ["0.001", "2"])
def test_a_config_that_does_not_fit_the_sensor_rate_sends_nothing_and_exits_2_naming_the_file(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    listener: socket.socket,
    toml: str,
    message: str,
    duration: str,
) -> None:
    monkeypatch.chdir(tmp_path)
    _csv(tmp_path / "in.csv")
    config = tmp_path / "tiltlink.toml"
    config.write_text(toml, encoding="utf-8")
    connect = f"udpout:127.0.0.1:{listener.getsockname()[1]}"
    assert main(["run", "--config", str(config), "--connect", connect, "--duration", duration]) == 2
    line = _one_error_line(capsys)
    assert line == f"tiltlink: error: {config}: {message}" or line.startswith(f"tiltlink: error: {config}: {message}")
    assert _received(listener) == 0  # no HEARTBEAT (or anything) went out before the refusal
    assert not list(tmp_path.rglob("*.rrd"))


# ----------------------------------------------------------------------------- defect 7


@pytest.mark.parametrize("kind", ["fifo", "folder", "device"])
def test_a_key_file_that_is_not_a_regular_file_is_refused_without_opening_it(tmp_path: Path, kind: str) -> None:
    key = tmp_path / "signing.key"
    if kind == "fifo":
        os.mkfifo(key, 0o600)  # opening it for reading blocked until a writer came: forever, SIGTERM ignored
    elif kind == "folder":
        key.mkdir(mode=0o700)
    else:
        key = Path("/dev/null")
    config = tmp_path / "tiltlink.toml"
    config.write_text(f'[rerun]\nsink = "off"\n[mavlink]\nsigning_key_file = "{key}"\n', encoding="utf-8")
    done = subprocess.run(
        [TILTLINK, "run", "--config", str(config), "--duration", "1", "--connect", "udpout:127.0.0.1:9"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2, done.stderr
    what = {"fifo": "a FIFO (named pipe)", "folder": "a folder", "device": "a character device"}[kind]
    assert done.stderr.strip().splitlines() == [
        f"tiltlink: error: {config}: [mavlink].signing_key_file = '{key}': {what}, not a regular file"
    ]


def test_a_fifo_as_the_csv_sensors_path_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The csv sensor opens its file at start: a FIFO would hold the start until a writer came. (replay's
    INPUT may be a pipe: a recording streamed through it, test_cli_stumbles.py::test_ctrl_c_in_replay_...)"""
    fifo = tmp_path / "in.csv"
    os.mkfifo(fifo)
    config = tmp_path / "tiltlink.toml"
    config.write_text(f'[sensor]\ndriver = "csv"\n[sensor.csv]\npath = "{fifo}"\n[rerun]\nsink = "off"\n')
    assert main(["run", "--config", str(config), "--duration", "1", "--connect", "udpout:127.0.0.1:9"]) == 2
    line = _one_error_line(capsys)
    assert line == f"tiltlink: error: {config}: [sensor].csv.path = '{fifo}': a FIFO (named pipe), not a regular file"


def test_the_documented_config_still_loads() -> None:
    load_config(Path(__file__).resolve().parents[1] / "config" / "tiltlink.toml")
