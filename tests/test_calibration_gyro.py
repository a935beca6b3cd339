"""`tiltlink calibrate gyro`: the bias at rest from the sim with a gyro (a known bias, recovered
within its noise), refused when the sensor moved or has no gyro, and the CLI end to end on a CSV
and live on the sim, --write setting [gyro] initial_bias_rad_s with a comment."""

from __future__ import annotations

import argparse
import io
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import tomlkit
from calibration_data import hold, make_sim
from tiltlink.drivers.csv_file import CsvSensor
from tiltlink.drivers.sim import SimSensor

import tiltlink.calibration as cal
from tiltlink.app.calibrate import add_arguments, command
from tiltlink.app.cli import main
from tiltlink.calibration import CalibrationError
from tiltlink.config import CsvSettings, SimSettings, load_config
from tiltlink.errors import InputError

BIAS_DEG_S = (0.7, -1.1, 0.35)
NOISE_DEG_S = 0.005  # per sqrt(Hz): sigma = 0.005 * sqrt(200) = 0.071 deg/s at 400 Hz

CONFIG_TEXT = """\
# bench unit
[sensor.sim]
realtime = false  # as fast as read
gyro = true  # an MPU-6050-like gyro
gyro_bias_deg_s = [0.7, -1.1, 0.35]  # this chip's zero-rate offset
gyro_bias_walk_deg_s = 0.0
vibration_rms_g = 0.0  # motors off
ext_accel = false

[gyro]
use = "auto"  # fuse the gyro
"""


def _settings(**changes) -> SimSettings:
    base = SimSettings(
        gyro=True,
        gyro_bias_deg_s=BIAS_DEG_S,
        gyro_bias_walk_deg_s=0.0,
        gyro_noise_density_deg_s=NOISE_DEG_S,
        vibration_rms_g=0.0,
        ext_accel=False,
    )
    return replace(base, **changes)


def _fit(block):
    m = cal.CalibrationModel.from_settings(load_config(None).calibration).normalise(block.accel_raw)
    return cal.fit_gyro_bias(block.gyro_rad_s, m, block.t_mono_ns / 1e9)


def _write_csv(path: Path, block) -> None:
    lines = ["time_s,x,y,z,gx,gy,gz"]
    t0 = block.t_mono_ns[0]
    for t, u, w in zip(block.t_mono_ns, block.accel_raw, block.gyro_rad_s):
        lines.append(",".join([f"{(t - t0) / 1e9:.6f}", *(repr(float(v)) for v in (*u, *w))]))
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


@pytest.mark.parametrize(("roll_deg", "pitch_deg"), [(0, 0), (35, -20), (180, 0)])
def test_a_known_bias_is_recovered_within_its_noise(roll_deg, pitch_deg):
    sim = make_sim(_settings())
    block = hold(sim, roll_deg, pitch_deg, 5.0)
    result = _fit(block)
    assert result.refusals == ()
    assert result.samples == len(block) and result.duration_s == pytest.approx(5.0, abs=0.01)
    sigma = np.radians(NOISE_DEG_S) * np.sqrt(sim.sample_rate_hz / 2)
    np.testing.assert_allclose(result.gyro_std_rad_s, sigma, rtol=0.1)  # the noise at rest
    # The uncertainty is that of a mean of N samples of white noise (batch means: within its own spread)
    np.testing.assert_allclose(result.uncertainty_rad_s, sigma / np.sqrt(len(block)), rtol=0.6)
    error = result.bias_rad_s - np.radians(BIAS_DEG_S)
    assert np.all(np.abs(error) < 4 * sigma / np.sqrt(len(block))), np.degrees(error)


def test_a_sensor_that_moved_is_refused():
    sim = make_sim(_settings())
    hold(sim, 0, 0, 0.5)
    sim.move_to(30, 10, rate_deg_s=10.0)  # a slow tilt during the window: accel and rate both change
    result = _fit(sim.read(3.0))
    assert any("the sensor moved: the specific force" in r for r in result.refusals), result.refusals


def test_a_rate_spread_alone_is_refused():
    sim = make_sim(_settings(gyro_noise_density_deg_s=0.2))  # 2.8 deg/s rms: a running motor shakes it
    result = _fit(hold(sim, 0, 0, 1.0))
    assert any("the sensor moved: the rate about x spreads" in r for r in result.refusals), result.refusals


def test_a_steady_turn_about_gravity_is_refused_as_not_a_bias():
    sim = make_sim(_settings())
    hold(sim, 0, 0, 0.2)
    sim.move_to(0, 0, 170, rate_deg_s=30.0)  # yaw: the accelerometer sees nothing
    result = _fit(sim.read(3.0))
    assert any("a turn, not a bias" in r for r in result.refusals), result.refusals
    assert not any("specific force" in r for r in result.refusals)


def test_too_few_and_nonfinite_samples_are_refused():
    w = np.zeros((50, 3))
    result = cal.fit_gyro_bias(w, np.tile([0, 0, 1.0], (50, 1)), np.arange(50) / 100)
    assert result.refusals == ("50 samples: at least 100 needed",)
    w = np.zeros((200, 3))
    w[3, 1] = np.nan
    result = cal.fit_gyro_bias(w, np.tile([0, 0, 1.0], (200, 1)), np.arange(200) / 100)
    assert result.refusals == ("1 of 200 samples are not finite (a gyro or accelerometer fault)",)


# ----------------------------------------------------------------------------- the CLI


@pytest.fixture
def config_file(tmp_path: Path) -> Path:
    path = tmp_path / "tiltlink.toml"
    path.write_text(CONFIG_TEXT, encoding="utf-8")
    return path


