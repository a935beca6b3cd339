"""The outputs of `tiltlink run` beside ATTITUDE: events announced, the vibration report, the autopilot cross-check."""

from __future__ import annotations

import logging
import time

import numpy as np

from tiltlink.app.health import Event
from tiltlink.config import Config
from tiltlink.core.crosscheck import CrossCheck
from tiltlink.core.pipeline import Pipeline
from tiltlink.core.tilt import mav_roll_pitch_rad
from tiltlink.mavlink.output import MavlinkOutput
from tiltlink.rerun.logger import RerunLogger
from tiltlink.samples import SampleBlock, TickBatch

log = logging.getLogger("tiltlink.app.run")  # the name `tiltlink run` logs under, whichever of its modules logs


def announce(mav: MavlinkOutput, rerun: RerunLogger, now_ns: int, event: Event, log_text: str | None = None) -> None:
    """Logs, sends (STATUSTEXT) and records an event; ``log_text``: a fuller text for the log (it has room for a
    path or a device's description; STATUSTEXT has 50 characters)."""
    level = {"critical": logging.CRITICAL, "error": logging.ERROR, "warning": logging.WARNING}.get(
        event.severity, logging.INFO
    )
    log.log(level, "%s", event.text if log_text is None else log_text)
    mav.send_statustext(event.severity, event.text)
    rerun.event(
        now_ns, "warning" if level == logging.WARNING else ("error" if level > logging.WARNING else "info"), event.text
    )


class VibrationOut:
    """The vibration report (issue 8): Rerun ``vibration/`` entities every 0.1 s of sample time while
    logging, MAVLink VIBRATION at [mavlink] vibration_hz (0: off), both from Pipeline.vibration_report()."""

    RERUN_PERIOD_NS = 100_000_000

    def __init__(self, config: Config) -> None:
        self._rerun = config.rerun.sink != "off"
        hz = config.mavlink.vibration_hz
        self._mav_period_ns = round(1e9 / hz) if hz > 0 else 0
        self._next_rerun_ns: int | None = None
        self._next_mav_ns: int | None = None

    @property
    def wanted(self) -> bool:
        return self._rerun or self._mav_period_ns > 0

    def after_block(self, block: SampleBlock, pipeline: Pipeline, mav: MavlinkOutput, rerun: RerunLogger) -> None:
        if not self.wanted or not len(block) or pipeline.epoch_ns is None:
            return
        t = int(block.t_mono_ns[-1])
        rerun_due = self._rerun and (self._next_rerun_ns is None or t >= self._next_rerun_ns)
        mav_due = self._mav_period_ns > 0 and (self._next_mav_ns is None or t >= self._next_mav_ns)
        if not (rerun_due or mav_due):
            return
        report = pipeline.vibration_report()
        if rerun_due:
            rerun.log_vibration(t, pipeline.epoch_ns, report)
            self._next_rerun_ns = t + self.RERUN_PERIOD_NS
        if mav_due:
            mav.send_vibration(report, t, pipeline.epoch_ns)
            self._next_mav_ns = t + self._mav_period_ns


class CrossCheckOut:
    """Issue 20: tiltlink's ticks against the autopilot's ATTITUDE (tiltlink/core/crosscheck.py).

    The autopilot's ATTITUDEs heard by the last poll (host arrival time) go in before a block's
    ticks; warnings and recoveries become STATUSTEXT, reports NAMED_VALUE_FLOAT TILT_DIFF, and the
    judged ticks the Rerun entities angles/autopilot/ and crosscheck/. Ticks held back (a stuck
    sensor) count as invalid. ``[crosscheck] enabled = false``: nothing.
    """

    def __init__(self, config: Config) -> None:
        self._check = CrossCheck(config.crosscheck) if config.crosscheck.enabled else None
        self._rerun = config.rerun.sink != "off"  # off: the Rerun rows are not made (log_crosscheck drops them)

    def after_block(self, ticks: TickBatch, hold: bool, epoch_ns: int, mav: MavlinkOutput, rerun: RerunLogger) -> None:
        check = self._check
        if check is None:
            return
        heard = mav.take_autopilot_attitudes()
        taken = None
        if heard:
            taken = tuple(np.array(column) for column in zip(*heard))  # host ns, roll rad, pitch rad
            check.attitude(*taken)
        valid = np.zeros(len(ticks), dtype=bool) if hold else ticks.valid
        out = check.process(ticks.t_mono_ns, ticks.m_tilt, valid)
        for event in out.events:
            announce(mav, rerun, time.monotonic_ns(), Event(event.severity, event.text))
        for t_ns, difference_deg in out.reports:
            mav.send_tilt_diff(t_ns, epoch_ns, difference_deg)
        # The ATTITUDEs go to Rerun too (a replay of the .rrd redoes the check); before any, ticks have nothing to log
        if self._rerun and (taken is not None or (len(out) and check.heard)):
            with np.errstate(invalid="ignore"):
                roll, pitch = mav_roll_pitch_rad(out.autopilot_tilt)
            rerun.log_crosscheck(out.t_ns, epoch_ns, np.degrees(roll), np.degrees(pitch), out.difference_deg, taken)


__all__ = [
    "CrossCheckOut",
    "VibrationOut",
    "announce",
]
