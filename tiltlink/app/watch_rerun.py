"""`tiltlink watch --rerun`: what a tiltlink component sends, and its autopilot's ATTITUDE, as a live recording."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from tiltlink.app.watch_model import ComponentState
from tiltlink.config import RerunSettings


class RerunStream:
    """--rerun: what the first tiltlink component sends, as ticks on tiltlink's own entity paths (live),
    with the autopilot's ATTITUDE (angles/autopilot/) and TILT_DIFF (crosscheck/difference_deg).

    Both on tiltlink's clock (its time_boot_ms): the autopilot's ATTITUDE is placed by its arrival,
    less tiltlink's boot time on the host clock (the smallest arrival - time_boot_ms of its ATTITUDE
    seen, so one link delay early at most).
    """

    def __init__(self, settings: RerunSettings | None = None) -> None:
        from tiltlink.rerun.logger import RerunLogger

        self._logger = RerunLogger(settings or RerunSettings(sink="live"), recording_name="tiltlink-watch")
        self._logger.open()
        self._key: tuple[int, int] | None = None
        self._autopilot_key: tuple[int, int] | None = None
        self._boot_ns: int | None = None  # tiltlink's time_boot 0 on the host clock

    def __call__(self, state: ComponentState, name: str, fields: dict[str, Any], arrival_s: float) -> None:
        key = (state.system_id, state.component_id)
        if state.is_autopilot and not state.is_tiltlink:
            if name == "ATTITUDE":
                self._autopilot_attitude(key, fields, arrival_s)
            return
        if name == "NAMED_VALUE_FLOAT" and key == self._key and str(fields.get("name", "")).startswith("TILT_DIFF"):
            nan = np.full(1, np.nan)
            t_ns = np.array([int(fields["time_boot_ms"]) * 1_000_000], dtype=np.int64)
            self._logger.log_crosscheck(t_ns, 0, nan, nan, np.array([float(fields["value"])]))
            return
        if name != "ATTITUDE":
            return
        if self._key is None:
            self._key = key
        if key != self._key:
            return
        boot_ns = round(arrival_s * 1e9) - int(fields["time_boot_ms"]) * 1_000_000
        self._boot_ns = boot_ns if self._boot_ns is None else min(self._boot_ns, boot_ns)
        from tiltlink.core import tilt
        from tiltlink.samples import BlockResult, SampleBlock, TickBatch

        roll, pitch = np.array([float(fields["roll"])]), np.array([float(fields["pitch"])])
        m = tilt.gravity_from_roll_pitch(roll, pitch)
        pitch_deg, roll_deg = tilt.seed_angles_deg(m)
        for axis, field_name in (("TILT_PITCH", "pitch"), ("TILT_ROLL", "roll")):
            if axis in state.full_range_deg:  # the paper's angles as sent (ATTITUDE cannot carry |pitch| > 90)
                (pitch_deg if field_name == "pitch" else roll_deg)[0] = state.full_range_deg[axis]
        t_ns = np.array([int(fields["time_boot_ms"]) * 1_000_000], dtype=np.int64)
        rates = np.array([[float(fields["rollspeed"]), float(fields["pitchspeed"]), 0.0]])
        ticks = TickBatch(
            t_mono_ns=t_ns,
            m_tilt=m,
            pitch_deg=pitch_deg,
            roll_deg=roll_deg,
            mav_roll_rad=roll,
            mav_pitch_rad=pitch,
            quaternion=tilt.zero_yaw_quaternion(roll, pitch),
            rate_frd_rad_s=rates,
            norm=np.ones(1),
            valid=np.ones(1, dtype=bool),
            reason=np.array([""], dtype=object),
        )
        empty = SampleBlock(np.zeros(0, np.int64), np.zeros((0, 3)))
        self._logger.log(BlockResult(empty, np.zeros((0, 3)), np.zeros((0, 3)), ticks), epoch_ns=0)

    def _autopilot_attitude(self, key: tuple[int, int], fields: dict[str, Any], arrival_s: float) -> None:
        """The autopilot's ATTITUDE at its arrival on tiltlink's clock (once tiltlink's ATTITUDE gave the offset)."""
        if self._key is None or self._boot_ns is None:
            return
        if self._autopilot_key is None or (self._autopilot_key[0] != self._key[0] and key[0] == self._key[0]):
            self._autopilot_key = key  # its own system's autopilot preferred
        if key != self._autopilot_key:
            return
        t_ns = np.array([round(arrival_s * 1e9) - self._boot_ns], dtype=np.int64)
        roll, pitch = (np.array([math.degrees(float(fields[f]))]) for f in ("roll", "pitch"))
        self._logger.log_crosscheck(t_ns, 0, roll, pitch, np.full(1, np.nan))

    def close(self) -> None:
        self._logger.close()


__all__ = ["RerunStream"]
