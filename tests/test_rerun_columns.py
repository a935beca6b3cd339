"""tiltlink.rerun.columns sends its chunks through rerun's native call: they must read back as rr.send_columns's."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import rerun as rr
from test_rerun_log import EPOCH_NS, make_results

from tiltlink.rerun.columns import EntityWriter
from tiltlink.rerun.schema import EVENT_LEVELS, Event, time_indexes


def chunks(path: Path) -> dict[str, list[dict[str, list]]]:
    """Temporal chunks by entity: each column's values (durations as int64 ns), row ids left out."""
    out: dict[str, list[dict[str, list]]] = {}
    for chunk in rr.chunk.RrdReader(path).stream():
        if chunk.is_static or chunk.entity_path.startswith("/__"):
            continue
        batch = chunk.to_record_batch()
        columns = {}
        for field in batch.schema:
            if field.name.startswith("rerun.controls"):  # the row ids
                continue
            column = batch.column(field.name)
            columns[f"{field.name}: {field.type}"] = (
                column.cast(pa.int64()) if pa.types.is_duration(column.type) else column
            ).to_pylist()
        out.setdefault(chunk.entity_path, []).append(columns)
    return out


def test_chunks_read_back_as_the_ones_send_columns_writes(tmp_path: Path) -> None:
    pending = [(result, EPOCH_NS) for result in make_results(seed=3, blocks=6)]
    events = [Event(EPOCH_NS + 7, "warning", "a warning"), Event(EPOCH_NS + 9, "info", "and some news")]

    ours = rr.RecordingStream("columns", recording_id="ours")
    ours.save(tmp_path / "ours.rrd")
    writer = EntityWriter(orientation_hz=1000.0)  # every valid tick in its own slot
    writer.epoch_ns = EPOCH_NS
    writer.samples(ours, pending)
    writer.ticks(ours, pending)
    writer.events(ours, events)
    ours.disconnect()

    # The same entities through rerun's public API, from the same numbers.
    public = rr.RecordingStream("columns", recording_id="public")
    public.save(tmp_path / "public.rrd")
    blocks = [r.block for r, _ in pending]
    t = np.concatenate([b.t_mono_ns for b in blocks])
    at = time_indexes(t, np.full(len(t), EPOCH_NS, np.int64))
    public.send_columns("sensor/raw", at, rr.Scalars.columns(scalars=np.concatenate([b.accel_raw for b in blocks])))
    public.send_columns("sensor/temp_c", at, rr.Scalars.columns(scalars=np.concatenate([b.temp_c for b in blocks])))
    ticks = [r.ticks for r, _ in pending]
    tick_t = np.concatenate([k.t_mono_ns for k in ticks])
    valid = np.concatenate([k.valid for k in ticks])
    at_ticks = time_indexes(tick_t, np.full(len(tick_t), EPOCH_NS, np.int64))
    at_valid = time_indexes(tick_t[valid], np.full(int(valid.sum()), EPOCH_NS, np.int64))
    norm = np.concatenate([k.norm for k in ticks])
    public.send_columns("health/norm", at_ticks, rr.Scalars.columns(scalars=norm))
    pitch = np.concatenate([k.pitch_deg for k in ticks])[valid]
    public.send_columns("angles/paper/pitch_deg", at_valid, rr.Scalars.columns(scalars=pitch))
    q = np.concatenate([k.quaternion for k in ticks])[valid]
    public.send_columns("world/sensor", at_valid, rr.Transform3D.columns(quaternion=q[:, [1, 2, 3, 0]]))
    m = np.concatenate([k.m_tilt for k in ticks])[valid]
    gravity_frd = np.column_stack([-m[:, 0], m[:, 1], m[:, 2]])
    public.send_columns("world/sensor/gravity", at_valid, rr.Arrows3D.columns(vectors=gravity_frd))
    at_events = time_indexes(np.array([e.t_mono_ns for e in events]), np.full(2, EPOCH_NS, np.int64))
    text_log = rr.TextLog.columns(text=[e.text for e in events], level=[str(EVENT_LEVELS[e.level]) for e in events])
    public.send_columns("events", at_events, text_log)
    public.disconnect()

    mine, theirs = chunks(tmp_path / "ours.rrd"), chunks(tmp_path / "public.rrd")
    assert set(theirs) < set(mine)
    assert "/health/rejected_count/norm_low" in mine
    for entity, expected in theirs.items():
        assert mine[entity] == expected, entity