def test_cli_on_a_csv_writes_the_bias_with_a_comment(tmp_path, config_file, capsys):
    data = tmp_path / "still.csv"
    _write_csv(data, hold(make_sim(_settings()), 10, 5, 4.0))
    assert main(["calibrate", "gyro", str(data)]) == 0
    out, _ = capsys.readouterr()
    assert "calibration: gyro" in out and "verdict: accepted" in out and "not written" in out
    assert "bias_y = -0.019" in out  # -1.1 deg/s
    before = config_file.read_text()
    assert main(["calibrate", "gyro", str(data), "--config", str(config_file), "--write"]) == 0
    after = config_file.read_text()
    assert "# bench unit" in after and 'use = "auto"  # fuse the gyro' in after
    (backup,) = tmp_path.glob("tiltlink.toml.*.bak")
    assert backup.read_text() == before
    bias = load_config(config_file).gyro.initial_bias_rad_s
    np.testing.assert_allclose(bias, np.radians(BIAS_DEG_S), atol=np.radians(0.01))
    item = tomlkit.parse(after)["gyro"]["initial_bias_rad_s"]
    comment = item.trivia.comment
    assert "measured by `tiltlink calibrate gyro` on " in comment and f"from {data}" in comment
    assert "still samples over 4.0 s, u = " in comment


def test_cli_adds_a_gyro_section_when_the_config_has_none(tmp_path, capsys):
    config = tmp_path / "plain.toml"
    config.write_text("[output]\nrate_hz = 25.0\n", encoding="utf-8")
    data = tmp_path / "still.csv"
    _write_csv(data, hold(make_sim(_settings()), 0, 0, 1.0))
    assert main(["calibrate", "gyro", str(data), "--config", str(config), "--write"]) == 0
    np.testing.assert_allclose(load_config(config).gyro.initial_bias_rad_s, np.radians(BIAS_DEG_S), atol=1e-3)


def _refused(capsys, argv, config_file: Path, message: str) -> None:
    before = config_file.read_bytes()
    assert main(argv + ["--config", str(config_file), "--write"]) == 2
    out, err = capsys.readouterr()
    assert message in out + err, out + err
    assert err.startswith("tiltlink: error: ") and err.count("\n") == 1
    assert config_file.read_bytes() == before
    assert list(config_file.parent.glob("*.bak")) == []


def test_cli_refusals_leave_the_config_as_it_was(tmp_path, config_file, capsys):
    moving = tmp_path / "moving.csv"
    sim = make_sim(_settings())
    hold(sim, 0, 0, 0.2)
    sim.move_to(40, 0, rate_deg_s=20.0)
    _write_csv(moving, sim.read(2.0))
    _refused(capsys, ["calibrate", "gyro", str(moving)], config_file, "calibration refused: the sensor moved")
    no_gyro = tmp_path / "accel.csv"
    no_gyro.write_text("time_s,x,y,z\n0,1.5,1.5,1.8\n", encoding="utf-8")
    _refused(capsys, ["calibrate", "gyro", str(no_gyro)], config_file, "missing column(s) gx, gy, gz")


def _live_args(tmp_path: Path, config_file: Path, *extra: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    record = tmp_path / "rec.csv"
    return parser.parse_args(
        ["gyro", "--live", "--config", str(config_file), "--record", str(record), "--average-s", "3", *extra]
    )


def test_live_on_the_sim_records_fits_and_writes(tmp_path, config_file):
    args = _live_args(tmp_path, config_file, "--write")
    config = load_config(config_file)
    out = io.StringIO()
    assert command(args, stdin=io.StringIO("\n"), stdout=out, driver=SimSensor(config.sensor.sim, realtime=False)) == 0
    text = out.getvalue()
    assert "keep it still" in text and "verdict: accepted" in text and "wrote " in text
    header = (tmp_path / "rec.csv").read_text().splitlines()[0]
    assert header == "time_s,x,y,z,gx,gy,gz"
    np.testing.assert_allclose(
        load_config(config_file).gyro.initial_bias_rad_s, np.radians(BIAS_DEG_S), atol=np.radians(0.02)
    )


def test_live_without_a_gyro_is_refused(tmp_path, config_file):
    args = _live_args(tmp_path, config_file)
    settings = replace(load_config(config_file).sensor.sim, gyro=False)
    with pytest.raises(CalibrationError, match="gives no gyro samples"):
        command(args, stdin=io.StringIO("\n"), stdout=io.StringIO(), driver=SimSensor(settings, realtime=False))


def test_live_that_never_settles_is_refused_and_writes_nothing(tmp_path, config_file):
    args = _live_args(tmp_path, config_file, "--write")
    before = config_file.read_text()
    shaking = replace(load_config(config_file).sensor.sim, vibration_rms_g=0.3)  # motors running
    with pytest.raises(CalibrationError, match=r"not still within 30 s \(keep it still\); nothing written"):
        command(args, stdin=io.StringIO("\n"), stdout=io.StringIO(), driver=SimSensor(shaking, realtime=False))
    assert config_file.read_text() == before and not (tmp_path / "rec.csv").exists()


def test_live_on_a_driver_that_runs_dry_gives_up_after_the_timeout(tmp_path, config_file):
    """A live driver that stops giving samples (here a 1 s recording, still, played unpaced) while the
    average is taken: the wait is counted and ends after --timeout-s, naming the driver."""
    recording = tmp_path / "one_second.csv"
    _write_csv(recording, hold(make_sim(_settings()), 0, 0, 1.0))
    driver = CsvSensor(CsvSettings(path=str(recording)), realtime=False)
    args = _live_args(tmp_path, config_file, "--timeout-s", "5")
    with pytest.raises(InputError, match=r"no samples from csv .*one_second.csv .* in 5 s"):
        command(args, stdin=io.StringIO("\n"), stdout=io.StringIO(), driver=driver)
