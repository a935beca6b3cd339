"""MAVLink parameters (the parameter microservice) for the settings that make sense at run time.

Every parameter is MAV_PARAM_TYPE_REAL32, so no integer-encoding question arises (orders and
switches are whole numbers carried as floats). Names have the ``TILT_`` prefix and fit the
16-byte ``param_id``. Each maps to one config key; a set is checked against the parameter's range
and then against the whole config (``Config.validate`` and ``check_sample_rate``); a refused set
leaves everything unchanged (the caller answers with the unchanged value, as the protocol wants).

No pymavlink here: ``mavlink_out`` encodes and decodes, this module holds the table and the rules.
Persistence writes accepted values back to the config file with tomlkit, keeping its comments.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tiltlink.config import Config, replace, updated_toml, write_text_atomically
from tiltlink.errors import ConfigError, OutputError

logger = logging.getLogger(__name__)

PARAM_ID_MAX_BYTES = 16  # PARAM_VALUE.param_id is char[16]


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: its MAVLink name, the config key it sets, and its allowed range (inclusive)."""

    name: str
    section: str
    key: str
    minimum: float
    maximum: float
    kind: type  # float, int or bool: how the float is turned into the config value
    doc: str

    @property
    def config_key(self) -> str:
        return f"[{self.section}].{self.key}"


PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("TILT_LPF_HZ", "filter", "cutoff_hz", 0.1, 100.0, float, "low-pass cutoff, Hz (< Nyquist)"),
    ParamSpec("TILT_LPF_ORDER", "filter", "order", 1, 8, int, "low-pass Butterworth order"),
    ParamSpec("TILT_DELTA_U", "calibration", "delta_u", 0.001, 0.5, float, "eq. 13 tolerance on |m|"),
    ParamSpec("TILT_RATE_HZ", "output", "rate_hz", 1.0, 1000.0, float, "output (tick) rate, Hz (<= sensor rate)"),
    ParamSpec("TILT_SEND_ATT", "mavlink", "send_attitude", 0, 1, bool, "send ATTITUDE (1) or not (0)"),
    ParamSpec("TILT_SEND_QUAT", "mavlink", "send_quaternion", 0, 1, bool, "send ATTITUDE_QUATERNION"),
    ParamSpec("TILT_SEND_NVF", "mavlink", "send_named_values", 0, 1, bool, "send NAMED_VALUE_FLOAT TILT_*"),
    ParamSpec("TILT_TRIM_ROLL", "mount", "trim_roll_deg", -45.0, 45.0, float, "mount level trim, roll, deg"),
    ParamSpec("TILT_TRIM_PITCH", "mount", "trim_pitch_deg", -45.0, 45.0, float, "mount level trim, pitch, deg"),
    ParamSpec("TILT_REJ_WARN", "mavlink", "reject_warn_percent", 1.0, 100.0, float, "rejection warning threshold, %"),
    ParamSpec("TILT_MOT_GATE", "validity", "motion_gate", 0, 1, bool, "motion gate on (1) or off (0)"),
    ParamSpec("TILT_MOT_WIN", "validity", "motion_window_s", 0.05, 10.0, float, "motion gate window, s"),
    ParamSpec("TILT_MOT_DEG", "validity", "motion_max_deg", 0.1, 90.0, float, "motion gate: max RMS wander, deg"),
)


def as_real32(value: float) -> float:
    """The float a REAL32 parameter carries, as the shortest decimal that round-trips (0.03, not 0.0299999...)."""
    return float(str(np.float32(value)))


def param_value(spec: ParamSpec, config: Config) -> float:
    """The parameter's value (a float) from config."""
    return float(getattr(getattr(config, spec.section), spec.key))


@dataclass(frozen=True)
class SetOutcome:
    index: int
    value: float  # the parameter's value after the set (the old one if refused)
    accepted: bool
    reason: str  # why it was refused; "" when accepted


