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


def test_no_file_means_defaults():
    assert load_config(None) == Config()


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"filter": {"cutof_hz": 3}}, "unknown key '[filter].cutof_hz'; did you mean 'cutoff_hz'?"),
        ({"fliter": {}}, "unknown section [fliter]; did you mean [filter]?"),
        ({"filter": {"cutoff_hz": "five"}}, "[filter].cutoff_hz = 'five': must be a number"),
        ({"filter": {"order": 2.5}}, "[filter].order = 2.5: must be an integer"),
        ({"filter": {"cutoff_hz": -1.0}}, "[filter].cutoff_hz = -1.0: must be >= 0.1 Hz"),
        ({"filter": {"order": 0}}, "[filter].order = 0: must be in 1..8"),
        ({"calibration": {"gain": [0.3, 0.0, 0.3]}}, "[calibration].gain = [0.3, 0.0, 0.3]: every gain must be finite"),
        ({"calibration": {"gain": [0.3, 0.3]}}, "[calibration].gain = [0.3, 0.3]: must be a list of 3 numbers"),
        ({"calibration": {"delta_u": 0}}, "[calibration].delta_u = 0.0: must be in (0, 1)"),
        ({"mount": {"axes": "FFU"}}, "[mount].axes = 'FFU': two axes point along the same line"),
        ({"mount": {"axes": "FRU"}}, "[mount].axes = 'FRU': left-handed"),
        ({"mount": {"axes": "XYZ"}}, "[mount].axes = 'XYZ': must be three letters"),
        ({"output": {"rate_hz": 0}}, "[output].rate_hz = 0.0: must be >= 0.1 Hz"),
        ({"sensor": {"driver": "i2c"}}, "[sensor].driver = 'i2c': must be one of sim, csv"),
        ({"sensor": {"sim": {"rate_hz": -400}}}, "[sensor].sim.rate_hz = -400.0: must be in (0, 100000] Hz"),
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
    with pytest.raises(ConfigError, match=r"bad.toml: \[filter\].cutoff_hz = -3.0: must be >= 0.1 Hz"):
        load_config(path)
    path.write_text("[filter\n")
    with pytest.raises(ConfigError, match=r"bad.toml: not valid TOML"):
        load_config(path)
    with pytest.raises(ConfigError, match=r"missing.toml: no such config file"):
        load_config(tmp_path / "missing.toml")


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
