"""The whole configuration: one frozen dataclass per section, the checks that span sections, replace()."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from tiltlink.config.checks import check, check_text
from tiltlink.config.outputs import CrosscheckSettings, MavlinkSettings, RerunSettings
from tiltlink.config.pipeline import (
    CalibrationSettings,
    FilterSettings,
    GyroSettings,
    MountSettings,
    OutputSettings,
    RatesSettings,
    ValiditySettings,
)
from tiltlink.config.sensor import SensorSettings


@dataclass(frozen=True)
class Config:
    sensor: SensorSettings = field(default_factory=SensorSettings)
    calibration: CalibrationSettings = field(default_factory=CalibrationSettings)
    mount: MountSettings = field(default_factory=MountSettings)
    filter: FilterSettings = field(default_factory=FilterSettings)
    output: OutputSettings = field(default_factory=OutputSettings)
    rates: RatesSettings = field(default_factory=RatesSettings)
    gyro: GyroSettings = field(default_factory=GyroSettings)
    validity: ValiditySettings = field(default_factory=ValiditySettings)
    mavlink: MavlinkSettings = field(default_factory=MavlinkSettings)
    rerun: RerunSettings = field(default_factory=RerunSettings)
    crosscheck: CrosscheckSettings = field(default_factory=CrosscheckSettings)

    def validate(self) -> None:
        for f in dataclasses.fields(self):
            section = getattr(self, f.name)
            _check_strings(section, f"[{f.name}]")
            section.validate(f"[{f.name}]")

    def nominal_sample_rate_hz(self) -> float | None:
        """The sensor rate this config fixes before any sensor is opened, or None when it is measured at open.

        sim: its rate_hz; adxl345 / mpu6050: the output data rate set; serial / iio: a configured
        rate_hz (0 means measured or the device's own); csv: the file's, known only once read.
        """
        s = self.sensor
        rate = {
            "sim": s.sim.rate_hz,
            "adxl345": s.adxl345.rate_hz,
            "mpu6050": s.mpu6050.rate_hz,
            "serial": s.serial.rate_hz,
            "iio": s.iio.rate_hz,
        }.get(s.driver, 0.0)
        return rate if rate > 0 else None

    def check_sample_rate(self, sample_rate_hz: float) -> None:
        """Checks that need the sensor rate (known once the driver is open)."""
        nyquist = sample_rate_hz / 2
        check(
            self.filter.cutoff_hz < nyquist,
            "[filter].cutoff_hz",
            self.filter.cutoff_hz,
            f"must be below the Nyquist frequency of the {sample_rate_hz:g} Hz sensor ({nyquist:g} Hz)",
        )
        f = self.filter
        for name, value, used in (
            ("cutoff_ceiling_hz", f.cutoff_ceiling_hz, f.adaptive_cutoff),
            ("track_min_hz", f.track_min_hz, f.notch),
        ):
            check(
                not used or value < nyquist,
                f"[filter].{name}",
                value,
                f"must be below the Nyquist frequency of the {sample_rate_hz:g} Hz sensor ({nyquist:g} Hz)",
            )
        check(
            self.output.rate_hz <= sample_rate_hz,
            "[output].rate_hz",
            self.output.rate_hz,
            f"must be <= the sensor rate ({sample_rate_hz:g} Hz)",
        )


def _check_strings(settings: Any, key: str) -> None:
    """check_text on every string of a settings dataclass and its sub-tables."""
    for f in dataclasses.fields(settings):
        value = getattr(settings, f.name)
        if dataclasses.is_dataclass(value):
            _check_strings(value, f"{key}.{f.name}")
        elif isinstance(value, str):
            check_text(f"{key}.{f.name}", value)


def replace(config: Config, **sections: dict[str, Any]) -> Config:
    """A copy of config with some settings changed, e.g. replace(c, mavlink={"connect": "..."})."""
    changes: dict[str, Any] = {}
    for name, values in sections.items():
        current = getattr(config, name)
        changes[name] = dataclasses.replace(current, **values)
    new = dataclasses.replace(config, **changes)
    new.validate()
    return new


__all__ = [
    "Config",
    "replace",
]
