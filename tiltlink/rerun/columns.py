"""The logger's batches sent to a recording as columns (``send_columns``), one call per entity per batch."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import rerun as rr

from tiltlink.rerun.schema import EVENT_LEVELS, RGB, CrossCheckRows, Event, Vibration, time_indexes
from tiltlink.samples import BlockResult


class ArrowBatch:
    """An arrow array as a rerun ComponentBatchLike (what ``rr.ComponentColumn`` partitions)."""

    __slots__ = ("_array",)

    def __init__(self, array: pa.Array) -> None:
        self._array = array

    def as_arrow_array(self) -> pa.Array:
        return self._array


def scalar_column(values: np.ndarray | list[float]) -> rr.ComponentColumn:
    """``rr.Scalars.columns(scalars=values)`` for (N,) or (N, K) values, without its per-call checks.

    The same column (descriptor ``Scalars:scalars``, float64 values, N rows of K), built in ~10 us
    where the archetype's own path takes ~50 us, ~16 times per batch.
    """
    values = np.asarray(values, dtype=np.float64)
    rows = values.shape[0]
    width = values.size // rows if rows else 1
    offsets = np.arange(0, rows * width + 1, width, dtype=np.int32)
    array = pa.array(values.reshape(-1), type=pa.float64())
    return rr.ComponentColumn(rr.Scalars.descriptor_scalars(), ArrowBatch(array), offsets=offsets)


class EntityWriter:
    """Sends batches to a recording as columns, entity by entity; remembers what each segment has styled."""

    def __init__(self, orientation_hz: float) -> None:
        self.orientation_hz = orientation_hz
        self.epoch_ns: int | None = None  # the run's epoch (the last block's), for events
        self._orientation_bucket = -1
        self._styled: set[str] = set()  # entities whose static style is logged on their first data
        self._rejected_count: dict[str, int] = {}  # reason -> rejected ticks so far (the whole run)

    def new_segment(self) -> None:
        """Per-entity styles are static data of each segment: log them again in the next one."""
        self._styled.clear()

    def vibrations(self, rec: rr.RecordingStream, items: list[Vibration]) -> None:
        """vibration/level (VIBE x, y, z, m/s^2), vibration/lines_hz (tracked lines), vibration/clipped
        (samples at the rails per sensor axis, since start), vibration/cutoff_hz and vibration/delay_ms."""
        t_mono = np.array([v.t_mono_ns for v in items], dtype=np.int64)
        indexes = time_indexes(t_mono, np.array([v.epoch_ns for v in items], dtype=np.int64))
        levels = np.stack([v.level_m_s2 for v in items])
        rec.send_columns("vibration/level", indexes, [scalar_column(levels)])
        width = max(len(v.lines_hz) for v in items)
        if width:
            lines = np.full((len(items), width), np.nan)
            for i, v in enumerate(items):
                lines[i, : len(v.lines_hz)] = v.lines_hz
            rec.send_columns("vibration/lines_hz", indexes, [scalar_column(lines)])
        clipped = np.stack([v.clip_count for v in items])
        rec.send_columns("vibration/clipped", indexes, [scalar_column(clipped)])
        rec.send_columns("vibration/cutoff_hz", indexes, [scalar_column([v.cutoff_hz for v in items])])
        rec.send_columns("vibration/delay_ms", indexes, [scalar_column([v.delay_ms for v in items])])

    def crosscheck(self, rec: rr.RecordingStream, items: list[CrossCheckRows]) -> None:
        """angles/autopilot/{roll,pitch}_deg where the autopilot was fresh, crosscheck/difference_deg where compared,
        autopilot/attitude_rad the ATTITUDEs taken."""
        heard_t = np.concatenate([c.heard_t_mono_ns for c in items])
        if len(heard_t):
            heard_epoch = np.concatenate([np.full(len(c.heard_t_mono_ns), c.epoch_ns, np.int64) for c in items])
            heard = np.stack(
                [np.concatenate([c.heard_roll_rad for c in items]), np.concatenate([c.heard_pitch_rad for c in items])],
                axis=1,
            )
            rec.send_columns("autopilot/attitude_rad", time_indexes(heard_t, heard_epoch), [scalar_column(heard)])
        t_mono = np.concatenate([c.t_mono_ns for c in items])
        epoch = np.concatenate([np.full(len(c.t_mono_ns), c.epoch_ns, dtype=np.int64) for c in items])
        roll = np.concatenate([c.autopilot_roll_deg for c in items])
        pitch = np.concatenate([c.autopilot_pitch_deg for c in items])
        difference = np.concatenate([c.difference_deg for c in items])
        fresh, compared = np.isfinite(roll), np.isfinite(difference)
        if fresh.any():
            at = time_indexes(t_mono[fresh], epoch[fresh])
            rec.send_columns("angles/autopilot/roll_deg", at, [scalar_column(roll[fresh])])
            rec.send_columns("angles/autopilot/pitch_deg", at, [scalar_column(pitch[fresh])])
        if compared.any():
            at = time_indexes(t_mono[compared], epoch[compared])
            rec.send_columns("crosscheck/difference_deg", at, [scalar_column(difference[compared])])

    def samples(self, rec: rr.RecordingStream, pending: list[tuple[BlockResult, int]]) -> None:
        blocks = [result.block for result, _ in pending]
        t_mono = np.concatenate([b.t_mono_ns for b in blocks])
        if not len(t_mono):
            return
        epoch = np.concatenate([np.full(len(r.block), e, dtype=np.int64) for r, e in pending])
        indexes = time_indexes(t_mono, epoch)
        raw = np.concatenate([b.accel_raw for b in blocks]).astype(np.float64, copy=False)
        rec.send_columns("sensor/raw", indexes, [scalar_column(raw)])
        tilt = np.concatenate([np.asarray(r.accel_tilt_g, np.float64).reshape(-1, 3) for r, _ in pending])
        rec.send_columns("accel/tilt", indexes, [scalar_column(tilt)])
        filtered = np.concatenate([np.asarray(r.filtered_tilt_g, np.float64).reshape(-1, 3) for r, _ in pending])
        rec.send_columns("accel/filtered", indexes, [scalar_column(filtered)])
        with_temp = [(r.block, e) for r, e in pending if r.block.temp_c is not None and len(r.block)]
        if with_temp:
            t_temp = np.concatenate([b.t_mono_ns for b, _ in with_temp])
            e_temp = np.concatenate([np.full(len(b), e, dtype=np.int64) for b, e in with_temp])
            temp = np.concatenate([b.temp_c for b, _ in with_temp])
            if "sensor/temp_c" not in self._styled:  # no entity at all when the driver has no thermometer
                rec.log("sensor/temp_c", rr.SeriesLines(names="temperature"), static=True)
                self._styled.add("sensor/temp_c")
            rec.send_columns("sensor/temp_c", time_indexes(t_temp, e_temp), [scalar_column(temp)])
        with_gyro = [(r.block, e) for r, e in pending if r.block.gyro_rad_s is not None and len(r.block)]
        if with_gyro:
            t_gyro = np.concatenate([b.t_mono_ns for b, _ in with_gyro])
            e_gyro = np.concatenate([np.full(len(b), e, dtype=np.int64) for b, e in with_gyro])
            gyro = np.concatenate([b.gyro_rad_s for b, _ in with_gyro])
            if "sensor/gyro" not in self._styled:  # no entity at all when the driver has no gyro
                rec.log("sensor/gyro", rr.SeriesLines(names=["x", "y", "z"], colors=RGB), static=True)
                self._styled.add("sensor/gyro")
            rec.send_columns("sensor/gyro", time_indexes(t_gyro, e_gyro), [scalar_column(gyro)])

    def ticks(self, rec: rr.RecordingStream, pending: list[tuple[BlockResult, int]]) -> None:
        ticks = [r.ticks for r, _ in pending]
        t_mono = np.concatenate([np.asarray(k.t_mono_ns, np.int64).reshape(-1) for k in ticks])
        if not len(t_mono):
            return
        epoch = np.concatenate([np.full(len(r.ticks), e, dtype=np.int64) for r, e in pending])

        def cat(name: str, width: int = 0) -> np.ndarray:
            shape = (-1, width) if width else (-1,)
            return np.concatenate([np.asarray(getattr(k, name)).reshape(shape) for k in ticks])

        norm = cat("norm").astype(np.float64)
        valid = cat("valid").astype(bool)
        reason = cat("reason").astype(str)

        rec.send_columns("health/norm", time_indexes(t_mono, epoch), [scalar_column(norm)])
        motion = cat("motion_deg").astype(np.float64)
        known = np.isfinite(motion)
        if known.any():
            rec.send_columns(
                "health/motion_deg", time_indexes(t_mono[known], epoch[known]), [scalar_column(motion[known])]
            )
        if np.any(valid):
            at_valid = time_indexes(t_mono[valid], epoch[valid])  # one index for the six series of valid ticks
            rates = np.degrees(cat("rate_frd_rad_s", 3).astype(np.float64)[valid])
            for path, values in (
                ("angles/paper/pitch_deg", cat("pitch_deg").astype(np.float64)[valid]),
                ("angles/paper/roll_deg", cat("roll_deg").astype(np.float64)[valid]),
                ("angles/mav/roll_deg", np.degrees(cat("mav_roll_rad").astype(np.float64)[valid])),
                ("angles/mav/pitch_deg", np.degrees(cat("mav_pitch_rad").astype(np.float64)[valid])),
                ("rates/roll_deg_s", rates[:, 0]),
                ("rates/pitch_deg_s", rates[:, 1]),
            ):
                rec.send_columns(path, at_valid, [scalar_column(values)])
        for name in sorted(set(reason[~valid].tolist())):
            rows = (~valid) & (reason == name)
            label = name or "unknown"
            path = f"health/rejected/{label}"
            if path not in self._styled:  # points, named after the reason, so the legend says why
                rec.log(path, rr.SeriesPoints(names=label, markers="cross", marker_sizes=4.0), static=True)
                self._styled.add(path)
            rec.send_columns(path, time_indexes(t_mono[rows], epoch[rows]), [scalar_column(norm[rows])])
            before = self._rejected_count.get(label, 0)
            counts = before + np.arange(1, int(rows.sum()) + 1, dtype=np.float64)
            self._rejected_count[label] = int(counts[-1])
            count_path = f"health/rejected_count/{label}"
            if count_path not in self._styled:
                rec.log(count_path, rr.SeriesLines(names=label), static=True)
                self._styled.add(count_path)
            rec.send_columns(count_path, time_indexes(t_mono[rows], epoch[rows]), [scalar_column(counts)])
        self._orientation(rec, t_mono, epoch, valid, cat("quaternion", 4), cat("m_tilt", 3))

    def _orientation(
        self,
        rec: rr.RecordingStream,
        t_mono: np.ndarray,
        epoch: np.ndarray,
        valid: np.ndarray,
        quaternion_wxyz: np.ndarray,
        m_tilt: np.ndarray,
    ) -> None:
        """world/sensor and its gravity arrow, from valid ticks, at most one per 1/orientation_hz slot."""
        period_ns = int(1e9 / self.orientation_hz)
        rows = np.flatnonzero(valid)
        if not len(rows):
            return
        bucket = t_mono[rows] // period_ns
        if bucket[0] < self._orientation_bucket:  # the clock went back (a new source): start over
            self._orientation_bucket = -1
        first_in_bucket = np.r_[True, bucket[1:] != bucket[:-1]] & (bucket > self._orientation_bucket)
        rows = rows[first_in_bucket]
        if not len(rows):
            return
        self._orientation_bucket = int(bucket[first_in_bucket][-1])
        indexes = time_indexes(t_mono[rows], epoch[rows])
        q = np.asarray(quaternion_wxyz[rows], dtype=np.float64)
        xyzw = q[:, [1, 2, 3, 0]]  # ours is (w, x, y, z); rerun wants (x, y, z, w)
        rec.send_columns("world/sensor", indexes, rr.Transform3D.columns(quaternion=xyzw))
        # m_tilt is the specific force in FLU; gravity in the body FRD frame is -(mx, -my, -mz).
        m = np.asarray(m_tilt[rows], dtype=np.float64)
        gravity_frd = np.column_stack([-m[:, 0], m[:, 1], m[:, 2]])
        rec.send_columns("world/sensor/gravity", indexes, rr.Arrows3D.columns(vectors=gravity_frd))

    def events(self, rec: rr.RecordingStream, events: list[Event]) -> None:
        t_mono = np.array([e.t_mono_ns for e in events], dtype=np.int64)
        # Events carry no epoch; use the run's (the last block's), or the first event's before any block.
        epoch_ns = self.epoch_ns if self.epoch_ns is not None else int(t_mono.min())
        indexes = time_indexes(t_mono, np.full(len(events), epoch_ns, dtype=np.int64))
        levels = [str(EVENT_LEVELS[e.level]) for e in events]
        rec.send_columns("events", indexes, rr.TextLog.columns(text=[e.text for e in events], level=levels))


__all__ = ["ArrowBatch", "EntityWriter", "scalar_column"]