class ParamTable:
    """The parameters over a current Config. ``set`` validates and, if accepted, replaces ``config``.

    ``on_change(config, spec)`` is called after every accepted set that changed a value, so the
    running process can apply it at once.
    """

    def __init__(
        self,
        config: Config,
        sample_rate_hz: float,
        on_change: Callable[[Config, ParamSpec], None] | None = None,
        specs: tuple[ParamSpec, ...] = PARAMS,
    ) -> None:
        for spec in specs:
            if len(spec.name.encode("ascii")) > PARAM_ID_MAX_BYTES:
                raise ValueError(f"parameter name {spec.name!r} is longer than {PARAM_ID_MAX_BYTES} bytes")
        self.config = config
        self.sample_rate_hz = float(sample_rate_hz)
        self.specs = specs
        self._on_change = on_change
        self._index = {spec.name: i for i, spec in enumerate(specs)}

    @property
    def count(self) -> int:
        return len(self.specs)

    def index_of(self, name: str) -> int | None:
        return self._index.get(name)

    def get(self, index: int) -> tuple[str, float]:
        """(name, REAL32 value) of the parameter at index (0 .. count - 1)."""
        spec = self.specs[index]
        return spec.name, as_real32(param_value(spec, self.config))

    def set(self, name: str, value: float) -> SetOutcome | None:
        """Sets a parameter by name; None for an unknown name. Refused sets change nothing."""
        index = self.index_of(name)
        if index is None:
            return None
        spec = self.specs[index]
        old = as_real32(param_value(spec, self.config))
        reason = self._check(spec, value)
        if reason:
            logger.warning("parameter %s = %r refused: %s", spec.name, value, reason)
            return SetOutcome(index, old, False, reason)
        new_value = self._coerce(spec, value)
        try:
            new_config = replace(self.config, **{spec.section: {spec.key: new_value}})
            new_config.check_sample_rate(self.sample_rate_hz)
        except ConfigError as exc:
            logger.warning("parameter %s = %r refused: %s", spec.name, value, exc)
            return SetOutcome(index, old, False, str(exc))
        changed = new_config != self.config
        self.config = new_config
        if changed:
            logger.info("parameter %s = %s (%s)", spec.name, new_value, spec.config_key)
            if self._on_change is not None:
                self._on_change(new_config, spec)
        return SetOutcome(index, as_real32(param_value(spec, new_config)), True, "")

    @staticmethod
    def _check(spec: ParamSpec, value: float) -> str:
        if not math.isfinite(value):
            return "not a finite number"
        if not spec.minimum <= value <= spec.maximum:
            return f"must be in [{spec.minimum:g}, {spec.maximum:g}]"
        if spec.kind in (int, bool) and value != round(value):
            return "must be a whole number"
        return ""

    @staticmethod
    def _coerce(spec: ParamSpec, value: float) -> float | int | bool:
        if spec.kind is bool:
            return bool(round(value))
        if spec.kind is int:
            return int(round(value))
        return as_real32(value)


def persist_settings(path: str | Path, changes: Mapping[tuple[str, str], float | int | bool]) -> None:
    """Writes (section, key) -> value into the TOML file at path, keeping its comments and layout.

    Missing sections and keys are added. The file is replaced atomically (written beside it, then
    renamed), so a crash never leaves half a config. Raises OutputError naming the file.
    """
    path = Path(path)
    try:
        text = updated_toml(path.read_text(encoding="utf-8") if path.exists() else "", changes)
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise OutputError(f"{path}: cannot update the config file: {exc}") from exc
    try:
        write_text_atomically(path, text)
    except OSError as exc:
        raise OutputError(f"{path}: cannot write the config file: {exc.strerror or exc}") from exc


def config_change(spec: ParamSpec, config: Config) -> dict[tuple[str, str], float | int | bool]:
    """The one (section, key) -> value a parameter set wrote into config, for persist_settings."""
    return {(spec.section, spec.key): getattr(getattr(config, spec.section), spec.key)}


__all__ = ["PARAMS", "ParamSpec", "ParamTable", "SetOutcome", "as_real32", "config_change", "persist_settings"]
