"""What tiltlink writes to Rerun, and where: timelines, entity paths, styles, the blueprint.

Timelines, on every time-indexed column:
  ``t``          duration, (t_mono_ns - epoch_ns), exact in nanoseconds
  ``t_mono_ns``  sequence, the int64 host monotonic clock of the sample, so that a replay can
                 recover the samples and their times exactly

Entity paths (fixed: the replay-from-rrd reader relies on them):
  sensor/raw (x, y, z in the driver unit, float64), sensor/temp_c, sensor/gyro (x, y, z rad/s, chip
  axes, when the driver has a gyro), accel/tilt, accel/filtered
  sensor/info (static: sample_rate_hz, range_low, range_high; see describe_sensor)
  health/norm, health/rejected/<reason> (value |m|), health/rejected_count/<reason> (ticks so far),
  health/motion_deg (the motion gate's statistic, docs/design.md §3), angles/paper/{pitch,roll}_deg,
  angles/mav/{roll,pitch}_deg, angles/autopilot/{roll,pitch}_deg (the autopilot's ATTITUDE at the
  ticks, interpolated; issue 20), crosscheck/difference_deg (the angle between the two gravity
  directions on compared ticks), autopilot/attitude_rad (roll, pitch: the autopilot's ATTITUDEs
  as the cross-check took them, at their host arrival times, so that a replay redoes it),
  rates/{roll,pitch}_deg_s, world/sensor (Transform3D), world/sensor/gravity (Arrows3D), events (TextLog)

All of it is sent as columns (``tiltlink.rerun.columns``), one arrow chunk per entity per batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from tiltlink.core.vibration import VibrationReport

TIMELINE_T = "t"
TIMELINE_MONO = "t_mono_ns"

# Event levels accepted by RerunLogger.event(), and the rerun TextLog level each becomes.
EVENT_LEVELS = {"info": rr.TextLogLevel.INFO, "warning": rr.TextLogLevel.WARN, "error": rr.TextLogLevel.ERROR}

RGB = [[230, 60, 60], [60, 180, 75], [60, 110, 230]]


@dataclass(frozen=True)
class Event:
    """A text event queued for the worker."""

    t_mono_ns: int
    level: str
    text: str


@dataclass(frozen=True)
class Vibration:
    """A vibration report (issue 8) queued for the worker, at the time of the block's last sample."""

    t_mono_ns: int
    epoch_ns: int
    level_m_s2: np.ndarray  # (3,)
    lines_hz: np.ndarray  # (K,) NaN: no line in that slot
    clip_count: np.ndarray  # (3,)
    cutoff_hz: float
    delay_ms: float

    @classmethod
    def of_report(cls, t_mono_ns: int, epoch_ns: int, report: VibrationReport) -> Vibration:
        """A copy of ``report``, taken at the block's last sample (the report object is reused)."""
        return cls(
            int(t_mono_ns),
            int(epoch_ns),
            np.asarray(report.level_m_s2, np.float64).copy(),
            np.asarray(report.freq_hz, np.float64).copy(),
            np.asarray(report.clip_count, np.float64).copy(),
            float(report.cutoff_hz),
            1e3 * float(report.delay_s),
        )


@dataclass(frozen=True)
class CrossCheckRows:
    """The cross-check's judged ticks (issue 20) queued for the worker: the autopilot's angles and the difference."""

    t_mono_ns: np.ndarray  # (K,) int64 tick times
    epoch_ns: int
    autopilot_roll_deg: np.ndarray  # (K,) NaN where the autopilot was stale
    autopilot_pitch_deg: np.ndarray
    difference_deg: np.ndarray  # (K,) NaN where not compared
    heard_t_mono_ns: np.ndarray  # (M,) int64: the ATTITUDEs taken since the last rows, host arrival times
    heard_roll_rad: np.ndarray  # (M,) as received
    heard_pitch_rad: np.ndarray

    @classmethod
    def of_arrays(
        cls,
        t_mono_ns: np.ndarray,
        epoch_ns: int,
        autopilot_roll_deg: np.ndarray,
        autopilot_pitch_deg: np.ndarray,
        difference_deg: np.ndarray,
        heard_t_mono_ns: np.ndarray,
        heard_roll_rad: np.ndarray,
        heard_pitch_rad: np.ndarray,
    ) -> CrossCheckRows:
        """Copies of the caller's arrays (which it may reuse), as the worker's dtypes."""
        return cls(
            np.asarray(t_mono_ns, np.int64).copy(),
            int(epoch_ns),
            np.asarray(autopilot_roll_deg, np.float64).copy(),
            np.asarray(autopilot_pitch_deg, np.float64).copy(),
            np.asarray(difference_deg, np.float64).copy(),
            np.asarray(heard_t_mono_ns, np.int64).copy(),
            np.asarray(heard_roll_rad, np.float64).copy(),
            np.asarray(heard_pitch_rad, np.float64).copy(),
        )


