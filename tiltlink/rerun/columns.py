"""The logger's batches sent to a recording as columns, one arrow chunk per entity per batch.

Each chunk goes straight to rerun's native ``send_arrow_chunk``, the call ``rr.send_columns`` ends in:
the rows' two timelines are built once per batch as arrow arrays and shared by every entity logged at
those rows, and a scalar column is one arrow list array. This is rerun's private API (pyproject pins
rerun-sdk to 0.41.x); tests/test_rerun_columns.py checks that the chunks read back are the ones
``rr.send_columns`` writes.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun_bindings

from tiltlink.rerun.schema import EVENT_LEVELS, RGB, TIMELINE_MONO, TIMELINE_T, CrossCheckRows, Event, Vibration
from tiltlink.samples import BlockResult


class Rows:
    """The timelines of a set of rows as arrow arrays: ``t`` (duration since the epoch) and ``t_mono_ns`` (sequence).

    The same arrays ``schema.time_indexes`` gives (``rr.TimeColumn``), without their conversion on every call.
    """

    __slots__ = ("epoch_ns", "t_mono_ns", "timelines")

    def __init__(self, t_mono_ns: np.ndarray, epoch_ns: np.ndarray) -> None:
        self.t_mono_ns = np.asarray(t_mono_ns, dtype=np.int64)
        self.epoch_ns = np.asarray(epoch_ns, dtype=np.int64)
        self.timelines = {
            TIMELINE_T: pa.array(self.t_mono_ns - self.epoch_ns).view(pa.duration("ns")),
            TIMELINE_MONO: pa.array(self.t_mono_ns),
        }

    def __len__(self) -> int:
        return len(self.t_mono_ns)

    def where(self, mask: np.ndarray) -> Rows:
        """The rows where ``mask`` is true."""
        return Rows(self.t_mono_ns[mask], self.epoch_ns[mask])


def scalar_array(values: np.ndarray | list[float]) -> pa.ListArray:
    """The arrow array of ``rr.Scalars.columns(scalars=values)`` for (N,) or (N, K) values: N lists of K float64."""
    values = np.asarray(values, dtype=np.float64)
    rows = values.shape[0]
    width = values.size // rows if rows else 1
    offsets = np.arange(0, rows * width + 1, width, dtype=np.int32)
    return pa.ListArray.from_arrays(offsets, pa.array(values.reshape(-1), type=pa.float64()))


def vector_array(values: np.ndarray) -> pa.ListArray:
    """The arrow array of a float32 vector component for (N, K) values (``Transform3D:quaternion``, K = 4;
    ``Arrows3D:vectors``, K = 3), as the archetype's ``columns()`` builds it: N lists of one K-vector."""
    values = np.asarray(values, dtype=np.float32)
    rows, width = values.shape
    vector = pa.list_(pa.field("item", pa.float32(), nullable=False), width)
    vectors = pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1), type=pa.float32()), type=vector)
    return pa.ListArray.from_arrays(np.arange(rows + 1, dtype=np.int32), vectors)


def column_arrays(columns: Iterable[rr.ComponentColumn]) -> dict[rr.ComponentDescriptor, pa.Array]:
    """An archetype's columns (``rr.Transform3D.columns(...)``) as the descriptor -> arrow array map of a chunk."""
    return {c.component_descriptor(): c.as_arrow_array() for c in columns}


