"""TOML -> frozen dataclasses. Every setting has its default here; validation names the key.

The layout of the file is the layout of the dataclasses: a section per dataclass field of
``Config``, a sub-table per nested dataclass (``[sensor.sim]``). Unknown keys, wrong types and
out-of-range values raise ``ConfigError`` with the file, the key and what is allowed.
"""

from tiltlink.config.checks import check_connect, check_connect_target, check_regular_file
from tiltlink.config.loading import config_from_dict, load_config
from tiltlink.config.outputs import CrosscheckSettings, MavlinkSettings, RerunSettings
from tiltlink.config.pipeline import (
    CalibrationSettings,
    FilterSettings,
    GyroSettings,
    MountSettings,
    OutputSettings,
    RatesSettings,
    ValiditySettings,
    mount_matrix,
)
from tiltlink.config.sensor import (
    DRIVERS,
    Adxl345Settings,
    CsvSettings,
    IioSettings,
    Mpu6050Settings,
    SensorSettings,
    SerialSettings,
    SimSettings,
)
from tiltlink.config.settings import Config, replace
from tiltlink.config.writing import updated_toml, write_text_atomically
from tiltlink.errors import ConfigError

__all__ = [
    "DRIVERS",
    "ConfigError",
    "Adxl345Settings",
    "CalibrationSettings",
    "Config",
    "CrosscheckSettings",
    "CsvSettings",
    "IioSettings",
    "Mpu6050Settings",
    "SerialSettings",
    "FilterSettings",
    "GyroSettings",
    "MavlinkSettings",
    "MountSettings",
    "OutputSettings",
    "RatesSettings",
    "RerunSettings",
    "SensorSettings",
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
