"""Reading a tiltlink Rerun recording back (``rr.chunk.RrdReader``) and writing a replay comparison.

The second module allowed to import rerun (tests/test_packaging.py says so): ``rerun_log`` writes
recordings live, off the real-time path; this one reads them back for ``tiltlink replay FILE.rrd``
and writes ``--rrd NEW.rrd`` synchronously (a replay has no real-time path to protect).

What a recording holds (``rerun_log``'s entity paths): ``sensor/raw`` (x, y, z in the driver unit)
on the timelines ``t`` (duration since the run's epoch) and ``t_mono_ns`` (the exact int64 sample
times), ``sensor/temp_c`` when the driver has a thermometer, the static ``sensor/info`` (nominal
sample rate, clipping limits), ``sensor/gyro`` (rad/s, chip axes) when the driver has a gyro, the
estimate at ``angles/*``, ``health/norm``, and, when an autopilot was heard (issue 20), its
ATTITUDEs at ``autopilot/attitude_rad`` (roll, pitch at their host arrival times) and the
cross-check's ``crosscheck/difference_deg``.

A recording its run did not close (SIGKILL, power loss, a full disk) is read as far as it goes:
it has no footer (rerun then scans the whole file), and its last message may be cut short, which
makes rerun 0.41's reader refuse the whole file. The complete messages before the cut are then
read from a copy of that prefix (the file itself is never modified), with one warning saying so.
"""

from __future__ import annotations

import logging
import struct
import tempfile
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

from tiltlink.errors import InputError, OutputError
from tiltlink.rerun.recording import one_line
from tiltlink.rerun.schema import TIMELINE_MONO, TIMELINE_T, time_indexes
from tiltlink.samples import TickBatch

logger = logging.getLogger(__name__)

ESTIMATE_PATHS = (
    "angles/paper/pitch_deg",
    "angles/paper/roll_deg",
    "angles/mav/roll_deg",
    "angles/mav/pitch_deg",
    "health/norm",
    "crosscheck/difference_deg",
)
AUTOPILOT_PATH = "autopilot/attitude_rad"


@dataclass(frozen=True)
class RrdRecording:
    """The raw samples of a recording and the estimate it holds (sorted by t_mono_ns)."""

    path: Path
    t_mono_ns: np.ndarray  # (N,) int64
    accel_raw: np.ndarray  # (N, 3) driver unit, sensor frame
    temp_c: np.ndarray | None  # (N,) when every sample has one
    epoch_ns: int  # t_mono_ns - t: the live run's epoch (time_boot 0, Rerun's "t" = 0)
    sample_rate_hz: float
    range_low: np.ndarray
    range_high: np.ndarray
    estimates: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # path -> (t_mono_ns, values)
    gyro_rad_s: np.ndarray | None = None  # (N, 3) rad/s, chip axes, when every sample has one
    # The autopilot's ATTITUDEs the cross-check took: (M,) host arrival ns, (M,) roll rad, (M,) pitch rad
    autopilot_attitude: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None


def _column_values(batch: pa.RecordBatch, name: str) -> np.ndarray:
    column = batch.column(name)
    flat = column.flatten()
    if pa.types.is_fixed_size_list(flat.type) or pa.types.is_list(flat.type):
        flat = flat.flatten()
    return flat.to_numpy(zero_copy_only=False).astype(np.float64).reshape(len(column), -1)


# RRD framing (rerun 0.41): a 12-byte stream header ("RRF2", version, options), then messages of
# (kind: u64 LE, payload length: u64 LE, payload); kind 0 ends the stream (the footer follows).
_STREAM_MAGIC = b"RRF2"
_STREAM_HEADER = 12
_MESSAGE_HEADER = struct.Struct("<QQ")
_MESSAGE_KINDS = (1, 2, 3)  # store info, Arrow data, blueprint activation


