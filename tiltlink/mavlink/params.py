"""MAVLink parameters (the parameter microservice) for the settings that make sense at run time.

Every parameter is MAV_PARAM_TYPE_REAL32, so no integer-encoding question arises (orders and
switches are whole numbers carried as floats). Names have the ``TILT_`` prefix and fit the
16-byte ``param_id``. Each maps to one config key; a set is checked against the parameter's range
and then against the whole config (``Config.validate`` and ``check_sample_rate``); a refused set
leaves everything unchanged (the caller answers with the unchanged value, as the protocol wants).

No pymavlink here: ``mavlink_out`` encodes and decodes, this module holds the table and the rules.
Persistence writes accepted values back to the config file with tomlkit, keeping its comments;
``Persister`` writes at most once per ``PERSIST_MIN_INTERVAL_S`` and the rest on ``flush()``.

A flood of sets must not rebuild the filters once per set (issue 16): between ``begin_batch()``
and ``end_batch()`` (one MAVLink poll) each set is checked and answered at once, but the running
process is told once, at the end, of the parameters whose value changed (the last value wins).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tiltlink.config import Config, replace, updated_toml, write_text_atomically
from tiltlink.errors import ConfigError, OutputError

logger = logging.getLogger(__name__)

PARAM_ID_MAX_BYTES = 16  # PARAM_VALUE.param_id is char[16]
_CHECKED_MAX = 16  # configs kept by ParamTable's check cache
PERSIST_MIN_INTERVAL_S = 2.0  # persisted parameter sets: at most one config file write per this interval
_LOG_INTERVAL_NS = 10_000_000_000  # accepted changes and failed writes: at most one log line per 10 s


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


class LogThrottle:
    """At most one log line per interval; the lines held back are counted into the next one."""

    def __init__(self, interval_ns: int = _LOG_INTERVAL_NS) -> None:
        self._interval_ns = interval_ns
        self._last_ns: int | None = None
        self.held = 0  # lines not logged since the last one

    def due(self) -> bool:
        """Whether a line may be logged now (if not, it is counted in ``held``)."""
        now = time.monotonic_ns()
        if self._last_ns is not None and now - self._last_ns < self._interval_ns:
            self.held += 1
            return False
        self._last_ns = now
        return True

    def suffix(self) -> str:
        """ " (N more since the last report)" for the line being logged, and resets the count."""
        held, self.held = self.held, 0
        return f" ({held} more since the last report)" if held else ""


class ParamTable:
    """The parameters over a current Config. ``set`` validates and, if accepted, replaces ``config``.

    ``on_change(config, specs)`` is called after an accepted set that changed a value (outside a
    batch), or once at ``end_batch()`` with every parameter whose value differs from the batch's
    start, so the running process can apply it at once.
    """

    def __init__(
        self,
        config: Config,
        sample_rate_hz: float,
        on_change: Callable[[Config, tuple[ParamSpec, ...]], None] | None = None,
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
        self._batch_start: Config | None = None  # the config at begin_batch(); None outside a batch
        # Sets already checked: (id of the config set on, name, value) -> the checked config. Configs
        # are interned (an equal one is replaced by the one kept), so a flood toggling between a few
        # values is checked once per value, not once per set (a whole-config check is ~0.35 ms).
        self._checked: dict[tuple[int, str, float | int | bool], Config] = {}
        self._interned: list[Config] = [config]
        self._change_log = LogThrottle()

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
        if reason:  # logged by the caller, which knows where the set came from (and rate-limits)
            return SetOutcome(index, old, False, reason)
        new_value = self._coerce(spec, value)
        if new_value == getattr(getattr(self.config, spec.section), spec.key):
            return SetOutcome(index, old, True, "")  # unchanged: nothing to check again or apply
        new_config = self._checked.get((id(self.config), spec.name, new_value))
        if new_config is None:
            try:
                new_config = replace(self.config, **{spec.section: {spec.key: new_value}})
                new_config.check_sample_rate(self.sample_rate_hz)
            except ConfigError as exc:
                return SetOutcome(index, old, False, str(exc))
            new_config = self._remember(spec.name, new_value, new_config)
        self.config = new_config
        if self._batch_start is None:
            self._changed((spec,))
        return SetOutcome(index, as_real32(param_value(spec, new_config)), True, "")

    def _remember(self, name: str, value: float | int | bool, config: Config) -> Config:
        """Remembers that setting name to value on ``config`` gives config (or the kept one equal to it, returned).

        Keys name kept configs only (by id), so no id in them can be reused by another object.
        """
        if len(self._interned) >= _CHECKED_MAX:  # bounded: start again from the current config
            self._interned, self._checked = [], {}
        for kept in (self.config, config):  # the base too (a reverted batch may have left an unkept one)
            if all(known is not kept for known in self._interned):
                equal = next((known for known in self._interned if known == kept), None)
                if kept is config and equal is not None:
                    config = equal
                else:
                    self._interned.append(kept)
        self._checked[(id(self.config), name, value)] = config
        return config

    def begin_batch(self) -> None:
        """From now until end_batch(), accepted sets change ``config`` but call on_change only at the end."""
        if self._batch_start is None:
            self._batch_start = self.config

    def end_batch(self) -> bool:
        """Calls on_change once for the parameters that differ from the batch's start; whether it did.

        If on_change raises, ``config`` goes back to what it was at the batch's start (what the
        running process still has) and the error propagates.
        """
        start, self._batch_start = self._batch_start, None
        if start is None or start is self.config:
            return False
        specs = tuple(s for s in self.specs if param_value(s, start) != param_value(s, self.config))
        if not specs:
            self.config = start  # toggled and back: the very same config the process runs with
            return False
        try:
            self._changed(specs)
        except BaseException:
            self.config = start
            raise
        return True

    def _changed(self, specs: tuple[ParamSpec, ...]) -> None:
        if self._change_log.due():
            changes = ", ".join(f"{s.name} = {param_value(s, self.config):g} ({s.config_key})" for s in specs)
            logger.info("parameter %s%s", changes, self._change_log.suffix())
        if self._on_change is not None:
            self._on_change(self.config, specs)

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


def config_change(specs: tuple[ParamSpec, ...], config: Config) -> dict[tuple[str, str], float | int | bool]:
    """The (section, key) -> value that parameter sets wrote into config, for persist_settings."""
    return {(s.section, s.key): getattr(getattr(config, s.section), s.key) for s in specs}


class Persister:
    """Writes parameter changes to the config file at most once per ``min_interval_s``; ``flush()`` writes the rest.

    A flood of sets would otherwise write the file once per set (issue 16). ``note`` keeps the
    newest value per key; ``write_due`` writes when the interval since the last write has passed
    (the first change is written at once); ``flush`` (at exit, SIGTERM included) writes what is
    left, so the file ends with the last accepted values. A failed write is logged (at most once
    per 10 s) and kept for the next attempt.
    """

    def __init__(self, path: str | Path, min_interval_s: float = PERSIST_MIN_INTERVAL_S) -> None:
        self.path = Path(path)
        self._min_interval_ns = round(min_interval_s * 1e9)
        self._pending: dict[tuple[str, str], float | int | bool] = {}
        self._last_write_ns: int | None = None
        self._error_log = LogThrottle()
        self.writes = 0  # successful writes of the file

    @property
    def pending(self) -> bool:
        return bool(self._pending)

    def note(self, changes: Mapping[tuple[str, str], float | int | bool]) -> None:
        self._pending.update(changes)

    def write_due(self) -> None:
        """Writes the pending changes if the last write was at least min_interval_s ago."""
        if not self._pending:
            return
        now = time.monotonic_ns()
        if self._last_write_ns is not None and now - self._last_write_ns < self._min_interval_ns:
            return
        self._write(now)

    def flush(self) -> None:
        """Writes whatever is pending now (the end of the run)."""
        if self._pending:
            self._write(time.monotonic_ns())

    def _write(self, now_ns: int) -> None:
        self._last_write_ns = now_ns  # a failing disk is retried once per interval, not once per call
        try:
            persist_settings(self.path, self._pending)
        except OutputError as exc:
            if self._error_log.due():
                logger.warning("%s%s", exc, self._error_log.suffix())
            return
        self._pending = {}
        self.writes += 1


__all__ = [
    "PARAMS",
    "LogThrottle",
    "ParamSpec",
    "ParamTable",
    "Persister",
    "SetOutcome",
    "as_real32",
    "config_change",
    "persist_settings",
]
