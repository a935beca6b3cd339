"""The command line: every bad input is one line, exit code 2, no traceback, nothing lost."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from tiltlink.drivers.sim import SimSensor

from tiltlink.app.cli import main
from tiltlink.config import SimSettings


def _config(tmp_path: Path, text: str) -> str:
    path = tmp_path / "tiltlink.toml"
    path.write_text(text, encoding="utf-8")
    return str(path)


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    return err[0]


@pytest.mark.parametrize(
    ("toml", "message"),
    [
        ("[filter]\ncutof_hz = 3\n", "unknown key '[filter].cutof_hz'; did you mean 'cutoff_hz'?"),
        ("[filter]\ncutoff_hz = 'low'\n", "[filter].cutoff_hz = 'low': must be a number"),
        ("[calibration]\ngain = [0.3, 0, 0.3]\n", "[calibration].gain = [0.3, 0.0, 0.3]: every gain must be finite"),
        ("[filter]\ncutoff_hz = -5\n", "[filter].cutoff_hz = -5.0: must be in [0.1, 50000] Hz"),
        (
            "[filter]\ncutoff_hz = 300\n",
            "[filter].cutoff_hz = 300.0: must be below the Nyquist frequency of the 400 Hz",
        ),
        ("[output]\nrate_hz = 1000\n", "[output].rate_hz = 1000.0: must be <= the sensor rate (400 Hz)"),
        ("[mount]\naxes = 'FFU'\n", "[mount].axes = 'FFU': two axes point along the same line"),
        ("this is = = not toml", "not valid TOML"),
    ],
)
@pytest.mark.parametrize("command", ["run", "replay"])
def test_bad_config_is_one_line_and_exit_2(tmp_path, capsys, monkeypatch, toml, message, command):
    monkeypatch.chdir(tmp_path)  # the default [rerun] dir, logs/, is relative to where tiltlink runs
    cfg = _config(tmp_path, toml)
    csv_path = tmp_path / "in.csv"
    csv_path.write_text("time_s,x,y,z\n" + "".join(f"{i / 400},1.5,1.5,1.8\n" for i in range(10)))
    out = tmp_path / "out.csv"
    if command == "run":
        argv = ["run", "--config", cfg, "--duration", "1", "--connect", "udpout:127.0.0.1:9"]
    else:
        argv = ["replay", str(csv_path), "--out", str(out), "--config", cfg]
    assert main(argv) == 2
    line = _one_error_line(capsys)
    assert line.startswith("tiltlink: error: ") and message in line
    assert str(Path(cfg).name) in line or "Nyquist" in line or "sensor rate" in line
    assert not out.exists()
    assert not list(tmp_path.rglob("*.rrd"))  # an error at start leaves no recording, even an empty one


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (None, "in.csv: no such file"),
        ("", "in.csv: empty file"),
        ("time_s,x,y\n0,1,1\n", "in.csv:1: header lacks column(s) z"),
        ("time_s,x,y,z\n0,1,1,1\n0.0025,1,1,1\n0.005,1,x1,1\n", "in.csv:4: y is not a number: 'x1'"),
        ("time_s,x,y,z\n0,1,1,1\n0.0025,1,1,1\n0.005,1,1\n", "in.csv:4: expected 4 fields, found 3"),
    ],
)
def test_bad_csv_is_one_line_and_exit_2(tmp_path, capsys, text, message):
    path = tmp_path / "in.csv"
    if text is not None:
        path.write_text(text)
    out = tmp_path / "out.csv"
    out.write_text("an earlier result\n")
    assert main(["replay", str(path), "--out", str(out)]) == 2
    assert message in _one_error_line(capsys)
    assert out.read_text() == "an earlier result\n"  # a failed replay loses nothing
    assert not list(tmp_path.glob("*.partial"))


def test_usage_errors_exit_2(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["run", "--duration", "-3"])
    assert exc.value.code == 2
    assert "must be > 0 seconds" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["replay", "in.csv"])
    assert exc.value.code == 2


def test_replay_writes_the_output_csv(tmp_path, capsys):
    sim = SimSensor(SimSettings(), realtime=False, clock_ns=lambda: 0)
    sim.open()
    block = sim.read(4.0)
    path = tmp_path / "in.csv"
    np.savetxt(
        path,
        np.column_stack([block.t_mono_ns / 1e9, block.accel_raw]),
        delimiter=",",
        header="time_s,x,y,z",
        comments="",
        fmt="%.17g",
    )
    out = tmp_path / "out.csv"
    assert main(["replay", str(path), "--out", str(out)]) == 0
    lines = out.read_text().splitlines()
    header = lines[0].split(",")
    assert header[:8] == ["time_s", "pitch_deg", "roll_deg", "mav_roll_deg", "mav_pitch_deg", "norm", "valid", "reason"]
    assert len(lines) == 1 + 200
    rows = [dict(zip(header, line.split(","))) for line in lines[1:]]
    assert float(rows[0]["time_s"]) == 0.0 and float(rows[1]["time_s"]) == 0.02
    # The first tick comes before the filter's first sample (the start-up median of 5 samples): "starting".
    # The start carries up to ~2 g of vibration: eq. 13 rejects the next ticks until the filter has
    # averaged that out, then "starting" until the motion gate's 1 s window is full, then all are valid.
    assert rows[0]["reason"] == "starting" and rows[0]["valid"] == "0"
    assert {r["reason"] for r in rows[1:3]} == {"norm_high"}
    assert {r["reason"] for r in rows[3:51]} <= {"norm_high", "starting"}
    level = rows[51:100]  # the first hold is level
    assert all(r["valid"] == "1" and r["reason"] == "" for r in level)
    assert all(abs(float(r["pitch_deg"])) < 1 and abs(float(r["norm"]) - 1) < 0.03 for r in level)


def test_a_user_mistake_in_a_real_process_has_no_traceback(tmp_path):
    cfg = _config(tmp_path, "[mount]\naxes = 'FRU'\n")
    done = subprocess.run(
        [str(Path(sys.executable).with_name("tiltlink")), "run", "--config", cfg],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [
        f"tiltlink: error: {cfg}: [mount].axes = 'FRU': left-handed; must be three letters from F/B, L/R, U/D "
        "naming a right-handed frame, e.g. 'FLU' or 'FRD'"
    ]