def complete_prefix_bytes(path: Path) -> int | None:
    """Length of the file's leading run of whole messages, or None when it is not an RRD stream.

    Equal to the file size for a file that ends on a message boundary; less for one cut mid-message.
    """
    size = path.stat().st_size
    with path.open("rb") as f:
        if f.read(4) != _STREAM_MAGIC:
            return None
        offset = _STREAM_HEADER
        while offset + _MESSAGE_HEADER.size <= size:
            f.seek(offset)
            kind, length = _MESSAGE_HEADER.unpack(f.read(_MESSAGE_HEADER.size))
            end = offset + _MESSAGE_HEADER.size + length
            if kind not in _MESSAGE_KINDS or end > size:
                break
            offset = end
    return offset


def _reader_chunks(path: Path) -> Iterator[rr.chunk.Chunk]:
    """rerun's reader over ``path``; its "no footer" warning becomes one log line."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        reader = rr.chunk.RrdReader(path)
    if any("footer" in str(w.message) for w in caught):
        logger.warning(
            "%s: the recording has no footer (its run did not close it: killed, power loss or a full disk); "
            "reading it by a whole-file scan",
            path,
        )
    yield from reader.stream()


def _chunks(path: Path) -> Iterator[rr.chunk.Chunk]:
    """Every chunk of the recording, and of an unclosed one, every chunk before the cut (see the module doc)."""
    done = 0
    try:
        for chunk in _reader_chunks(path):
            done += 1
            yield chunk
        return
    except (OSError, ValueError, RuntimeError) as exc:
        failure = exc
    try:
        prefix = complete_prefix_bytes(path)
    except OSError:
        prefix = None
    size = path.stat().st_size
    if prefix is None or prefix <= _STREAM_HEADER or prefix >= size:
        if done:  # rerun read some of it: keep that
            logger.warning("%s: read %d chunks, the rest is unreadable: %s", path, done, one_line(failure))
            return
        raise failure
    logger.warning(
        "%s: the last message is cut short (its run stopped mid-write); reading the first %d of %d bytes",
        path,
        prefix,
        size,
    )
    with tempfile.TemporaryDirectory(prefix="tiltlink-rrd-") as tmp:
        copy = Path(tmp) / path.name
        with path.open("rb") as src, copy.open("wb") as dst:
            remaining = prefix
            while remaining:
                block = src.read(min(remaining, 1 << 20))
                if not block:
                    break
                dst.write(block)
                remaining -= len(block)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "no footer": said above
            for i, chunk in enumerate(rr.chunk.RrdReader(copy).stream()):
                if i >= done:  # the ones before were already given
                    yield chunk


def read_rrd(path: str | Path) -> RrdRecording:
    """Reads the raw samples (and the recorded estimate) of a tiltlink .rrd. Raises InputError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such recording")
    temporal: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    info: dict[str, np.ndarray] = {}
    wanted = {"/sensor/raw", "/sensor/temp_c", "/sensor/gyro", "/" + AUTOPILOT_PATH, *("/" + p for p in ESTIMATE_PATHS)}
    try:
        for chunk in _chunks(path):
            entity = chunk.entity_path
            if entity == "/sensor/info":
                batch = chunk.to_record_batch()
                for key in ("sample_rate_hz", "range_low", "range_high"):
                    if key in batch.schema.names:
                        info[key] = _column_values(batch, key)[-1]
                continue
            if entity not in wanted or chunk.is_static:
                continue
            batch = chunk.to_record_batch()
            names = batch.schema.names
            if TIMELINE_MONO not in names or TIMELINE_T not in names or "Scalars:scalars" not in names:
                continue
            mono = batch.column(TIMELINE_MONO).to_numpy().astype(np.int64)
            t = batch.column(TIMELINE_T).cast(pa.int64()).to_numpy()
            temporal.setdefault(entity[1:], []).append((mono, t, _column_values(batch, "Scalars:scalars")))
    except (OSError, ValueError, RuntimeError) as exc:
        raise InputError(f"{path}: not a readable Rerun recording: {' '.join(str(exc).split())}") from exc

    def gather(entity: str) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        parts = temporal.get(entity)
        if not parts:
            return None
        mono = np.concatenate([p[0] for p in parts])
        order = np.argsort(mono, kind="stable")
        return mono[order], np.concatenate([p[1] for p in parts])[order], np.concatenate([p[2] for p in parts])[order]

    raw = gather("sensor/raw")
    if raw is None or len(raw[0]) == 0:
        raise InputError(f"{path}: no raw samples (entity sensor/raw): not a recording of tiltlink run")
    mono, t, values = raw
    if values.shape[1] != 3:
        raise InputError(f"{path}: sensor/raw has {values.shape[1]} values per sample, expected x, y, z")
    if np.any(np.diff(mono) <= 0):
        raise InputError(f"{path}: sensor/raw sample times are not strictly increasing (two runs in one file?)")
    epoch = mono - t
    temp = gather("sensor/temp_c")
    temp_c = None
    if temp is not None and len(temp[0]) == len(mono) and np.array_equal(temp[0], mono):
        temp_c = temp[2][:, 0]
    gyro = gather("sensor/gyro")
    gyro_rad_s = None
    if gyro is not None and gyro[2].shape[1] == 3 and np.array_equal(gyro[0], mono):
        gyro_rad_s = gyro[2]
    elif gyro is not None:
        logger.warning("%s: sensor/gyro does not cover every raw sample: replayed without the gyro", path)
    if "sample_rate_hz" in info:
        rate = float(info["sample_rate_hz"][0])
    else:
        rate = float(np.round(1e9 / np.median(np.diff(mono)), 6)) if len(mono) > 1 else 0.0
        logger.warning("%s: no sensor/info (older recording): sample rate estimated as %g Hz", path, rate)
    if not rate > 0:
        raise InputError(f"{path}: cannot tell the sample rate (one sample, no sensor/info)")
    autopilot = gather(AUTOPILOT_PATH)
    autopilot_attitude = None
    if autopilot is not None and autopilot[2].shape[1] == 2:
        autopilot_attitude = (autopilot[0], autopilot[2][:, 0], autopilot[2][:, 1])
    elif autopilot is not None:
        logger.warning("%s: %s has no (roll, pitch) pairs: the cross-check is not replayed", path, AUTOPILOT_PATH)
    estimates = {}
    for entity in ESTIMATE_PATHS:
        got = gather(entity)
        if got is not None:
            estimates[entity] = (got[0], got[2][:, 0])
    return RrdRecording(
        path=path,
        t_mono_ns=mono,
        accel_raw=values,
        temp_c=temp_c,
        epoch_ns=int(epoch[0]),
        sample_rate_hz=rate,
        range_low=info.get("range_low", np.full(3, -np.inf)),
        range_high=info.get("range_high", np.full(3, np.inf)),
        estimates=estimates,
        gyro_rad_s=gyro_rad_s,
        autopilot_attitude=autopilot_attitude,
    )


