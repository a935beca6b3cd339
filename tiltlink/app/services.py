"""The MAVLink services of `tiltlink run`: parameter sets applied to the running pipeline, and commands."""

from __future__ import annotations

import logging
from collections import deque
from pathlib import Path

import numpy as np

from tiltlink.app.health import Health
from tiltlink.config import Config
from tiltlink.core.pipeline import Pipeline
from tiltlink.errors import InputError
from tiltlink.mavlink import commands as cmd
from tiltlink.mavlink.commands import Commands
from tiltlink.mavlink.output import MavlinkOutput
from tiltlink.mavlink.params import ParamSpec, ParamTable, Persister, config_change

log = logging.getLogger("tiltlink.app.run")  # the name `tiltlink run` logs under, whichever of its modules logs


class Services:
    """MAVLink parameters and commands of a running tiltlink: accepted sets are applied at once.

    A parameter set reconfigures the pipeline (no restart, no jump), the MAVLink output (message
    switches) and the health thresholds, and is written to the config file when
    ``[mavlink] persist_params`` is on. MAV_CMD_PREFLIGHT_CALIBRATION (level) sets the trim
    parameters from the last second of filtered samples.
    """

    _LEVEL_WINDOW_S = 1.0

    def __init__(
        self,
        config: Config,
        config_path: str | Path | None,
        sample_rate_hz: float,
        pipeline: Pipeline,
        mav: MavlinkOutput,
        health: Health,
    ) -> None:
        self._config_path = Path(config_path) if config_path is not None else None
        self._pipeline, self._mav, self._health = pipeline, mav, health
        self._recent: deque[np.ndarray] = deque()
        self._recent_samples = 0
        self._window = max(1, round(self._LEVEL_WINDOW_S * sample_rate_hz))
        self._persister = Persister(self._config_path) if self._config_path is not None else None
        self.params = ParamTable(config, sample_rate_hz, on_change=self._apply)
        self.commands = Commands(mav.intervals, mav.request_message, self._level)
        mav.attach(self.params, self.commands, tick_period_us=pipeline.tick_period_ns // 1000)
        if config.mavlink.persist_params and self._config_path is None:
            log.warning("[mavlink] persist_params is on but no --config file was given: parameter sets are not saved")

    def reconnected(self, pipeline: Pipeline, health: Health) -> None:
        """The sensor came back: parameter sets now reconfigure the new pipeline and health."""
        self._pipeline, self._health = pipeline, health
        self._recent.clear()
        self._recent_samples = 0
        self._mav.set_tick_period_us(pipeline.tick_period_ns // 1000)

    def observe(self, filtered_tilt_g: np.ndarray) -> None:
        """Keeps the last second of filtered samples for the level calibration."""
        if len(filtered_tilt_g) == 0:
            return
        self._recent.append(filtered_tilt_g)
        self._recent_samples += len(filtered_tilt_g)
        while self._recent and self._recent_samples - len(self._recent[0]) >= self._window:
            self._recent_samples -= len(self._recent.popleft())

    def _apply(self, config: Config, specs: tuple[ParamSpec, ...]) -> None:
        self._pipeline.reconfigure(config)
        self._mav.update_settings(config.mavlink)
        self._mav.set_tick_period_us(self._pipeline.tick_period_ns // 1000)
        self._health.settings = config.mavlink
        if self._persister is not None and config.mavlink.persist_params:
            self._persister.note(config_change(specs, config))
            self._persister.write_due()

    def after_poll(self) -> None:
        """Writes persisted parameter sets held back by the rate limit, once it allows."""
        if self._persister is not None:
            self._persister.write_due()

    def close(self) -> None:
        """The end of the run (SIGTERM included): the last accepted parameter values reach the file."""
        if self._persister is not None:
            self._persister.flush()
            if self._persister.writes:
                log.info("parameter changes written to %s: %d writes", self._persister.path, self._persister.writes)

    def _level(self) -> int:
        """MAV_CMD_PREFLIGHT_CALIBRATION, board level: the trim that makes the vehicle read level now."""
        from tiltlink.calibration import level_trim_deg  # issue 3's level step (docs/design.md §1 trim)

        if self._recent_samples < self._window // 2:
            log.warning("level calibration: not enough samples yet")
            return cmd.MAV_RESULT_TEMPORARILY_REJECTED
        m = np.concatenate(list(self._recent))
        m = m[np.all(np.isfinite(m), axis=1)]
        delta_u = self.params.config.calibration.delta_u
        norm = np.linalg.norm(m, axis=1)
        if len(m) < self._window // 2 or not np.all(np.abs(norm - 1) < delta_u):
            log.warning("level calibration failed: the vehicle is not at rest (|m| outside 1 +/- delta_u)")
            return cmd.MAV_RESULT_FAILED
        mount = self.params.config.mount
        try:
            roll_deg, pitch_deg = level_trim_deg(m, mount.trim_roll_deg, mount.trim_pitch_deg)
        except InputError as exc:
            log.warning("%s", exc)
            return cmd.MAV_RESULT_FAILED
        roll = self.params.set("TILT_TRIM_ROLL", roll_deg)
        pitch = self.params.set("TILT_TRIM_PITCH", pitch_deg)
        if not (roll and roll.accepted and pitch and pitch.accepted):
            return cmd.MAV_RESULT_FAILED
        log.info("level calibration: trim roll %.3f deg, pitch %.3f deg", roll.value, pitch.value)
        for outcome in (roll, pitch):  # the protocol: a changed parameter is announced to every GCS
            self._mav.send_param(outcome.index)
        return cmd.MAV_RESULT_ACCEPTED


__all__ = [
    "Services",
]
