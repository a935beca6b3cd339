"""The gyro through replay: an input CSV with gx,gy,gz (a BROAD slice), the same CSV without them, an .rrd.

With the gyro columns `tiltlink replay` fuses with no config change: every moving tick valid once
converged and a small error against BROAD's optical truth. Without them the output is accel-only,
exactly as before. `tiltlink run` logs the gyro to sensor/gyro and a replay of that .rrd uses it.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from gcs_peer import free_udp_port
from test_replay_rrd import read_entity
from tiltlink.drivers.csv_file import CsvSensor

from tiltlink.app.replay import replay
from tiltlink.bench import broad
from tiltlink.config import CsvSettings, config_from_dict
from tiltlink.errors import InputError

DATA = Path(__file__).parent / "data" / "broad"
SLICES = {
    "02": DATA / "02_undisturbed_slow_rotation_B_36-46s.hdf5",
    "16": DATA / "16_undisturbed_fast_translation_B_31-39s.hdf5",
}
TILTLINK = Path(sys.executable).with_name("tiltlink")
_CALIBRATION_MS2 = {"offset": [0.0] * 3, "gain": [broad.STANDARD_GRAVITY_MS2] * 3}  # BROAD's accelerometer in m/s^2


def _write_csv(path: Path, trial: broad.BroadTrial, gyro: np.ndarray | None) -> Path:
    """time_s,x,y,z[,gx,gy,gz]: the slice's samples, m/s^2 and rad/s, each number as repr (exact)."""
    header = "time_s,x,y,z" + (",gx,gy,gz" if gyro is not None else "")
    columns = [trial.accel_ms2] + ([gyro] if gyro is not None else [])
    values = np.column_stack(columns)
    lines = [header] + [
        f"{t / 1e9:.9f}," + ",".join(map(repr, row)) for t, row in zip(trial.t_ns.tolist(), values.tolist())
    ]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _slice(name: str) -> tuple[broad.BroadTrial, np.ndarray]:
    with h5py.File(SLICES[name], "r") as f:
        gyro = np.asarray(f["imu_gyr"][()], np.float64)
    return broad.read_broad(SLICES[name]), gyro


def _read_output(path: Path) -> dict[str, np.ndarray]:
    data = np.genfromtxt(path, delimiter=",", names=True, dtype=None, encoding="utf-8")
    return {name: data[name] for name in data.dtype.names}


def _up_from_attitude(rows: dict[str, np.ndarray]) -> np.ndarray:
    """docs/design.md §5 backwards: m_T = (sin θ, sin φ cos θ, cos φ cos θ)."""
    roll, pitch = np.radians(rows["mav_roll_deg"]), np.radians(rows["mav_pitch_deg"])
    return np.column_stack([np.sin(pitch), np.sin(roll) * np.cos(pitch), np.cos(roll) * np.cos(pitch)])


