"""``calibrate align``: the sensor beside the autopilot at rest, tick by tick, to the level trim that agrees."""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from typing import Any

import numpy as np

import tiltlink.calibration as cal
from tiltlink.calibration import CalibrationError, FitLimits, FitResult
from tiltlink.config import Config, check_connect

log = logging.getLogger(__name__)

ALIGN_READ_S = 0.05  # live align: sensor read per loop (MAVLink polled between reads)


def live_align(config: Config, connect: str | None, seconds: float, limits: FitLimits, driver: Any = None) -> FitResult:
    """``calibrate align``: the sensor and the autopilot's ATTITUDE for ``seconds`` at rest, then ``fit_align``.

    The same pipeline and cross-check as ``tiltlink run`` (tiltlink/core/crosscheck.py): each
    compared tick pairs tiltlink's gravity direction with the autopilot's, interpolated at the tick.
    tiltlink sends its HEARTBEAT (so a router or an autopilot learns where it is) but no attitude.
    """
    from tiltlink.core.crosscheck import CrossCheck
    from tiltlink.core.pipeline import Pipeline
    from tiltlink.drivers import create_driver
    from tiltlink.mavlink.output import MavlinkOutput

    if connect:
        check_connect("--connect", connect)
    mavlink = replace(config.mavlink, connect=connect) if connect else config.mavlink
    sensor = driver if driver is not None else create_driver(config)
    check = CrossCheck(config.crosscheck)
    tick_t, tick_m, pairs_m, pairs_a = [], [], [], []
    with sensor, MavlinkOutput(mavlink) as mav:
        pipeline = Pipeline(config, sensor.sample_rate_hz)
        end_ns = time.monotonic_ns() + round(seconds * 1e9)
        next_heartbeat_ns = 0
        while time.monotonic_ns() < end_ns and not sensor.exhausted:
            if time.monotonic_ns() >= next_heartbeat_ns:
                mav.send_heartbeat(critical=False)
                next_heartbeat_ns = time.monotonic_ns() + 1_000_000_000
            mav.poll()
            heard = mav.take_autopilot_attitudes()
            if heard:
                check.attitude(*(np.array(column) for column in zip(*heard)))
            ticks = pipeline.process(sensor.read(ALIGN_READ_S)).ticks
            tick_t.append(ticks.t_mono_ns)
            tick_m.append(ticks.m_tilt)
            out = check.process_ticks(ticks)
            if out.compared.any():
                t_all, m_all = np.concatenate(tick_t), np.concatenate(tick_m)
                rows = np.searchsorted(t_all, out.t_ns[out.compared])
                pairs_m.append(m_all[rows])
                pairs_a.append(out.autopilot_tilt[out.compared])
                tick_t, tick_m = [t_all[rows[-1] :]], [m_all[rows[-1] :]]
    compared = sum(len(p) for p in pairs_m)
    log.info("align: %d ticks compared with the autopilot (%s)", compared, check.counters)
    if compared < 2:
        raise CalibrationError(
            f"calibrate align: {compared} tick(s) compared with the autopilot in {seconds:g} s "
            f"(no fresh ATTITUDE from an autopilot on {mavlink.connect}, or no valid tick); nothing written"
        )
    mount = config.mount
    return cal.fit_align(
        np.concatenate(pairs_m), np.concatenate(pairs_a), mount.trim_roll_deg, mount.trim_pitch_deg, limits=limits
    )


__all__ = [
    "ALIGN_READ_S",
    "live_align",
]