class EntityWriter:
    """Sends batches to a recording as arrow chunks, entity by entity; remembers what each segment has styled."""

    def __init__(self, orientation_hz: float) -> None:
        self.orientation_hz = orientation_hz
        self.epoch_ns: int | None = None  # the run's epoch (the last block's), for events
        self._orientation_bucket = -1
        self._styled: set[str] = set()  # entities whose static style is logged on their first data
        self._rejected_count: dict[str, int] = {}  # reason -> rejected ticks so far (the whole run)
        self._scalars = rr.Scalars.descriptor_scalars()
        self._quaternion = rr.Transform3D.descriptor_quaternion()
        self._vectors = rr.Arrows3D.descriptor_vectors()

    def new_segment(self) -> None:
        """Per-entity styles are static data of each segment: log them again in the next one."""
        self._styled.clear()

    def _send(self, rec: rr.RecordingStream, entity: str, rows: Rows, components: dict) -> None:
        """One chunk: ``components`` (descriptor -> arrow array, one entry per row) at ``rows``."""
        rerun_bindings.send_arrow_chunk(
            entity, timelines=rows.timelines, components=components, recording=rec.to_native()
        )

    def _scalars_at(self, rec: rr.RecordingStream, entity: str, rows: Rows, values: np.ndarray | list[float]) -> None:
        """``Scalars:scalars`` of ``entity`` at ``rows``: (N,) or (N, K) values."""
        self._send(rec, entity, rows, {self._scalars: scalar_array(values)})

    def _style_once(self, rec: rr.RecordingStream, entity: str, style: rr.AsComponents) -> None:
        if entity not in self._styled:
            rec.log(entity, style, static=True)
            self._styled.add(entity)

    def vibrations(self, rec: rr.RecordingStream, items: list[Vibration]) -> None:
        """vibration/level (VIBE x, y, z, m/s^2), vibration/lines_hz (tracked lines), vibration/clipped
        (samples at the rails per sensor axis, since start), vibration/cutoff_hz and vibration/delay_ms."""
        rows = Rows(np.array([v.t_mono_ns for v in items]), np.array([v.epoch_ns for v in items]))
        self._scalars_at(rec, "vibration/level", rows, np.stack([v.level_m_s2 for v in items]))
        width = max(len(v.lines_hz) for v in items)
        if width:
            lines = np.full((len(items), width), np.nan)
            for i, v in enumerate(items):
                lines[i, : len(v.lines_hz)] = v.lines_hz
            self._scalars_at(rec, "vibration/lines_hz", rows, lines)
        self._scalars_at(rec, "vibration/clipped", rows, np.stack([v.clip_count for v in items]))
        self._scalars_at(rec, "vibration/cutoff_hz", rows, [v.cutoff_hz for v in items])
        self._scalars_at(rec, "vibration/delay_ms", rows, [v.delay_ms for v in items])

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
            self._scalars_at(rec, "autopilot/attitude_rad", Rows(heard_t, heard_epoch), heard)
        t_mono = np.concatenate([c.t_mono_ns for c in items])
        epoch = np.concatenate([np.full(len(c.t_mono_ns), c.epoch_ns, dtype=np.int64) for c in items])
        roll = np.concatenate([c.autopilot_roll_deg for c in items])
        pitch = np.concatenate([c.autopilot_pitch_deg for c in items])
        difference = np.concatenate([c.difference_deg for c in items])
        fresh, compared = np.isfinite(roll), np.isfinite(difference)
        if fresh.any():
            at = Rows(t_mono[fresh], epoch[fresh])
            self._scalars_at(rec, "angles/autopilot/roll_deg", at, roll[fresh])
            self._scalars_at(rec, "angles/autopilot/pitch_deg", at, pitch[fresh])
        if compared.any():
            self._scalars_at(
                rec, "crosscheck/difference_deg", Rows(t_mono[compared], epoch[compared]), difference[compared]
            )

    def samples(self, rec: rr.RecordingStream, pending: list[tuple[BlockResult, int]]) -> None:
        blocks = [result.block for result, _ in pending]
        t_mono = np.concatenate([b.t_mono_ns for b in blocks])
        if not len(t_mono):
            return
        epoch = np.concatenate([np.full(len(r.block), e, dtype=np.int64) for r, e in pending])
        rows = Rows(t_mono, epoch)
        self._scalars_at(rec, "sensor/raw", rows, np.concatenate([b.accel_raw for b in blocks]))
        tilt = np.concatenate([np.asarray(r.accel_tilt_g, np.float64).reshape(-1, 3) for r, _ in pending])
        self._scalars_at(rec, "accel/tilt", rows, tilt)
        filtered = np.concatenate([np.asarray(r.filtered_tilt_g, np.float64).reshape(-1, 3) for r, _ in pending])
        self._scalars_at(rec, "accel/filtered", rows, filtered)
        # Entities that exist only when the driver has the sensor: no entity at all without a thermometer, a gyro.
        lengths = [len(b) for b in blocks]
        if any(b.temp_c is not None for b in blocks):
            temp = [b.temp_c for b in blocks]
            self._optional(rec, "sensor/temp_c", rows, lengths, temp, rr.SeriesLines(names="temperature"))
        if any(b.gyro_rad_s is not None for b in blocks):
            gyro = [b.gyro_rad_s for b in blocks]
            self._optional(rec, "sensor/gyro", rows, lengths, gyro, rr.SeriesLines(names=["x", "y", "z"], colors=RGB))

    def _optional(
        self,
        rec: rr.RecordingStream,
        entity: str,
        rows: Rows,
        lengths: list[int],
        per_block: list[np.ndarray | None],
        style: rr.AsComponents,
    ) -> None:
        """A per-sample entity that some blocks may lack (None): logged at the samples of the blocks that have it."""
        present = [v for v in per_block if v is not None]
        values = np.concatenate(present)
        if not len(values):
            return
        if len(present) < len(per_block):
            rows = rows.where(np.repeat([v is not None for v in per_block], lengths))
        self._style_once(rec, entity, style)
        self._scalars_at(rec, entity, rows, values)

    def ticks(self, rec: rr.RecordingStream, pending: list[tuple[BlockResult, int]]) -> None:
        ticks = [r.ticks for r, _ in pending]
        t_mono = np.concatenate([np.asarray(k.t_mono_ns, np.int64).reshape(-1) for k in ticks])
        if not len(t_mono):
            return
        epoch = np.concatenate([np.full(len(r.ticks), e, dtype=np.int64) for r, e in pending])
        rows = Rows(t_mono, epoch)

        def cat(name: str, width: int = 0) -> np.ndarray:
            shape = (-1, width) if width else (-1,)
            return np.concatenate([np.asarray(getattr(k, name)).reshape(shape) for k in ticks])

        norm = cat("norm").astype(np.float64)
        valid = cat("valid").astype(bool)
        reason = cat("reason").astype(str)

        self._scalars_at(rec, "health/norm", rows, norm)
        motion = cat("motion_deg").astype(np.float64)
        known = np.isfinite(motion)
        if known.any():
            self._scalars_at(rec, "health/motion_deg", rows if known.all() else rows.where(known), motion[known])
        if np.any(valid):
            at_valid = rows if valid.all() else rows.where(valid)  # one index for the six series of valid ticks
            rates = np.degrees(cat("rate_frd_rad_s", 3).astype(np.float64)[valid])
            for path, values in (
                ("angles/paper/pitch_deg", cat("pitch_deg").astype(np.float64)[valid]),
                ("angles/paper/roll_deg", cat("roll_deg").astype(np.float64)[valid]),
                ("angles/mav/roll_deg", np.degrees(cat("mav_roll_rad").astype(np.float64)[valid])),
                ("angles/mav/pitch_deg", np.degrees(cat("mav_pitch_rad").astype(np.float64)[valid])),
                ("rates/roll_deg_s", rates[:, 0]),
                ("rates/pitch_deg_s", rates[:, 1]),
            ):
                self._scalars_at(rec, path, at_valid, values)
        if not valid.all():
            for name in sorted(set(reason[~valid].tolist())):
                mask = (~valid) & (reason == name)
                self._rejected(rec, name, rows.where(mask), norm[mask])
        self._orientation(rec, rows, valid, cat("quaternion", 4), cat("m_tilt", 3))

    def _rejected(self, rec: rr.RecordingStream, reason: str, rows: Rows, norm: np.ndarray) -> None:
        """health/rejected/<reason> (|m| of the ticks rejected for it) and health/rejected_count/<reason> (so far)."""
        label = reason or "unknown"
        path = f"health/rejected/{label}"
        # points, named after the reason, so the legend says why
        self._style_once(rec, path, rr.SeriesPoints(names=label, markers="cross", marker_sizes=4.0))
        self._scalars_at(rec, path, rows, norm)
        before = self._rejected_count.get(label, 0)
        counts = before + np.arange(1, len(rows) + 1, dtype=np.float64)
        self._rejected_count[label] = int(counts[-1])
        count_path = f"health/rejected_count/{label}"
        self._style_once(rec, count_path, rr.SeriesLines(names=label))
        self._scalars_at(rec, count_path, rows, counts)

    def _orientation(
        self, rec: rr.RecordingStream, rows: Rows, valid: np.ndarray, quaternion_wxyz: np.ndarray, m_tilt: np.ndarray
    ) -> None:
        """world/sensor and its gravity arrow, from valid ticks, at most one per 1/orientation_hz slot."""
        period_ns = int(1e9 / self.orientation_hz)
        picked = np.flatnonzero(valid)
        if not len(picked):
            return
        bucket = rows.t_mono_ns[picked] // period_ns
        if bucket[0] < self._orientation_bucket:  # the clock went back (a new source): start over
            self._orientation_bucket = -1
        first_in_bucket = np.r_[True, bucket[1:] != bucket[:-1]] & (bucket > self._orientation_bucket)
        picked = picked[first_in_bucket]
        if not len(picked):
            return
        self._orientation_bucket = int(bucket[first_in_bucket][-1])
        at = rows.where(picked)
        q = np.asarray(quaternion_wxyz[picked], dtype=np.float64)
        xyzw = q[:, [1, 2, 3, 0]]  # ours is (w, x, y, z); rerun wants (x, y, z, w)
        self._send(rec, "world/sensor", at, {self._quaternion: vector_array(xyzw)})
        # m_tilt is the specific force in FLU; gravity in the body FRD frame is -(mx, -my, -mz).
        m = np.asarray(m_tilt[picked], dtype=np.float64)
        gravity_frd = np.column_stack([-m[:, 0], m[:, 1], m[:, 2]])
        self._send(rec, "world/sensor/gravity", at, {self._vectors: vector_array(gravity_frd)})

    def events(self, rec: rr.RecordingStream, events: list[Event]) -> None:
        t_mono = np.array([e.t_mono_ns for e in events], dtype=np.int64)
        # Events carry no epoch; use the run's (the last block's), or the first event's before any block.
        epoch_ns = self.epoch_ns if self.epoch_ns is not None else int(t_mono.min())
        rows = Rows(t_mono, np.full(len(events), epoch_ns, dtype=np.int64))
        levels = [str(EVENT_LEVELS[e.level]) for e in events]
        self._send(rec, "events", rows, column_arrays(rr.TextLog.columns(text=[e.text for e in events], level=levels)))


__all__ = ["EntityWriter", "Rows", "column_arrays", "scalar_array", "vector_array"]