def _moving_score(trial: broad.BroadTrial, rows: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(moving, valid, error_deg) per tick, the truth at the tick's sample."""
    at = trial.sample_at(np.round(rows["time_s"] * 1e9))
    truth = trial.up_truth[at]
    moving = trial.moving[at] & np.isfinite(truth[:, 0])
    return moving, rows["valid"].astype(bool), broad.angle_deg(_up_from_attitude(rows), truth)


@pytest.mark.parametrize(
    ("name", "rmse_deg", "accel_only_valid"),
    [("02", 0.4359, (54, 296)), ("16", 0.4429, (19, 185))],
    ids=["02-slow-rotation", "16-fast-translation"],
)
def test_a_csv_with_gyro_columns_is_fused_without_a_config_change(
    tmp_path: Path, name: str, rmse_deg: float, accel_only_valid: tuple[int, int]
) -> None:
    trial, gyro = _slice(name)
    config = config_from_dict({"calibration": _CALIBRATION_MS2})  # [gyro] left at its defaults
    fused_out, plain_out = tmp_path / "fused.csv", tmp_path / "plain.csv"
    counters = replay(config, _write_csv(tmp_path / "in.csv", trial, gyro), fused_out)
    rows = _read_output(fused_out)
    moving, valid, error = _moving_score(trial, rows)
    first = int(np.argmax(valid))
    assert rows["time_s"][first] - rows["time_s"][0] == pytest.approx(1.5, abs=0.01)  # rest_min_s of rest
    assert set(rows["reason"][:first]) == {"not_converged"}
    after = np.arange(len(valid)) >= first
    assert moving[after].sum() == moving.sum() and valid[moving].all()  # every moving tick valid
    assert np.sqrt(np.mean(error[moving] ** 2)) == pytest.approx(rmse_deg, abs=1e-3)
    assert error[moving].max() < 1.2
    assert counters.valid == valid.sum() and counters.rejected == {"not_converged": first}

    # The same CSV without the gyro columns: accel-only, as before (tests/test_broad.py's figures).
    replay(config, _write_csv(tmp_path / "accel.csv", trial, None), plain_out)
    plain = _read_output(plain_out)
    moving, valid, error = _moving_score(trial, plain)
    assert (int(valid[moving].sum()), int(moving.sum())) == accel_only_valid
    assert not set(plain["reason"]) & {"not_converged", "gyro_saturated", "accel_untrusted"}


def test_without_gyro_columns_the_output_is_accel_only_byte_for_byte(tmp_path: Path) -> None:
    """No gyro columns == the gyro columns with [gyro] use = "off": the same output text."""
    trial, gyro = _slice("16")
    with_gyro, without = _write_csv(tmp_path / "g.csv", trial, gyro), _write_csv(tmp_path / "a.csv", trial, None)
    config = config_from_dict({"calibration": _CALIBRATION_MS2})
    off = config_from_dict({"calibration": _CALIBRATION_MS2, "gyro": {"use": "off"}})
    replay(config, without, tmp_path / "plain.csv")
    replay(off, with_gyro, tmp_path / "off.csv")
    replay(config, with_gyro, tmp_path / "fused.csv")
    plain = (tmp_path / "plain.csv").read_text(encoding="utf-8")
    assert plain == (tmp_path / "off.csv").read_text(encoding="utf-8")
    assert plain != (tmp_path / "fused.csv").read_text(encoding="utf-8")


def test_the_csv_driver_reads_gyro_columns_by_name(tmp_path: Path) -> None:
    path = tmp_path / "in.csv"
    path.write_text("gz,time_s,x,y,z,temp_c,gx,gy\n0.3,0.0,0,0,1,25,0.1,0.2\n0.6,0.01,0,0,1,26,0.4,0.5\n", "utf-8")
    with CsvSensor(CsvSettings(path=str(path)), realtime=False) as sensor:
        block = sensor.read(0.0)
        assert sensor.describe().endswith("with gyro")
    np.testing.assert_array_equal(block.gyro_rad_s, [[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]])
    np.testing.assert_array_equal(block.temp_c, [25.0, 26.0])
    np.testing.assert_array_equal(block.accel_raw, [[0, 0, 1], [0, 0, 1]])
    path.write_text("time_s,x,y,z\n0.0,0,0,1\n0.01,0,0,1\n", "utf-8")
    with CsvSensor(CsvSettings(path=str(path)), realtime=False) as sensor:
        assert sensor.read(0.0).gyro_rad_s is None


def test_a_csv_with_part_of_the_gyro_columns_is_one_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "in.csv"
    path.write_text("time_s,x,y,z,gx,gz\n0.0,0,0,1,0,0\n0.01,0,0,1,0,0\n", "utf-8")
    with pytest.raises(InputError) as caught:
        CsvSensor(CsvSettings(path=str(path)), realtime=False).open()
    assert str(caught.value) == f"{path}:1: header has gx,gz but lacks gy (a gyro is gx,gy,gz)"


def test_a_bad_gyro_field_names_its_line_and_column(tmp_path: Path) -> None:
    path = tmp_path / "in.csv"
    path.write_text("time_s,x,y,z,gx,gy,gz\n0.0,0,0,1,0,0,0\n0.01,0,0,1,0,0,0\n0.02,0,0,1,0,x,0\n", "utf-8")
    with pytest.raises(InputError) as caught:
        CsvSensor(CsvSettings(path=str(path)), realtime=False).open()
    assert str(caught.value) == f"{path}:4: gy is not a number: 'x'"


def test_run_logs_the_gyro_and_a_replay_of_the_rrd_uses_it(tmp_path: Path) -> None:
    """`tiltlink run` (csv driver, unpaced) writes sensor/gyro; replaying the .rrd gives the CSV replay's ticks."""
    trial, gyro = _slice("02")
    csv_in, rrd = _write_csv(tmp_path / "in.csv", trial, gyro), tmp_path / "run.rrd"
    config = tmp_path / "run.toml"
    config.write_text(
        f'[sensor]\ndriver = "csv"\n[sensor.csv]\npath = "{csv_in}"\nrealtime = false\n'
        f"[calibration]\noffset = [0.0, 0.0, 0.0]\ngain = [{broad.STANDARD_GRAVITY_MS2!r}, "
        f"{broad.STANDARD_GRAVITY_MS2!r}, {broad.STANDARD_GRAVITY_MS2!r}]\n"
        f'[rerun]\nsink = "file"\npath = "{rrd}"\n[mavlink]\nconnect = "udpout:127.0.0.1:{free_udp_port()}"\n',
        encoding="utf-8",
    )
    done = subprocess.run([str(TILTLINK), "run", "--config", str(config)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    _, mono, logged = read_entity(rrd, "sensor/gyro")
    np.testing.assert_array_equal(mono, trial.t_ns)
    np.testing.assert_array_equal(logged, gyro)
    from_csv, from_rrd = tmp_path / "csv.out", tmp_path / "rrd.out"
    for source, out in ((csv_in, from_csv), (rrd, from_rrd)):
        done = subprocess.run(
            [str(TILTLINK), "replay", str(source), "--out", str(out), "--config", str(config)],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert done.returncode == 0, done.stderr[-3000:]
    a, b = _read_output(from_csv), _read_output(from_rrd)
    for name in ("pitch_deg", "roll_deg", "mav_roll_deg", "mav_pitch_deg", "valid", "reason", "roll_rate_deg_s"):
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert {"not_converged", ""} == set(a["reason"])
