"""Config: defaults in code, the documented file equal to them, errors that name the key."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import pytest

from tiltlink.config import Config, ConfigError, config_from_dict, load_config, mount_matrix

if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]


def _all_keys(obj, prefix=""):
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            yield from _all_keys(value, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}"


def _toml_keys(table, prefix=""):
    for key, value in table.items():
        if isinstance(value, dict):
            yield from _toml_keys(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}"


def test_documented_file_lists_every_setting_with_its_default():
    path = ROOT / "config" / "tiltlink.toml"
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    assert sorted(_toml_keys(data)) == sorted(_all_keys(Config()))
    assert load_config(path) == Config()
    for line in path.read_text(encoding="utf-8").splitlines():
        if "=" in line and not line.startswith("#"):
            assert "#" in line, f"setting without a comment: {line}"


def test_documented_file_gives_every_numeric_setting_its_range():
    """Issue 16: every number has a physical range, written after its comment as [lo..hi]."""
    section = ""
    for line in (ROOT / "config" / "tiltlink.toml").read_text(encoding="utf-8").splitlines():
        if line.startswith("["):
            section = line.split("]")[0] + "]"
        elif "=" in line and not line.startswith("#"):
            key, value = (part.strip() for part in line.split("#")[0].split("=", 1))
            number = tomllib.loads(f"v = {value}")["v"]
            if not isinstance(number, (str, bool)):
                assert line.rstrip().endswith("]") and "  [" in line, f"{section} {key}: no [lo..hi] range"


def test_no_file_means_defaults():
    assert load_config(None) == Config()


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"filter": {"cutof_hz": 3}}, "unknown key '[filter].cutof_hz'; did you mean 'cutoff_hz'?"),
        ({"fliter": {}}, "unknown section [fliter]; did you mean [filter]?"),
        ({"filter": {"cutoff_hz": "five"}}, "[filter].cutoff_hz = 'five': must be a number"),
        ({"filter": {"order": 2.5}}, "[filter].order = 2.5: must be an integer"),
        ({"filter": {"cutoff_hz": -1.0}}, "[filter].cutoff_hz = -1.0: must be in [0.1, 50000] Hz"),
        ({"filter": {"order": 0}}, "[filter].order = 0: must be in 1..8"),
        ({"validity": {"motion_window_s": 0.0}}, "[validity].motion_window_s = 0.0: must be in [0.05, 10] s"),
        ({"validity": {"motion_max_deg": 0}}, "[validity].motion_max_deg = 0.0: must be in (0, 90] degrees"),
        ({"validity": {"motion_gate": 1}}, "[validity].motion_gate = 1: must be true or false"),
        ({"calibration": {"gain": [0.3, 0.0, 0.3]}}, "[calibration].gain = [0.3, 0.0, 0.3]: every gain must be finite"),
        ({"calibration": {"gain": [0.3, 0.3]}}, "[calibration].gain = [0.3, 0.3]: must be a list of 3 numbers"),
        ({"calibration": {"delta_u": 0}}, "[calibration].delta_u = 0.0: must be in (0, 1)"),
        (  # s(T) = 1 - 0.04 dT reaches 0 at 50 deg C: a divide by zero inside the chip's range
            {"calibration": {"gain_temp_coeffs": [[-0.04, 0, 0], [0, 0, 0], [0, 0, 0]]}},
            "[calibration].gain_temp_coeffs = [[-0.04, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]: the relative "
            "gain s(T) divides the reading and must stay >= 0.5 from -40 to 85 deg C; x: -1.4 at 85.0 deg C",
        ),
        (  # the lowest point of a quadratic inside the range, not at its ends
            {"calibration": {"gain_temp_coeffs": [[0, 0, 0], [0, 0, 0], [-0.04, 5e-4, 0]]}},
            "must stay >= 0.5 from -40 to 85 deg C; z: 0.2 at 65.0 deg C",
        ),
        ({"mount": {"axes": "FFU"}}, "[mount].axes = 'FFU': two axes point along the same line"),
        ({"mount": {"axes": "FRU"}}, "[mount].axes = 'FRU': left-handed"),
        ({"mount": {"axes": "XYZ"}}, "[mount].axes = 'XYZ': must be three letters"),
        ({"output": {"rate_hz": 0}}, "[output].rate_hz = 0.0: must be in [0.1, 100000] Hz"),
        ({"sensor": {"driver": "i2c"}}, "[sensor].driver = 'i2c': must be one of sim, csv"),
        ({"sensor": {"sim": {"rate_hz": -400}}}, "[sensor].sim.rate_hz = -400.0: must be in [1, 100000] Hz"),
        ({"sensor": {"sim": 3}}, "[sensor].sim must be a table"),
        ({"mavlink": {"component_id": 300}}, "[mavlink].component_id = 300: must be in 1..255"),
        ({"mavlink": {"send_attitude": "yes"}}, "[mavlink].send_attitude = 'yes': must be true or false"),
        ({"rerun": {"sink": "disk"}}, "[rerun].sink = 'disk': must be one of file, live, off"),
        ({"filter": 5}, "filter must be a table"),
    ],
)
def test_bad_settings_name_the_key(data, message):
    with pytest.raises(ConfigError) as exc:
        config_from_dict(data)
    assert message in str(exc.value)
    assert "\n" not in str(exc.value)


def test_errors_name_the_file(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[filter]\ncutoff_hz = -3\n")
    with pytest.raises(ConfigError, match=r"bad.toml: \[filter\].cutoff_hz = -3.0: must be in \[0.1, 50000\] Hz"):
        load_config(path)
    path.write_text("[filter\n")
    with pytest.raises(ConfigError, match=r"bad.toml: not valid TOML"):
        load_config(path)
    with pytest.raises(ConfigError, match=r"missing.toml: no such config file"):
        load_config(tmp_path / "missing.toml")


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b'{"filter": {"cutoff_hz": 3}}\n', "not valid TOML: Invalid statement (at line 1, column 1)"),  # JSON
        (b"filter:\n  cutoff_hz: 3\n", "not valid TOML: Expected '=' after a key"),  # YAML
        (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", "not UTF-8 text (invalid start byte at byte 0)"),  # binary
        (None, "cannot read: Is a directory"),
    ],
    ids=["json", "yaml", "binary", "directory"],
)
def test_a_config_file_that_is_not_toml_is_one_line_naming_it_and_exit_2(tmp_path, capsys, content, message):
    from tiltlink.app.cli import main

    path = tmp_path / "tiltlink.toml"
    if content is None:
        path.mkdir()
    else:
        path.write_bytes(content)
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    assert str(exc.value).startswith(f"{path}: {message}") and "\n" not in str(exc.value), str(exc.value)
    assert main(["run", "--config", str(path), "--duration", "1", "--connect", "udpout:127.0.0.1:9"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"tiltlink: error: {exc.value}"], err


def test_a_calibration_that_divides_by_zero_names_the_file_the_key_and_the_range_and_exits_2(tmp_path, capsys):
    from tiltlink.app.cli import main

    path = tmp_path / "cal.toml"
    cases = {
        "gain = [0.3, 0.0, 0.3]": "[calibration].gain = [0.3, 0.0, 0.3]: every gain must be finite and non-zero",
        "misalignment = [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]": "[calibration].misalignment = ",
        "misalignment = [[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]": "determinant > 0.5)",  # a mirror
        "gain_temp_coeffs = [[0.0, 0.0, 0.0], [-0.02, 0.0, 0.0], [0.0, 0.0, 0.0]]": "must stay >= 0.5 from -40 to 85",
    }
    for line, message in cases.items():
        path.write_text(f"[calibration]\n{line}\n", encoding="utf-8")
        assert main(["run", "--config", str(path), "--duration", "1", "--connect", "udpout:127.0.0.1:9"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"tiltlink: error: {path}: "), err
        assert message in err[0], err


def test_every_right_handed_mount_is_accepted_and_only_those():
    letters = "FBLRUD"
    accepted = []
    for a in letters:
        for b in letters:
            for c in letters:
                try:
                    mount_matrix(a + b + c)
                    accepted.append(a + b + c)
                except ConfigError:
                    pass
    assert len(accepted) == 24  # the rotation group of the cube
    assert "FLU" in accepted and "FRD" in accepted and "FRU" not in accepted


def test_the_config_package_pins_its_public_names():
    """``from tiltlink.config import ...`` is the config's one public path; its modules are an inside matter."""
    import tiltlink.config as config

    assert sorted(config.__all__) == sorted(
        [
            "DRIVERS",
            "Adxl345Settings",
            "CalibrationSettings",
            "Config",
            "ConfigError",
            "CrosscheckSettings",
            "CsvSettings",
            "FilterSettings",
            "GyroSettings",
            "IioSettings",
            "MavlinkSettings",
            "MountSettings",
            "Mpu6050Settings",
            "OutputSettings",
            "RatesSettings",
            "RerunSettings",
            "SensorSettings",
            "SerialSettings",
            "SimSettings",
            "ValiditySettings",
            "check_connect",
            "check_connect_target",
            "check_regular_file",
            "config_from_dict",
            "load_config",
            "mount_matrix",
            "replace",
            "updated_toml",
            "write_text_atomically",
        ]
    )
    for name in config.__all__:
        assert getattr(config, name) is not None, name
    assert config.ConfigError is ConfigError