def comparison_blueprint() -> rrb.Blueprint:
    views = [
        rrb.TimeSeriesView(
            name=f"{label}: recorded vs replay",
            contents=[f"recorded/{path}", f"replay/{path}"],
        )
        for path, label in (
            ("angles/paper/pitch_deg", "paper pitch (α3), deg"),
            ("angles/paper/roll_deg", "paper roll (β3), deg"),
            ("angles/mav/roll_deg", "MAVLink roll, deg"),
            ("angles/mav/pitch_deg", "MAVLink pitch, deg"),
            ("health/norm", "|m|"),
            ("crosscheck/difference_deg", "tilt difference to the autopilot, deg"),
        )
    ]
    return rrb.Blueprint(rrb.Vertical(rrb.TimeSeriesView(origin="sensor/raw", name="raw (driver unit)"), *views))


def write_comparison(
    path: str | Path, recording: RrdRecording, ticks: TickBatch, difference_deg: np.ndarray | None = None
) -> None:
    """NEW.rrd: the original raw samples, the recorded estimate under ``recorded/`` and the replayed one
    under ``replay/``, all on the original timelines (t, t_mono_ns). ``difference_deg`` (per tick, NaN
    where not compared): the replayed cross-check, with the autopilot's ATTITUDEs kept at
    ``autopilot/attitude_rad``. Raises OutputError naming the file."""
    path = Path(path)
    rec = rr.RecordingStream("tiltlink-replay")
    try:
        rec.save(path, default_blueprint=comparison_blueprint())
    except (RuntimeError, OSError) as exc:
        raise OutputError(f"{path}: cannot write the Rerun recording: {' '.join(str(exc).split())}") from exc
    try:
        rec.send_recording_name(f"replay of {recording.path.name}")

        def indexes(t_mono: np.ndarray) -> list[rr.TimeColumn]:
            t_mono = np.asarray(t_mono, dtype=np.int64)
            return time_indexes(t_mono, np.full(len(t_mono), recording.epoch_ns, dtype=np.int64))

        rec.log("sensor/raw", rr.SeriesLines(names=["x", "y", "z"]), static=True)
        rec.send_columns("sensor/raw", indexes(recording.t_mono_ns), rr.Scalars.columns(scalars=recording.accel_raw))
        if recording.temp_c is not None:
            rec.send_columns(
                "sensor/temp_c", indexes(recording.t_mono_ns), rr.Scalars.columns(scalars=recording.temp_c)
            )
        if recording.gyro_rad_s is not None:
            rec.log("sensor/gyro", rr.SeriesLines(names=["x", "y", "z"]), static=True)
            rec.send_columns(
                "sensor/gyro", indexes(recording.t_mono_ns), rr.Scalars.columns(scalars=recording.gyro_rad_s)
            )
        rec.log(
            "sensor/info",
            rr.AnyValues(
                sample_rate_hz=recording.sample_rate_hz,
                range_low=np.asarray(recording.range_low, np.float64),
                range_high=np.asarray(recording.range_high, np.float64),
            ),
            static=True,
        )
        if recording.autopilot_attitude is not None:
            heard_t, heard_roll, heard_pitch = recording.autopilot_attitude
            rec.log(AUTOPILOT_PATH, rr.SeriesLines(names=["autopilot roll, rad", "autopilot pitch, rad"]), static=True)
            rec.send_columns(
                AUTOPILOT_PATH, indexes(heard_t), rr.Scalars.columns(scalars=np.stack([heard_roll, heard_pitch], 1))
            )
        for entity, (t_mono, values) in recording.estimates.items():
            rec.log(f"recorded/{entity}", rr.SeriesLines(names=f"recorded {entity}"), static=True)
            rec.send_columns(f"recorded/{entity}", indexes(t_mono), rr.Scalars.columns(scalars=values))
        valid = np.asarray(ticks.valid, dtype=bool)
        replayed = {
            "angles/paper/pitch_deg": (valid, ticks.pitch_deg),
            "angles/paper/roll_deg": (valid, ticks.roll_deg),
            "angles/mav/roll_deg": (valid, np.degrees(ticks.mav_roll_rad)),
            "angles/mav/pitch_deg": (valid, np.degrees(ticks.mav_pitch_rad)),
            "health/norm": (np.ones_like(valid), ticks.norm),
        }
        if difference_deg is not None:
            difference_deg = np.asarray(difference_deg, np.float64)
            replayed["crosscheck/difference_deg"] = (np.isfinite(difference_deg), difference_deg)
        for entity, (rows, values) in replayed.items():
            rec.log(f"replay/{entity}", rr.SeriesLines(names=f"replay {entity}"), static=True)
            if np.any(rows):
                rec.send_columns(
                    f"replay/{entity}",
                    indexes(ticks.t_mono_ns[rows]),
                    rr.Scalars.columns(scalars=np.asarray(values, np.float64)[rows]),
                )
        rec.flush(timeout_sec=30.0)
    except (RuntimeError, ValueError) as exc:
        raise OutputError(f"{path}: cannot write the Rerun recording: {' '.join(str(exc).split())}") from exc
    finally:
        rec.disconnect()


__all__ = ["AUTOPILOT_PATH", "ESTIMATE_PATHS", "RrdRecording", "comparison_blueprint", "read_rrd", "write_comparison"]