def default_blueprint() -> rrb.Blueprint:
    """The layout stored in every recording, so that ``rerun FILE.rrd`` opens something useful."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Tabs(
                    rrb.TimeSeriesView(origin="sensor/raw", name="raw (driver unit)"),
                    rrb.TimeSeriesView(origin="sensor/temp_c", name="temperature, °C"),
                ),
                rrb.Tabs(
                    rrb.TimeSeriesView(origin="accel/filtered", name="filtered, tilt frame, g"),
                    rrb.TimeSeriesView(origin="accel/tilt", name="before the low-pass, g"),
                ),
                rrb.TimeSeriesView(origin="angles", name="angles: paper (α3, β3), MAVLink, autopilot, deg"),
                rrb.TimeSeriesView(origin="crosscheck", name="tilt difference to the autopilot, deg"),
                rrb.Tabs(
                    rrb.TimeSeriesView(
                        origin="health", contents=["health/norm", "health/rejected/**"], name="|m| and rejected ticks"
                    ),
                    rrb.TimeSeriesView(origin="health/rejected_count", name="rejected ticks by reason"),
                    rrb.TimeSeriesView(origin="health/motion_deg", name="motion gate: direction wander, deg"),
                ),
                rrb.TimeSeriesView(origin="rates", name="rates, deg/s"),
            ),
            rrb.Vertical(
                rrb.Spatial3DView(origin="world", name="orientation (FRD, zero yaw)"),
                rrb.TextLogView(origin="events", name="events"),
                row_shares=[2, 1],
            ),
            column_shares=[3, 2],
        ),
    )


def log_static(rec: rr.RecordingStream) -> None:
    """The static entities every recording (and every segment) starts with: series styles, the 3D scene."""
    xyz = rr.SeriesLines(names=["x", "y", "z"], colors=RGB)
    for path in ("sensor/raw", "accel/tilt", "accel/filtered"):
        rec.log(path, xyz, static=True)
    styles = {
        "health/norm": "|m|",
        "health/motion_deg": "direction wander (RMS), deg",
        "angles/paper/pitch_deg": "paper pitch (α3)",
        "angles/paper/roll_deg": "paper roll (β3)",
        "angles/mav/pitch_deg": "MAVLink pitch",
        "angles/mav/roll_deg": "MAVLink roll",
        "angles/autopilot/roll_deg": "autopilot roll",
        "angles/autopilot/pitch_deg": "autopilot pitch",
        "crosscheck/difference_deg": "tilt difference to the autopilot",
        "rates/roll_deg_s": "roll rate",
        "rates/pitch_deg_s": "pitch rate",
    }
    for path, name in styles.items():
        rec.log(path, rr.SeriesLines(names=name), static=True)
    attitude_names = ["autopilot roll, rad", "autopilot pitch, rad"]
    rec.log("autopilot/attitude_rad", rr.SeriesLines(names=attitude_names), static=True)
    # 3D: world is the level frame, NED-like (x north/forward at zero yaw, z down); world/sensor
    # is the body (FRD), rotated by the tick quaternion.
    rec.log("world", rr.ViewCoordinates.FRD, static=True)
    rec.log(
        "world/level",
        rr.Arrows3D(vectors=np.eye(3) * 1.2, colors=[[120, 120, 120]] * 3, labels=["N", "E", "D"]),
        static=True,
    )
    rec.log(
        "world/sensor/board",
        rr.Boxes3D(half_sizes=[[0.5, 0.35, 0.04]], colors=[[40, 120, 60]], fill_mode="solid"),
        static=True,
    )
    rec.log(
        "world/sensor/axes",
        rr.Arrows3D(vectors=np.eye(3) * 0.8, colors=RGB, labels=["F", "R", "D"]),
        static=True,
    )
    rec.log("world/sensor/gravity", rr.Arrows3D.from_fields(colors=[[240, 200, 0]], labels=["g"]), static=True)


def time_indexes(t_mono_ns: np.ndarray, epoch_ns: np.ndarray) -> list[rr.TimeColumn]:
    """The two timelines of every time-indexed column: ``t`` (since the epoch) and ``t_mono_ns``."""
    t_ns = (t_mono_ns - epoch_ns).astype("timedelta64[ns]")
    return [rr.TimeColumn(TIMELINE_T, duration=t_ns), rr.TimeColumn(TIMELINE_MONO, sequence=t_mono_ns)]


__all__ = [
    "EVENT_LEVELS",
    "RGB",
    "TIMELINE_MONO",
    "TIMELINE_T",
    "CrossCheckRows",
    "Event",
    "Vibration",
    "default_blueprint",
    "log_static",
    "time_indexes",
]
