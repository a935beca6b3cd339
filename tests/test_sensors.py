"""`tiltlink sensors` on a device root laid out as /dev and /sys are, and I2C probing of chip models."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from chipmodels import Adxl345Model, I2cBusModel, Mpu6050Model, ReplayClock
from test_driver_iio import make_device

from tiltlink.app.sensors import discover, format_report
from tiltlink.config import config_from_dict

if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib


def _fake_root(tmp_path: Path) -> Path:
    dev = tmp_path / "dev"
    (dev / "serial" / "by-id").mkdir(parents=True)
    (dev / "ttyACM0").write_text("")
    os.symlink("../../ttyACM0", dev / "serial" / "by-id" / "usb-Arduino_LLC_Arduino_Leonardo-if00")
    (dev / "ttyUSB3").write_text("")
    (dev / "i2c-1").write_text("")
    (dev / "i2c-20").write_text("")
    types = {"in_accel_x": (0, "le:s16/16>>0"), "in_accel_y": (1, "le:s16/16>>0"), "in_accel_z": (2, "le:s16/16>>0")}
    make_device(tmp_path, 0, "adxl345", types, rate_hz=800.0)
    make_device(tmp_path, 1, "lis3dh", rate_hz=100.0)
    imu = make_device(tmp_path, 2, "bmi160", rate_hz=200.0)
    for axis in "xyz":
        (imu / f"in_anglvel_{axis}_raw").write_text("0\n")
    return tmp_path


def test_tiltlink_sensors_lists_what_the_root_holds(tmp_path):
    root = _fake_root(tmp_path)
    done = subprocess.run(
        [str(Path(sys.executable).with_name("tiltlink")), "sensors", "--root", str(root)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    out = done.stdout
    link = root / "dev" / "serial" / "by-id" / "usb-Arduino_LLC_Arduino_Leonardo-if00"
    assert f"  {link} -> {root / 'dev' / 'ttyACM0'}  serial port" in out
    assert f'port = "{link}"' in out  # the by-id name, which survives re-plugging
    assert f"  {root / 'dev' / 'ttyUSB3'}  serial port" in out
    assert "  iio:device0  adxl345, 800 Hz, buffered" in out
    assert "  iio:device1  lis3dh, 100 Hz, sysfs" in out
    assert "  iio:device2  bmi160, 200 Hz, sysfs, with gyro" in out
    assert 'device = "lis3dh"' in out and 'mode = "sysfs"' in out
    assert f"  {root / 'dev' / 'i2c-1'}  I2C bus (not probed)" in out
    assert out.index("i2c-1") < out.index("i2c-20")


def test_probing_names_the_chips_and_gives_their_config(tmp_path):
    (tmp_path / "dev").mkdir()
    (tmp_path / "dev" / "i2c-1").write_text("")
    clock = ReplayClock()
    bus = I2cBusModel(clock, Adxl345Model(clock), Mpu6050Model(clock, who_am_i=0x70, address=0x69))
    found = discover(tmp_path, bus_factory=lambda n: bus)
    i2c = [f for f in found if f.kind == "i2c"]
    assert [f.what for f in i2c] == [
        "0x53: ADXL345 (register 0x00 = 0xE5)",
        "0x69: MPU-6500 (register 0x75 = 0x70); no tiltlink driver for it "
        '(its kernel IIO driver may work: driver = "iio")',
    ]
    assert i2c[0].config == '[sensor]\ndriver = "adxl345"\n[sensor.adxl345]\nbus = 1\naddress = 0x53'
    assert config_from_dict(tomllib.loads(i2c[0].config)).sensor.adxl345.address == 0x53
    assert bus.closed
    text = format_report(found)
    assert "IIO accelerometers:\n  none" in text and "Serial ports:\n  none" in text


def test_the_hardware_page_configs_are_valid():
    section = (Path(__file__).resolve().parents[1] / "docs" / "hardware.md").read_text(encoding="utf-8")
    blocks = section.split("```toml\n")[1:]
    assert len(blocks) == 3
    drivers = []
    for block in blocks:
        config = config_from_dict(tomllib.loads(block.split("```", 1)[0]))
        drivers.append(config.sensor.driver)
    assert drivers == ["adxl345", "serial", "iio"]
    assert "dtoverlay=mpu6050,interrupt=4,addr=0x68" in section


def test_an_mpu6050_is_listed_with_its_gyro(tmp_path):
    (tmp_path / "dev").mkdir()
    (tmp_path / "dev" / "i2c-3").write_text("")
    clock = ReplayClock()
    bus = I2cBusModel(clock, Mpu6050Model(clock))
    found = [f for f in discover(tmp_path, bus_factory=lambda n: bus) if f.kind == "i2c"]
    assert [f.what for f in found] == ["0x68: MPU-6050 (register 0x75 = 0x68), with gyro"]
    assert config_from_dict(tomllib.loads(found[0].config)).sensor.mpu6050.gyro  # its gyro is read by default
